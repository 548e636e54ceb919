"""The thesis' go_to_point controller (turn, then drive straight): the baseline the smoother controller is judged by."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from .waypoints import Point, Pose, as_checkpoints, as_points, wrap_angle

TURN = "turn"
DRIVE = "drive"
DONE = "done"


class GoToPoint:
    """Turn in place at turn_rate until |bearing error| <= yaw_tolerance, then drive at constant speed with no
    steering; turn again if the error grows past yaw_tolerance; the waypoint counts within goal_tolerance.

    Speeds from the thesis: lead 0.25 m/s, 0.4 rad/s; client 0.5 m/s, 0.7 rad/s (see `lead()`, `client()`).
    """

    def __init__(self, speed: float, turn_rate: float, yaw_tolerance: float = math.pi / 30,
                 goal_tolerance: float = 0.1) -> None:
        if not (speed > 0 and turn_rate > 0 and yaw_tolerance > 0 and goal_tolerance > 0):
            raise ValueError("speed, turn_rate, yaw_tolerance and goal_tolerance must all be > 0")
        self.speed = speed
        self.turn_rate = turn_rate
        self.yaw_tolerance = yaw_tolerance
        self.goal_tolerance = goal_tolerance
        self.path: list[Point] = []
        self.checkpoints: list[int] = []
        self.reached: list[int] = []
        self.index = 0
        self.state = DONE

    @classmethod
    def lead(cls) -> "GoToPoint":
        return cls(speed=0.25, turn_rate=0.4)

    @classmethod
    def client(cls) -> "GoToPoint":
        return cls(speed=0.5, turn_rate=0.7)

    def follow(self, path: Iterable[Sequence[float]], checkpoints: Iterable[int] | None = None) -> None:
        """Visit every point of path in order; `reached` lists the checkpoint indices passed (default: all)."""
        self.path = as_points(path)
        self.checkpoints = as_checkpoints(checkpoints, len(self.path))
        self.reached = []
        self.index = 0
        self.state = TURN

    @property
    def done(self) -> bool:
        return self.state == DONE

    @property
    def target(self) -> Point | None:
        return None if self.done else self.path[self.index]

    def halt(self) -> None:
        """Stopped from outside: nothing to forget, the baseline has no speed memory."""

    def update(self, t: float, pose: Pose) -> tuple[float, float]:
        """Speed command (v m/s, w rad/s) for the pose at time t."""
        x, y, yaw = pose
        while not self.done:
            tx, ty = self.path[self.index]
            if math.hypot(tx - x, ty - y) > self.goal_tolerance:
                break
            if self.index in self.checkpoints:
                self.reached.append(self.index)
            self.index += 1
            self.state = DONE if self.index == len(self.path) else TURN
        if self.done:
            return 0.0, 0.0
        error = wrap_angle(math.atan2(ty - y, tx - x) - yaw)
        if abs(error) > self.yaw_tolerance:
            self.state = TURN
        elif self.state == TURN:
            self.state = DRIVE
        if self.state == TURN:
            return 0.0, math.copysign(self.turn_rate, error)
        return self.speed, 0.0
