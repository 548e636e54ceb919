"""Online 2-D SLAM: de-skewed scan-to-map matching, keyframes, submap loop closure on a pose graph."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from assistloc_host.slam.geometry import compose, relative, transform_points
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.matcher import MatcherConfig, ScanMatcher, correlative_search, gauss_newton, score
from assistloc_host.slam.pose_graph import PoseGraph
from assistloc_host.slam.scan import OdometryBuffer, Scan, scan_points


@dataclass
class SlamConfig:
    resolution: float = 0.05
    levels: int = 3  # matching resolutions: 0.05, 0.1, 0.2 m
    min_range: float = 0.15
    max_range: float = 12.0
    laser_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # laser in base_link
    # Far hits are sparse dots on walls seen at grazing incidence; mapping them makes fake along-wall structure.
    map_max_range: float = 6.0
    # Matching uses points this far at most: they land inside the area the last map update covered, so the edge of the
    # mapped area (where a wall seems to end) cannot pull the estimate backwards.
    match_max_range: float = 5.0
    update_distance: float = 0.2  # map update + keyframe after this much motion (m)
    update_yaw: float = 0.15  # (rad)
    max_match_points: int = 500  # denser scans are strided down for matching (the map still gets all)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    loop_closure: bool = True
    submap_keyframes: int = 10  # consecutive keyframes per loop-closure submap
    loop_every: int = 3  # try place recognition every n keyframes
    loop_min_gap: int = 40  # a submap must end this many keyframes before the current one
    loop_radius: float = 4.0  # submaps anchored within this distance of the estimate are candidates (m)
    loop_window_xy: float = 1.5  # correlative search half-width around the estimate (m)
    loop_window_yaw: float = 0.2  # (rad)
    loop_min_score: float = 0.6
    loop_min_margin: float = 0.03  # best minus runner-up correlative score (mean per point) below this rejects
    loop_max_sigma: float = 0.03  # reject a match whose translation is less certain than this (m)
    loop_agreement: float = 0.2  # candidates of one attempt must put the robot within this of each other (m)
    loop_recent: int = 50  # keyframes after a closure during which ...
    loop_recent_max_correction: float = 0.3  # ... a closure may move the estimate at most this much (m)
    edge_sigma_xy: float = 0.005  # floor added to the match covariance of chain edges between keyframes
    edge_sigma_yaw: float = 0.0005
    loop_sigma_xy: float = 0.03
    loop_sigma_yaw: float = 0.02
    rebuild_tolerance: float = 0.02  # rebuild the map when optimisation moves a keyframe by more (m)


@dataclass
class SlamResult:
    t: float
    pose: np.ndarray
    covariance: np.ndarray
    score: float
    fallback: bool
    map_updated: bool
    loop_closed: bool


@dataclass
class Keyframe:
    t: float
    points: np.ndarray  # base frame, de-skewed
    sensor: np.ndarray  # laser position in the base frame


class Slam:
    """Feed `process(scan, odom_pose, t)` once per revolution; optionally `add_odometry(t, pose)` in between for a
    finer de-skew. The map frame coincides with the odometry frame at the first scan (which gets its odometry pose)."""

    def __init__(self, config: SlamConfig | None = None) -> None:
        self.config = cfg = config or SlamConfig()
        self.grid = OccupancyGrid(cfg.resolution)
        self.matcher = ScanMatcher(cfg.matcher)
        self.odometry = OdometryBuffer()
        self.graph = PoseGraph()
        self.keyframes: list[Keyframe] = []
        self.pose: np.ndarray | None = None
        self.covariance = np.zeros((3, 3))
        self._last_odom: np.ndarray | None = None
        self._scan_refs: list[tuple[float, int, np.ndarray]] = []  # (t, keyframe, pose relative to it)
        self._online: list[tuple[float, np.ndarray]] = []
        self._submap_cache: dict[int, tuple[int, object]] = {}
        self._graph_version = 0
        self._last_loop_kf = -10**9
        self.loop_closures = 0
        self.fallbacks = 0
        self.rebuilds = 0

    # ---------------------------------------------------------------- input
    def add_odometry(self, t: float, pose) -> None:
        self.odometry.add(t, pose)

    def process(self, scan, odom_pose, t: float) -> SlamResult:
        cfg = self.config
        odom_pose = np.asarray(odom_pose, float)
        self.odometry.add(t, odom_pose)
        pts = scan_points(Scan.of(scan), cfg.min_range, cfg.max_range, cfg.laser_pose, self.odometry, t)
        if self.pose is None:
            self.pose = odom_pose.copy()
            self._last_odom = odom_pose
            self._insert_keyframe(t, pts)
            return self._result(t, 1.0, False, True, False)
        guess = compose(self.pose, relative(self._last_odom, odom_pose))
        self._last_odom = odom_pose
        if len(pts) < 10:  # nothing to match: dead-reckon
            self.pose = guess
            self._reference_scan(t)
            return self._result(t, 0.0, False, False, False)
        res = self.matcher.match(self.grid.likelihood_fields(cfg.levels), self._match_points(pts), guess)
        self.pose, self.covariance = res.pose, res.covariance
        self.fallbacks += int(res.fallback)
        kf_pose = self.graph.nodes[-1]
        moved = relative(kf_pose, self.pose)
        updated = loop = False
        if math.hypot(moved[0], moved[1]) >= cfg.update_distance or abs(moved[2]) >= cfg.update_yaw:
            self._insert_keyframe(t, pts)
            updated = True
            if cfg.loop_closure:
                loop = self._try_loop_closure()
        else:
            self._reference_scan(t)
        return self._result(t, res.score, res.fallback, updated, loop)

    # ---------------------------------------------------------------- output
    def trajectory(self, corrected: bool = True) -> np.ndarray:
        """(t, x, y, yaw) per processed scan; corrected re-expresses each scan on its keyframe's optimised pose."""
        if corrected:
            rows = [(t, *compose(self.graph.nodes[k], rel)) for t, k, rel in self._scan_refs]
        else:
            rows = [(t, *p) for t, p in self._online]
        return np.array(rows, float).reshape(-1, 4)

    # ---------------------------------------------------------------- internals
    def _result(self, t, sc, fallback, updated, loop) -> SlamResult:
        self._online.append((t, self.pose.copy()))
        return SlamResult(t, self.pose.copy(), self.covariance.copy(), sc, fallback, updated, loop)

    def _match_points(self, pts: np.ndarray) -> np.ndarray:
        cfg = self.config
        near = pts[np.hypot(*(pts - np.asarray(cfg.laser_pose[:2])).T) <= cfg.match_max_range]
        return near[::max(1, int(math.ceil(len(near) / cfg.max_match_points)))]

    def _reference_scan(self, t: float) -> None:
        k = len(self.graph.nodes) - 1
        self._scan_refs.append((t, k, relative(self.graph.nodes[k], self.pose)))

    def _insert_keyframe(self, t: float, pts: np.ndarray) -> None:
        sensor = np.array(self.config.laser_pose[:2], float)
        self.keyframes.append(Keyframe(t, pts.astype(np.float32), sensor))
        k = self.graph.add_node(self.pose)
        if k > 0:
            self.graph.add_edge(k - 1, k, relative(self.graph.nodes[k - 1], self.pose), self._chain_information(k - 1))
        self._integrate(self.grid, self.pose, self.keyframes[-1])
        self._scan_refs.append((t, k, np.zeros(3)))

    def _chain_information(self, prev: int) -> np.ndarray:
        """Information of the edge from keyframe `prev` to the new one: the match covariance (for both ends) in
        prev's frame plus a floor. It keeps the matcher's anisotropy: along a bare corridor the position is loose and
        a loop correction goes there, instead of bending the corridors."""
        cfg = self.config
        c, s = math.cos(self.graph.nodes[prev][2]), math.sin(self.graph.nodes[prev][2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        cov = 2.0 * rot @ self.covariance @ rot.T
        # Consecutive keyframes match against the same walls, so their relative yaw is far better known than
        # either absolute yaw: the edge's yaw gets only the floor, or loop corrections would bend corridors.
        cov[2, :] = cov[:, 2] = 0.0
        cov += np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
        return np.linalg.inv(cov)

    def _integrate(self, grid: OccupancyGrid, pose, kf: Keyframe) -> None:
        near = np.hypot(*(kf.points - kf.sensor).T) <= self.config.map_max_range
        grid.integrate(transform_points(pose, kf.sensor[None, :])[0], transform_points(pose, kf.points[near]))

    def rebuild_map(self) -> None:
        """Re-integrate every keyframe at its (optimised) pose, in order, into a fresh grid."""
        grid = OccupancyGrid(self.config.resolution)
        for pose, kf in zip(self.graph.nodes, self.keyframes):
            self._integrate(grid, pose, kf)
        self.grid = grid

    def _submap_fields(self, s: int):
        """Likelihood fields of submap s, built in the frame of its first keyframe."""
        cached = self._submap_cache.get(s)
        if cached and cached[0] == self._graph_version:
            return cached[1]
        k0 = s * self.config.submap_keyframes
        anchor = self.graph.nodes[k0]
        grid = OccupancyGrid(self.config.resolution)
        for k in range(k0, k0 + self.config.submap_keyframes):
            self._integrate(grid, relative(anchor, self.graph.nodes[k]), self.keyframes[k])
        fields = grid.likelihood_fields(self.config.levels)
        self._submap_cache[s] = (self._graph_version, fields)
        return fields

    def _match_submap(self, sub: int, anchor: np.ndarray, pts: np.ndarray, window: float) -> np.ndarray | None:
        """Place recognition: the current scan's pose in submap `sub`'s frame, or None if not found for sure."""
        cfg = self.config
        fields = self._submap_fields(sub)
        guess = relative(anchor, self.pose)
        few = pts[:: max(1, len(pts) // 180)]
        seed, best, runner_up = correlative_search(fields[-1], few, guess, window, cfg.loop_window_yaw)
        seed2, best2, runner_up2 = correlative_search(fields[1], few, seed, 0.5, 0.05)
        if best - runner_up < cfg.loop_min_margin or best2 - runner_up2 < cfg.loop_min_margin:
            return None  # another place in the window fits almost as well: aliasing, not recognition
        rel, h = gauss_newton(fields, pts, seed2, cfg.matcher)
        if score(fields[0], pts, rel) < cfg.loop_min_score:
            return None
        try:
            cov = np.linalg.inv(h)
        except np.linalg.LinAlgError:
            return None
        if math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]))) > cfg.loop_max_sigma:
            return None
        return rel

    def _try_loop_closure(self) -> bool:
        cfg = self.config
        cur = len(self.graph.nodes) - 1
        if cur % cfg.loop_every or cur - self._last_loop_kf < cfg.loop_every:
            return False
        n_sub = (cur - cfg.loop_min_gap) // cfg.submap_keyframes
        if n_sub <= 0:
            return False
        anchors = np.array([self.graph.nodes[s * cfg.submap_keyframes] for s in range(n_sub)])
        centre = np.array([np.mean([self.graph.nodes[s * cfg.submap_keyframes + k][:2]
                                    for k in range(cfg.submap_keyframes)], axis=0) for s in range(n_sub)])
        dist = np.hypot(centre[:, 0] - self.pose[0], centre[:, 1] - self.pose[1])
        pts = self._match_points(self.keyframes[cur].points.astype(float))
        recent = cur - self._last_loop_kf <= cfg.loop_recent
        # Shortly after a closure only small corrections are accepted, so a small window is searched.
        window = cfg.loop_recent_max_correction + 0.2 if recent else cfg.loop_window_xy
        found = []  # (correction, submap, relative pose, implied current pose) of the candidates that matched
        for sub in np.argsort(dist)[:2]:
            if dist[sub] > cfg.loop_radius:
                break
            rel = self._match_submap(int(sub), anchors[sub], pts, window)
            if rel is not None:
                implied = compose(anchors[sub], rel)
                found.append((math.hypot(implied[0] - self.pose[0], implied[1] - self.pose[1]), int(sub), rel,
                              implied))
        if not found:
            return False
        # Trust the candidate that moves the estimate least, and others only where they agree with it: two
        # submaps that put the robot in different places cannot both be right. Shortly after a closure the
        # estimate is already corrected, so a large correction then is an alias.
        found.sort(key=lambda f: f[0])
        ref = found[0]
        if recent and ref[0] > cfg.loop_recent_max_correction:
            return False
        info = np.diag([cfg.loop_sigma_xy ** -2, cfg.loop_sigma_xy ** -2, cfg.loop_sigma_yaw ** -2])
        for _, sub, rel, implied in found:
            if math.hypot(implied[0] - ref[3][0], implied[1] - ref[3][1]) <= cfg.loop_agreement:
                self.graph.add_edge(sub * cfg.submap_keyframes, cur, rel, info)
        self.loop_closures += 1
        self._last_loop_kf = cur
        before = np.array(self.graph.nodes)
        self.graph.optimize()
        after = np.array(self.graph.nodes)
        self.pose = after[-1].copy()
        shift = np.hypot(*(after[:, :2] - before[:, :2]).T).max()
        if shift > cfg.rebuild_tolerance:
            self._graph_version += 1
            self.rebuild_map()
            self.rebuilds += 1
        return True
