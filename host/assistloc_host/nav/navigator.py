"""Navigator: goals (order nodes) + map + pose + lidar scan in, speed command and progress out."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .costmap import Costmap
from .occupancy import OccupancyMap
from .planner import GlobalPlanner, NoPathError
from .progress import STALLED, ProgressConfig, ProgressWatchdog
from .pure_pursuit import PurePursuit
from .safety import SafetyMonitor
from .waypoints import Point, Pose, as_points

IDLE = "idle"
DRIVING = "driving"
BLOCKED = "blocked"
NO_PROGRESS = "no_progress"  # stuck (no progress or stalled wheels): backing off, then replanning once
DONE = "done"
FAILED = "failed"


class Controller(Protocol):
    """What the Navigator needs of a waypoint controller (PurePursuit and GoToPoint both fit)."""

    reached: list[int]
    index: int

    def follow(self, path: Iterable[Sequence[float]], checkpoints: Iterable[int] | None = None) -> None: ...

    def update(self, t: float, pose: Pose) -> tuple[float, float]: ...

    def halt(self) -> None: ...

    @property
    def done(self) -> bool: ...


@dataclass(frozen=True)
class NavigatorConfig:
    """Footprint and margins (m), lidar handling, and how often a blocked navigator retries planning (s)."""

    robot_radius: float = 0.15
    padding: float = 0.1  # extra clearance so the controller may cut planner corners
    unknown_is_obstacle: bool = False
    safety_distance: float = 0.2
    max_decel: float = 0.5
    mark_scan_obstacles: bool = True  # write lidar hits that the map lacks into the costmap and replan
    mark_range: float = 1.5
    map_match_distance: float = 0.1  # a hit this close to a mapped obstacle is that obstacle
    replan_period: float = 1.0
    # Plans keep uncertainty_sigmas x the position sigma along the covariance's major axis (up to
    # max_uncertainty_margin) further from known obstacles, where the map leaves room; the safety stop is unchanged.
    uncertainty_sigmas: float = 2.0
    max_uncertainty_margin: float = 0.3
    # A leg is first planned with this much extra clearance (if larger than the covariance's margin), for an
    # estimate whose covariance understates its error; where the map leaves no room, with the covariance's margin,
    # then with the plain inflation.
    preferred_margin: float = 0.0
    progress: ProgressConfig = field(default_factory=ProgressConfig)


@dataclass
class NavProgress:
    """state: idle | driving | blocked | no_progress | done | failed; node_index: the node being driven to
    (len(goals) when done); reached: node indices passed, in order; error: why blocked, stuck or failed, else None."""

    state: str = IDLE
    node_index: int = 0
    reached: list[int] = field(default_factory=list)
    error: str | None = None


class Navigator:
    """Plans through the goal nodes on the costmap (straight lines without a map), follows with the controller,
    replans when the map or the lidar shows the path blocked, and overrides the command with the safety stop.
    A progress watchdog catches a robot that is told to move and does not: it backs off and replans once per
    node, and fails the route if it is stuck again before reaching that node."""

    def __init__(self, config: NavigatorConfig | None = None, controller: Controller | None = None,
                 occupancy: OccupancyMap | None = None) -> None:
        self.config = config or NavigatorConfig()
        self.controller = controller or PurePursuit()
        self.safety = SafetyMonitor(self.config.robot_radius, self.config.safety_distance, self.config.max_decel)
        self.progress = NavProgress()
        self.goals: list[Point] = []
        self.path: list[Point] = []
        self.costmap: Costmap | None = None
        self._occupancy: OccupancyMap | None = None
        self._static_obstacle: np.ndarray | None = None
        self._node_of: dict[int, int] = {}  # path index of a checkpoint -> goal node index
        self._reached_before: list[int] = []  # nodes reached on earlier plans
        self._replan = False
        self._next_replan = -math.inf
        self._pose: Pose | None = None
        self.safety_stopped = False  # the last update's command was overridden by the safety stop
        # the last update's watchdog found the wheels stalled while driving forward: the footprint touches something
        # in front (what a contact measurement takes, `RangeLocalizer.contact`)
        self.stalled_forward = False
        self.watchdog = ProgressWatchdog(self.config.progress)
        self._recovered_at: int | None = None  # node index whose one recovery has been used
        self._stuck_since = -math.inf  # last progress before that recovery
        self._backoff_until = -math.inf
        self.position_cov: np.ndarray | None = None  # 2x2 map-frame covariance of the pose steered by
        self.set_map(occupancy)

    # ------------------------------------------------------------------ inputs
    def set_map(self, occupancy: OccupancyMap | None) -> None:
        """New or updated map (None: drive straight between nodes); a route under way is replanned on it (the old
        plan did not know it: it may pass closer to an obstacle than the inflation, or miss a shorter way)."""
        self._occupancy = occupancy
        self._fresh_costmap()
        if self.progress.state in (DRIVING, BLOCKED):
            self._replan = True
            self._next_replan = -math.inf

    def set_goals(self, nodes: Iterable[Sequence[float]]) -> None:
        """Drive through these map-frame (x, y) nodes in order; planning happens on the next update."""
        self.goals = as_points(nodes, "nodes")
        self.progress = NavProgress(state=DRIVING)
        self.path = []
        self._reached_before = []
        self._replan = True
        self._next_replan = -math.inf
        self._forget_stuck()

    def hold(self) -> None:
        """No route to drive (a robot placed for its sensors only): stand still, reported as done at once."""
        self.cancel()
        self.progress = NavProgress(state=DONE)

    def cancel(self) -> None:
        """Drop the goals; the next updates command a standstill."""
        self.goals, self.path = [], []
        self.progress = NavProgress()
        self._replan = False
        self.controller.halt()
        self._forget_stuck()

    # ------------------------------------------------------------------ step
    def update(self, t: float, pose: Pose, scan: np.ndarray | None = None,
               odom: tuple[float, float] | None = None) -> tuple[float, float]:
        """Speed command (v m/s, w rad/s) at time t; scan: lidar points (N, 2) in base_link, if the robot has one;
        odom: the (v, w) the wheel encoders measure now, None if unknown."""
        prog = self.progress
        self._pose = pose
        self.safety_stopped = self.stalled_forward = False
        if prog.state in (IDLE, FAILED):
            return 0.0, 0.0
        if prog.state == NO_PROGRESS:
            return self._back_off(t, scan)
        if scan is not None:
            scan = np.asarray(scan, float).reshape(-1, 2)
            if self.config.mark_scan_obstacles and self.costmap is not None and prog.state != DONE:
                self._mark_scan(pose, scan)
        if self._replan and t >= self._next_replan:
            self._plan(t, pose)
        if not self.path:
            self.watchdog.reset()
            return 0.0, 0.0
        v, w = self.controller.update(t, pose)  # after the last node the controller brakes to a standstill
        self._sync_progress()
        self.safety_stopped = scan is not None and self.safety.should_stop(v, w, scan)
        if self.safety_stopped:
            self.controller.halt()
            self.watchdog.reset()  # blocked is its own state, with its own time limit
            if prog.state != DONE:
                prog.state, prog.error = BLOCKED, "blocked: obstacle inside the safety distance"
            return 0.0, 0.0
        if prog.state == BLOCKED and not self._replan:
            prog.state, prog.error = DRIVING, None
        if prog.state == DRIVING and not self.controller.done:
            return self._watch(t, pose, (v, w), odom)
        self.watchdog.reset()
        return v, w

    # ------------------------------------------------------------------ stuck
    def _watch(self, t: float, pose: Pose, command: tuple[float, float],
               odom: tuple[float, float] | None) -> tuple[float, float]:
        """Feed the watchdog the waypoint being driven to; on a trip start the node's one recovery, or fail."""
        prog = self.progress
        target = self.path[min(self.controller.index, len(self.path) - 1)]
        why = self.watchdog.update(t, pose, target, command, odom)
        if why is None:
            return command
        self.stalled_forward = why == STALLED and command[0] >= self.config.progress.min_speed
        since = self.watchdog.since if self.watchdog.since is not None else t
        where = f"at ({pose[0]:.2f}, {pose[1]:.2f})"
        self.controller.halt()
        self.watchdog.reset()
        if self._recovered_at != prog.node_index:
            self._recovered_at, self._stuck_since = prog.node_index, since
            cfg = self.config.progress
            self._backoff_until = t + cfg.backoff_distance / cfg.backoff_speed
            prog.state, prog.error = NO_PROGRESS, f"{why} for {t - since:.0f} s {where}: backing off to replan"
            return self._back_off(t, None)
        stuck_s = t - self._stuck_since  # since the last progress before the recovery
        prog.state, prog.error = FAILED, f"made no progress for {stuck_s:.0f} s {where} ({why}, after one recovery)"
        self.path, self._replan = [], False
        return 0.0, 0.0

    def _back_off(self, t: float, scan: np.ndarray | None) -> tuple[float, float]:
        """Reverse straight back (the way the robot came) until the back-off time is up, then replan."""
        v = -self.config.progress.backoff_speed
        if scan is not None and self.safety.should_stop(v, 0.0, np.asarray(scan, float).reshape(-1, 2)):
            self._backoff_until = t  # something behind: replan from here
        if t < self._backoff_until:
            return v, 0.0
        self.progress.state = DRIVING  # the error stays until the new plan is made
        self._replan, self._next_replan = True, -math.inf
        return 0.0, 0.0

    def _forget_stuck(self) -> None:
        self.watchdog.reset()
        self._recovered_at = None
        self._backoff_until = -math.inf

    # ------------------------------------------------------------------ internals
    def _fresh_costmap(self) -> None:
        cfg = self.config
        self.costmap = None if self._occupancy is None else Costmap(
            self._occupancy, cfg.robot_radius, cfg.padding, cfg.unknown_is_obstacle)
        self._static_obstacle = None if self.costmap is None else self.costmap.obstacle.copy()

    def _plan(self, t: float, pose: Pose) -> None:
        """Path from the pose through the remaining nodes; on failure wait, then retry without old lidar marks."""
        prog = self.progress
        first = prog.node_index
        try:
            path, checkpoints = self._route(pose, self.goals[first:])
        except NoPathError as exc:
            marked = self.costmap is not None and bool((self.costmap.obstacle != self._static_obstacle).any())
            if not marked:
                prog.state, prog.error = FAILED, f"no path: {exc}"
                self._replan = False
                return
            self._fresh_costmap()  # the lidar marks may be stale; the next scans add the real ones again
            prog.state, prog.error = BLOCKED, f"no path: {exc}"
            self._next_replan = t + self.config.replan_period
            self.path = []
            return
        self.path = path
        self._node_of = {c: first + k for k, c in enumerate(checkpoints)}
        self._reached_before = list(prog.reached)
        self.controller.follow(path, checkpoints)
        self._replan = False
        self.watchdog.reset()
        if prog.state == BLOCKED or prog.error is not None:
            prog.state, prog.error = DRIVING, None

    def _route(self, pose: Pose, nodes: list[Point]) -> tuple[list[Point], list[int]]:
        """Concatenated plans pose -> node 0 -> node 1 ..., and the path index of every node."""
        if self.costmap is None:
            return list(nodes), list(range(len(nodes)))
        margins = {self.uncertainty_margin(), self.config.preferred_margin}
        # most clearance first; the plain inflation last (it still guarantees the footprint fits)
        costmaps = [self.costmap.grown(m) for m in sorted(margins, reverse=True)
                    if m > 0.5 * self.costmap.resolution]
        return self._route_on(costmaps + [self.costmap], pose, nodes)

    def _on_map(self, *points: Point) -> bool:
        """Every point inside the map's grid. A client's map covers only what the lead saw: a leg that leaves it is
        driven straight, as it was before there was a map (the planner counts outside the grid as blocked)."""
        xs, ys = np.asarray(points, float).T
        return bool(np.all(self.costmap.occupancy.inside(*self.costmap.world_to_cell(xs, ys))))

    def uncertainty_margin(self) -> float:
        """k sqrt(largest eigenvalue of P), bounded: extra clearance (m) for an estimate this uncertain."""
        cfg = self.config
        cov = self.position_cov
        if cov is None or not np.all(np.isfinite(cov)):
            return 0.0 if cov is None else cfg.max_uncertainty_margin
        major = math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(cov, float)[:2, :2])[-1]), 0.0))
        return min(cfg.uncertainty_sigmas * major, cfg.max_uncertainty_margin)

    def _route_on(self, costmaps: list[Costmap], pose: Pose, nodes: list[Point]) -> tuple[list[Point], list[int]]:
        """_route's plans: each leg on the first costmap that has a path for it; a leg the route repeats (a looped
        route) is planned once."""
        planners = [GlobalPlanner(c) for c in costmaps]
        path: list[Point] = [(float(pose[0]), float(pose[1]))]
        checkpoints = []
        legs: dict[tuple[Point, Point], list[Point]] = {}
        for node in nodes:
            key = (path[-1], node)
            if key not in legs:
                legs[key] = _first_plan(planners, *key) if self._on_map(*key) else list(key)
            path.extend(legs[key][1:])
            checkpoints.append(len(path) - 2)  # index in the path without the leading pose
        return path[1:], checkpoints

    def _mark_scan(self, pose: Pose, scan: np.ndarray) -> None:
        """Add lidar hits within mark_range that no mapped obstacle explains; replan if the path is now blocked."""
        cfg = self.config
        r = np.hypot(scan[:, 0], scan[:, 1])
        near = scan[np.isfinite(r) & (r <= cfg.mark_range) & (r >= self.safety.min_range)]
        if near.size == 0:
            return
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        mx = x + c * near[:, 0] - s * near[:, 1]
        my = y + s * near[:, 0] + c * near[:, 1]
        cm = self.costmap
        reach = int(math.ceil(cfg.map_match_distance / cm.resolution))
        row, col = cm.world_to_cell(mx, my)
        explained = np.zeros(row.shape, bool)
        for dr in range(-reach, reach + 1):
            for dc in range(-reach, reach + 1):
                rr, cc = row + dr, col + dc
                ok = cm.occupancy.inside(rr, cc)
                explained[ok] |= self._static_obstacle[rr[ok], cc[ok]]
        if cm.add_obstacles(mx[~explained], my[~explained]) and not self._replan and self._path_blocked():
            self._replan = True

    def _path_blocked(self) -> bool:
        """True if the rest of the path (from the robot, unless it stands in the inflation) crosses an obstacle."""
        cm = self.costmap
        if cm is None or not self.path:
            return False
        rest = self.path[self.controller.index:]
        if self._pose is not None and not cm.is_blocked(self._pose[0], self._pose[1]):
            rest = [(self._pose[0], self._pose[1])] + rest
        return not cm.path_free(rest)

    def _sync_progress(self) -> None:
        prog = self.progress
        prog.reached = self._reached_before + [self._node_of[i] for i in self.controller.reached
                                               if i in self._node_of]
        if prog.reached:
            prog.node_index = prog.reached[-1] + 1
        if self.controller.done and prog.node_index >= len(self.goals) and prog.state != DONE:
            prog.state, prog.error = DONE, None


def _first_plan(planners: list[GlobalPlanner], start: Point, goal: Point) -> list[Point]:
    """The plan of the first planner that finds one; the last one's NoPathError if none does."""
    for planner in planners[:-1]:
        try:
            return planner.plan(start, goal)
        except NoPathError:
            pass  # too tight with this margin
    return planners[-1].plan(start, goal)
