"""Progress watchdog: a route that commands motion but gets no closer to its waypoint, or whose wheels do not
turn when told to, is stuck; the navigator then backs off, replans once, and fails the route if it stays stuck."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .waypoints import Point, Pose

NO_PROGRESS = "no progress"
STALLED = "wheels stalled"


@dataclass(frozen=True)
class ProgressConfig:
    """Thresholds (m, s, m/s, rad/s); docs/navigation.md "Progress watchdog" derives them from the robots' speeds.

    window: seconds of commanded translation within which the distance to the waypoint must shrink by
    min_progress (turning in place and standing still do not count; a robot at the slowest speed any controller
    commands, PurePursuitLimits.min_speed 0.05 m/s, covers 0.5 m in it). stall_time: seconds the encoders may
    report less than stall_ratio of the commanded speed (the motors reach speed in well under 0.5 s).
    backoff_*: the recovery reverses this far along the way it came before replanning.
    """

    window: float = 10.0
    min_progress: float = 0.15
    min_speed: float = 0.02
    min_turn_rate: float = 0.1
    stall_time: float = 3.0
    stall_ratio: float = 0.2
    backoff_distance: float = 0.15
    backoff_speed: float = 0.1

    def __post_init__(self) -> None:
        for name in ("window", "min_progress", "min_speed", "min_turn_rate", "stall_time", "stall_ratio",
                     "backoff_distance", "backoff_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ProgressConfig.{name} must be > 0, got {getattr(self, name)}")


class ProgressWatchdog:
    """Two tests on one waypoint: distance-to-waypoint decrease of min_progress per `window` seconds of commanded
    translation, and encoder speed >= stall_ratio x commanded speed within stall_time. update() returns which
    one tripped (NO_PROGRESS or STALLED), else None; reset() forgets everything (new waypoint, pause, replan)."""

    def __init__(self, config: ProgressConfig | None = None) -> None:
        self.config = config or ProgressConfig()
        self.reset()

    def reset(self) -> None:
        self._target: Point | None = None
        self._best = math.inf        # distance to the target when progress was last made
        self._driven = 0.0           # seconds of commanded translation since then
        self._stall_since: float | None = None
        self._t: float | None = None
        self.since: float | None = None  # time progress was last made on this waypoint (None before any update)

    def update(self, t: float, pose: Pose, target: Point, command: tuple[float, float],
               measured: tuple[float, float] | None = None) -> str | None:
        """pose: the estimate steered by; target: the waypoint driven to; command: (v, w) sent; measured:
        (v, w) from the wheel encoders now, None if the robot has none or they are silent."""
        cfg = self.config
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        if target != self._target:
            self._target, self._best, self._driven, self._stall_since = target, math.inf, 0.0, None
            self.since = t
        d = math.hypot(target[0] - pose[0], target[1] - pose[1])
        v, w = command
        if d <= self._best - cfg.min_progress:  # the first update after a reset always counts (best = inf)
            self._best, self._driven, self.since = d, 0.0, t
        elif abs(v) >= cfg.min_speed:
            self._driven += dt
        if self._driven >= cfg.window:
            return NO_PROGRESS
        if self._stalled(t, v, w, measured):
            return STALLED
        return None

    def _stalled(self, t: float, v: float, w: float, measured: tuple[float, float] | None) -> bool:
        cfg = self.config
        if measured is None:
            self._stall_since = None
            return False
        mv, mw = measured
        if abs(v) >= cfg.min_speed:
            slow = abs(mv) < cfg.stall_ratio * abs(v)
        elif abs(w) >= cfg.min_turn_rate:
            slow = abs(mw) < cfg.stall_ratio * abs(w)
        else:
            slow = False  # nothing commanded: standing still is what was asked
        if not slow:
            self._stall_since = None
            return False
        if self._stall_since is None:
            self._stall_since = t
        return t - self._stall_since >= cfg.stall_time
