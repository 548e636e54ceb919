"""Differential-drive kinematics: body speeds (v, w) to wheel speeds and back, with curvature-keeping saturation."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DiffDrive:
    """Wheels of radius r on an axle of length b: left = (v - w b/2) / r, right = (v + w b/2) / r (rad/s).

    max_wheel_speed (rad/s) saturates both wheels by the same factor, so the commanded curvature w / v is kept and
    the robot drives the intended arc, only slower.
    """

    wheel_radius: float
    wheel_base: float
    max_wheel_speed: float = math.inf

    def __post_init__(self) -> None:
        if not self.wheel_radius > 0 or not self.wheel_base > 0:
            raise ValueError(f"wheel_radius and wheel_base must be > 0, got {self.wheel_radius}, {self.wheel_base}")
        if not self.max_wheel_speed > 0:
            raise ValueError(f"max_wheel_speed must be > 0, got {self.max_wheel_speed}")

    def wheel_speeds(self, v: float, w: float) -> tuple[float, float]:
        """(left, right) wheel speeds in rad/s for body speed v (m/s) and turn rate w (rad/s)."""
        half = 0.5 * w * self.wheel_base
        left = (v - half) / self.wheel_radius
        right = (v + half) / self.wheel_radius
        peak = max(abs(left), abs(right))
        if peak > self.max_wheel_speed:
            scale = self.max_wheel_speed / peak
            left, right = left * scale, right * scale
        return left, right

    def body_speeds(self, left: float, right: float) -> tuple[float, float]:
        """(v, w) of the body for wheel speeds in rad/s (the inverse of wheel_speeds without saturation)."""
        v = 0.5 * (left + right) * self.wheel_radius
        w = (right - left) * self.wheel_radius / self.wheel_base
        return v, w

    @property
    def max_speed(self) -> float:
        """Top straight-line speed in m/s."""
        return self.max_wheel_speed * self.wheel_radius

    @property
    def max_turn_rate(self) -> float:
        """Top in-place turn rate in rad/s."""
        return 2.0 * self.max_wheel_speed * self.wheel_radius / self.wheel_base
