"""Pure pursuit along a polyline with speed and acceleration limits: the smooth waypoint follower."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from .waypoints import Point, Pose, as_checkpoints, as_points


@dataclass(frozen=True)
class PurePursuitLimits:
    """Speed limits (m/s, rad/s), acceleration limits (m/s^2, rad/s^2) and geometry (m, rad)."""

    max_speed: float = 0.5
    max_turn_rate: float = 1.5
    max_accel: float = 0.5
    max_turn_accel: float = 3.0
    lookahead: float = 0.35
    goal_tolerance: float = 0.1
    min_speed: float = 0.05
    rotate_angle: float = math.pi / 2  # a target further off the heading than this is faced by turning in place

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_turn_rate", "max_accel", "max_turn_accel", "lookahead", "goal_tolerance",
                     "rotate_angle"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_speed <= self.max_speed:
            raise ValueError(f"min_speed must be in [0, max_speed], got {self.min_speed}")


class PurePursuit:
    """Steer along the arc through the lookahead point: curvature k = 2 y_l / d_l^2 (target in base_link).

    The lookahead point runs along the path but never past the next checkpoint, so every checkpoint is passed
    within goal_tolerance; points between checkpoints (planner vertices) are only steered by. The speed is the
    smallest of max_speed, max_turn_rate / |k| (keeps the arc) and sqrt(2 a d) to stop at the last point.
    """

    def __init__(self, limits: PurePursuitLimits | None = None) -> None:
        self.limits = limits or PurePursuitLimits()
        self.path: list[Point] = []
        self.checkpoints: list[int] = []
        self.reached: list[int] = []
        self.index = 0  # end point of the segment being followed
        self._start: Point | None = None
        self._tail: list[float] = []  # path length from point i to the last point
        self._t: float | None = None
        self._cmd = (0.0, 0.0)
        self._done = True

    def follow(self, path: Iterable[Sequence[float]], checkpoints: Iterable[int] | None = None) -> None:
        """Follow path from wherever the robot is; `reached` lists the checkpoint indices passed (default: all).

        Keeps the current speed, so a replanned path continues smoothly.
        """
        self.path = as_points(path)
        self.checkpoints = as_checkpoints(checkpoints, len(self.path))
        self.reached = []
        self.index = 0
        self._start = None
        tail = [0.0] * len(self.path)
        for i in range(len(self.path) - 2, -1, -1):
            tail[i] = tail[i + 1] + math.dist(self.path[i], self.path[i + 1])
        self._tail = tail
        self._done = False

    @property
    def done(self) -> bool:
        return self._done

    @property
    def target(self) -> Point | None:
        return None if self._done else self.path[self.index]

    def update(self, t: float, pose: Pose) -> tuple[float, float]:
        """Speed command (v m/s, w rad/s) for the pose at time t, within the speed and acceleration limits."""
        dt = 0.0 if self._t is None else t - self._t
        if dt < 0:
            raise ValueError(f"time went backwards: {t} after {self._t}")
        self._t = t
        x, y, yaw = pose
        if self._start is None:
            self._start = (x, y)
        if not self._done:
            self._advance(x, y)
        if self._done:
            return self._limit(0.0, 0.0, dt)
        tx, ty = self._lookahead_point(x, y)
        c, s = math.cos(yaw), math.sin(yaw)
        lx = c * (tx - x) + s * (ty - y)
        ly = -s * (tx - x) + c * (ty - y)
        alpha = math.atan2(ly, lx)
        lim = self.limits
        if abs(alpha) > lim.rotate_angle:
            # Turn in place, slowing so the turn ends facing the target instead of overshooting.
            w = math.copysign(min(lim.max_turn_rate, math.sqrt(2.0 * lim.max_turn_accel * abs(alpha))), alpha)
            return self._limit(0.0, w, dt)
        d2 = lx * lx + ly * ly
        k = 2.0 * ly / d2 if d2 > 1e-12 else 0.0
        remaining = math.hypot(self.path[self.index][0] - x, self.path[self.index][1] - y) + self._tail[self.index]
        v = min(lim.max_speed, math.sqrt(2.0 * lim.max_accel * remaining))
        if abs(k) > 1e-9:
            v = min(v, lim.max_turn_rate / abs(k))
        v = max(v, lim.min_speed)
        return self._limit(v, k * v, dt, keep_curvature=True)

    def _advance(self, x: float, y: float) -> None:
        """Move the segment index past vertices inside the lookahead circle; tick off checkpoints in tolerance."""
        lim = self.limits
        while True:
            px, py = self.path[self.index]
            d = math.hypot(px - x, py - y)
            if self.index in self.checkpoints:
                if d > lim.goal_tolerance:
                    return
                self.reached.append(self.index)
                if self.index == len(self.path) - 1:
                    self._done = True
                    return
            elif d > lim.lookahead and self._segment_param(x, y) < 1.0:
                return
            self._start = self.path[self.index]
            self.index += 1

    def _segment_param(self, x: float, y: float) -> float:
        """Projection parameter of the robot on the current segment (0 at its start, 1 at its end)."""
        ax, ay = self._start
        bx, by = self.path[self.index]
        ll = (bx - ax) ** 2 + (by - ay) ** 2
        return 1.0 if ll < 1e-18 else ((x - ax) * (bx - ax) + (y - ay) * (by - ay)) / ll

    def _lookahead_point(self, x: float, y: float) -> Point:
        """Furthest point of the current segment on the lookahead circle; the segment end if the circle misses."""
        ax, ay = self._start
        bx, by = self.path[self.index]
        ex, ey = bx - ax, by - ay
        fx, fy = ax - x, ay - y
        a = ex * ex + ey * ey
        if a < 1e-18:
            return bx, by
        b = 2.0 * (fx * ex + fy * ey)
        c = fx * fx + fy * fy - self.limits.lookahead ** 2
        disc = b * b - 4.0 * a * c
        if disc < 0:
            return bx, by
        s = (-b + math.sqrt(disc)) / (2.0 * a)
        if s >= 1.0 or s < 0.0:
            return bx, by
        return ax + s * ex, ay + s * ey

    def _limit(self, v: float, w: float, dt: float, keep_curvature: bool = False) -> tuple[float, float]:
        """Clamp the command to the speed and acceleration limits; optionally keep w / v while slowing down."""
        lim = self.limits
        v0, w0 = self._cmd
        k = w / v if keep_curvature and abs(v) > 1e-9 else None
        v = min(max(v, v0 - lim.max_accel * dt), v0 + lim.max_accel * dt)
        if k is not None:
            w = k * v
        w = max(-lim.max_turn_rate, min(lim.max_turn_rate, w))
        w = min(max(w, w0 - lim.max_turn_accel * dt), w0 + lim.max_turn_accel * dt)
        self._cmd = (v, w)
        return self._cmd

    def halt(self) -> None:
        """The robot was stopped from outside (safety check): accelerate from standstill on the next update."""
        self._cmd = (0.0, 0.0)
