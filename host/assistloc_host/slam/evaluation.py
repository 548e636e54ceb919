"""Validating the SLAM: a kinematic ground-truth run with drifting odometry and simulated lidar, and error metrics.

The run is deliberately small (go-to-point along waypoints, a differential drive with per-wheel calibration errors,
the RPLidar A1 model); the full simulator lives in `assistloc_host.sim`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, grey_erosion

from assistloc_host.sim.lidar_model import LidarRevolution, RPLidarA1Model
from assistloc_host.sim.world import World
from assistloc_host.slam.geometry import wrap
from assistloc_host.slam.grid import OccupancyGrid


@dataclass
class DriveConfig:
    speed: float = 0.25  # m/s (thesis lead robot)
    turn_rate: float = 0.4  # rad/s
    yaw_tolerance: float = math.pi / 30  # turn in place until the heading error is below this
    reach: float = 0.1  # waypoint reached within this distance (m)
    dt: float = 0.01
    wheel_base: float = 0.3
    left_scale_error: float = 0.015  # odometry believes the left wheel travels 1.5 % more than it does
    right_scale_error: float = -0.01
    base_error: float = 0.01  # and the wheel base 1 % longer


@dataclass
class Run:
    t: np.ndarray  # dense times (s)
    truth: np.ndarray  # (N, 3) ground truth poses
    odom: np.ndarray  # (N, 3) drifting odometry poses
    revolutions: list[LidarRevolution]

    def truth_at(self, times) -> np.ndarray:
        return _interp_poses(self.t, self.truth, times)

    def odom_at(self, times) -> np.ndarray:
        return _interp_poses(self.t, self.odom, times)


def _interp_poses(t: np.ndarray, poses: np.ndarray, times) -> np.ndarray:
    """Poses at times; poses[:, 2] must be unwrapped (continuous)."""
    times = np.atleast_1d(np.asarray(times, float))
    return np.column_stack([np.interp(times, t, poses[:, 0]), np.interp(times, t, poses[:, 1]),
                            wrap(np.interp(times, t, poses[:, 2]))])


def drive(route, start=(0.0, 0.0, 0.0), cfg: DriveConfig | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Go-to-point along the waypoints (turn in place, then drive with heading correction).

    Returns dense times, true poses and odometry poses integrated from the wheel travel with the calibration errors;
    yaw is continuous (not wrapped).
    """
    cfg = cfg or DriveConfig()
    x, y, th = start
    ox, oy, oth = start
    ts, tru, odo = [0.0], [(x, y, th)], [(ox, oy, oth)]
    t = 0.0
    b = cfg.wheel_base
    b_odo = b * (1.0 + cfg.base_error)
    for wx, wy in route:
        for _ in range(int(1e6)):
            dx, dy = wx - x, wy - y
            if math.hypot(dx, dy) < cfg.reach:
                break
            err = math.atan2(math.sin(math.atan2(dy, dx) - th), math.cos(math.atan2(dy, dx) - th))
            if abs(err) > cfg.yaw_tolerance:
                v, w = 0.0, math.copysign(cfg.turn_rate, err)
            else:
                v, w = cfg.speed, max(-cfg.turn_rate, min(cfg.turn_rate, 2.0 * err))
            dl, dr = (v - w * b / 2) * cfg.dt, (v + w * b / 2) * cfg.dt
            x, y, th = _diff_drive_step(x, y, th, dl, dr, b)
            ox, oy, oth = _diff_drive_step(ox, oy, oth, dl * (1 + cfg.left_scale_error),
                                           dr * (1 + cfg.right_scale_error), b_odo)
            t += cfg.dt
            ts.append(t)
            tru.append((x, y, th))
            odo.append((ox, oy, oth))
    return np.array(ts), np.array(tru), np.array(odo)


def _diff_drive_step(x, y, th, dl, dr, b):
    ds, dth = (dl + dr) / 2, (dr - dl) / b
    mid = th + dth / 2
    return x + ds * math.cos(mid), y + ds * math.sin(mid), th + dth


def simulate(world: World, route, lidar: RPLidarA1Model, start=(0.0, 0.0, 0.0), cfg: DriveConfig | None = None,
             every: int = 1) -> Run:
    """Drive the route and take lidar revolutions back to back; keep every n-th one (a slower scan rate)."""
    t, truth, odom = drive(route, start, cfg)
    pose_at = lambda times: tuple(_interp_poses(t, truth, times).T)  # noqa: E731
    revs = []
    t0, k = 0.0, 0
    while t0 < t[-1]:
        if k % every == 0:
            rev = lidar.revolution(t0, pose_at)
            revs.append(rev)
            t0 = rev.end_time
        else:
            t0 += 1.0 / lidar.rate_hz
        k += 1
    if revs and revs[-1].end_time > t[-1]:
        revs.pop()
    return Run(t, truth, odom, revs)


def run_slam(slam, run: Run, odom_rate_hz: float = 20.0):
    """Feed a run to a Slam/Localizer: odometry at odom_rate_hz between scans, each scan at its last point's time."""
    results = []
    next_odom = 0.0
    for rev in run.revolutions:
        t_scan = float(rev.times[-1])
        while next_odom < t_scan:
            slam.add_odometry(next_odom, run.odom_at(next_odom)[0])
            next_odom += 1.0 / odom_rate_hz
        results.append(slam.process(t_scan, rev, run.odom_at(t_scan)[0]))
    return results


def trajectory_errors(traj: np.ndarray, run: Run) -> tuple[np.ndarray, np.ndarray]:
    """Position and yaw errors of (t, x, y, yaw) rows against the ground truth at the same times."""
    gt = run.truth_at(traj[:, 0])
    return np.hypot(traj[:, 1] - gt[:, 0], traj[:, 2] - gt[:, 1]), wrap(traj[:, 3] - gt[:, 2])


def ate_rmse(traj: np.ndarray, run: Run) -> tuple[float, float]:
    """Absolute trajectory error RMSE (m) and yaw RMSE (rad). No alignment: map and world share the start pose."""
    pos, yaw = trajectory_errors(traj, run)
    return float(np.sqrt(np.mean(pos ** 2))), float(np.sqrt(np.mean(yaw ** 2)))


def observed_surface(world: World, run: Run, grid: OccupancyGrid, max_range: float = 12.0, rays: int = 360,
                     every: int = 5) -> np.ndarray:
    """Cells (on the grid's lattice) where noise-free rays from the true poses hit an obstacle."""
    hit = np.zeros(grid.shape, bool)
    angles = np.linspace(-math.pi, math.pi, rays, endpoint=False)
    for rev in run.revolutions[::every]:
        p = run.truth_at(rev.times[-1])[0]
        r = world.raycast(p[0], p[1], p[2] + angles, max_range)
        ok = np.isfinite(r)
        xy = np.column_stack([p[0] + r[ok] * np.cos(p[2] + angles[ok]), p[1] + r[ok] * np.sin(p[2] + angles[ok])])
        c = grid.cell_of(xy)
        inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < grid.shape[1]) & (c[:, 1] < grid.shape[0])
        hit[c[inside, 1], c[inside, 0]] = True
    return hit


def map_iou(grid: OccupancyGrid, world: World, run: Run, tolerance_cells: int = 1) -> float:
    """IoU of the map's occupied cells with the raster of the true obstacles, over the surfaces the robot saw.

    Truth T = raster of the obstacles (at the map's lattice) within one cell of a noise-free ray hit from the true
    trajectory (the unseen back sides and insides of obstacles cannot be mapped). Map M = cells with p > 0.5.
    With a tolerance of k cells: IoU = |T ∩ dilate_k(M)| / (|T| + |M \\ dilate_k(T)|), which is the plain IoU when
    k = 0 and counts a cell as matched when the other set has a cell within k cells of it.
    """
    raster, _ = world.rasterize(grid.resolution, tuple(grid.origin), grid.shape)
    seen = binary_dilation(observed_surface(world, run, grid), iterations=1)
    truth = raster & seen
    occ = grid.occupied()
    if tolerance_cells > 0:
        st = np.ones((3, 3), bool)
        occ_d = binary_dilation(occ, st, iterations=tolerance_cells)
        truth_d = binary_dilation(truth, st, iterations=tolerance_cells)
    else:
        occ_d, truth_d = occ, truth
    matched = np.count_nonzero(truth & occ_d)
    extra = np.count_nonzero(occ & ~truth_d)
    return matched / max(1, np.count_nonzero(truth) + extra)


def map_error(ref: np.ndarray, est: np.ndarray, reach: float = 5.0, revisit_radius: float = 3.0,
              segment: float = 10.0, spacing: float = 0.5, support: int = 5, tol: float = 0.05) -> dict:
    """How wrong a map is, from the reference alone (not from the SLAM's own verdict): the relative pose error of
    two poses of the run as the offset of a point `reach` m from the second, |dt| + reach * 2 sin(|dθ|/2) (dt, dθ:
    the estimate's pose of j in i's frame minus the reference's; no alignment), for poses every `spacing` m of the
    reference path. Two families of pairs: "local", at most `segment` m apart along the path (a stretch bent or
    stretched), and "revisit", farther apart along the path yet within `revisit_radius` m of each other in the
    reference (one place mapped twice, apart). Per family the worst offset that holds over `support` consecutive
    poses of both ends (a grey erosion of the pair matrix: one pose's glitch, in the reference or the estimate, is
    not a map error; a place mapped twice is, for every pose near it), its pair, and the raw worst. ref and est are
    (t, x, y, yaw) rows, matched by time within tol as the scorer (carmen_bench.py) matches them."""
    ref, est = np.asarray(ref, float).reshape(-1, 4), np.asarray(est, float).reshape(-1, 4)
    if not len(ref) or not len(est):
        raise ValueError(f"map_error needs poses: {len(ref)} reference rows, {len(est)} estimated")
    order = np.argsort(est[:, 0])
    et = est[order, 0]
    hi = np.clip(np.searchsorted(et, ref[:, 0]), 0, len(et) - 1)
    lo = np.maximum(hi - 1, 0)
    k = np.where(np.abs(et[lo] - ref[:, 0]) <= np.abs(et[hi] - ref[:, 0]), lo, hi)  # the nearest stamp
    ok = np.abs(et[k] - ref[:, 0]) <= tol
    if not ok.any():
        raise ValueError(f"map_error: no estimated pose within {tol} s of a reference pose")
    r, e, t = ref[ok, 1:], est[order[k[ok]], 1:], ref[ok, 0]
    path = np.r_[0.0, np.cumsum(np.hypot(*np.diff(r[:, :2], axis=0).T))]
    keep = np.r_[0, np.flatnonzero(np.diff(np.floor(path / spacing)) > 0) + 1]
    r, e, path, t = r[keep], e[keep], path[keep], t[keep]
    n = len(r)
    off = np.empty((n, n), np.float32)
    for a in range(0, n, 256):  # rows in blocks: n² pairs, a few thousand poses
        dr, de = _relative(r[a:a + 256, None], r[None]), _relative(e[a:a + 256, None], e[None])
        off[a:a + 256] = np.hypot(de[..., 0] - dr[..., 0], de[..., 1] - dr[..., 1]) \
            + reach * 2.0 * np.abs(np.sin(wrap(de[..., 2] - dr[..., 2]) / 2.0))
    sep = np.abs(path[None, :] - path[:, None])
    near = np.hypot(r[None, :, 0] - r[:, None, 0], r[None, :, 1] - r[:, None, 1]) <= revisit_radius
    upper = np.triu(np.ones((n, n), bool), 1)
    out: dict = {"poses": n, "reach_m": reach}
    for name, sel in (("local", upper & (sep <= segment)), ("revisit", upper & (sep > segment) & near)):
        if not sel.any():
            out[name] = None
            continue
        held = grey_erosion(np.where(sel, off, np.inf), size=(support, support), mode="nearest")
        held = np.where(sel & np.isfinite(held), held, -1.0)
        i, j = np.unravel_index(int(np.argmax(held)), held.shape)
        de, dr = _relative(e[i:i + 1], e[j:j + 1])[0], _relative(r[i:i + 1], r[j:j + 1])[0]
        out[name] = {"pairs": int(sel.sum()), "worst_m": round(float(held[i, j]), 3),
                     "worst_pair_m": round(float(off[i, j]), 3),
                     "worst_pair_dt_m": round(float(np.hypot(*(de[:2] - dr[:2]))), 3),
                     "worst_pair_dyaw_deg": round(float(np.degrees(abs(wrap(de[2] - dr[2])))), 2),
                     "worst_t": [round(float(t[i]), 3), round(float(t[j]), 3)],
                     "worst_ref_xy": [round(float(v), 2) for v in (*r[i, :2], *r[j, :2])],
                     "raw_worst_m": round(float(off[sel].max()), 3)}
    return out


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """b's pose in a's frame (x, y, yaw), broadcast over leading axes of the (..., 3) arrays."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], axis=-1)
