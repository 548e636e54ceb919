"""Safety stop: halt when a lidar point lies on the robot's swept path within the stopping distance."""

from __future__ import annotations

import math

import numpy as np


class SafetyMonitor:
    """Clearance = arc length the robot disc (radius + margin) can travel on its current arc (curvature w / v)
    before it touches a scan point; stop when clearance <= safety_distance + v^2 / (2 max_decel).

    Turning in place (v = 0) is always allowed: the footprint is a disc. Points closer than min_range are the
    robot's own body or sensor noise and are ignored, as are non-finite points.
    """

    def __init__(self, robot_radius: float, safety_distance: float = 0.2, max_decel: float = 0.5,
                 margin: float = 0.02, min_range: float = 0.05) -> None:
        if not (robot_radius > 0 and safety_distance >= 0 and max_decel > 0 and margin >= 0 and min_range >= 0):
            raise ValueError("robot_radius and max_decel must be > 0; safety_distance, margin, min_range >= 0")
        self.half_width = robot_radius + margin
        self.safety_distance = safety_distance
        self.max_decel = max_decel
        self.min_range = min_range

    def stopping_distance(self, v: float) -> float:
        return self.safety_distance + v * v / (2.0 * self.max_decel)

    def should_stop(self, v: float, w: float, points: np.ndarray) -> bool:
        """True if the command (v, w) would bring an obstacle point (base_link, shape (N, 2)) too close."""
        return self.clearance(v, w, points) <= self.stopping_distance(v)

    def clearance(self, v: float, w: float, points: np.ndarray) -> float:
        """Free travel (m) along the arc of (v, w) before the footprint meets a point; inf if none ahead."""
        if abs(v) < 1e-6:
            return math.inf
        pts = np.asarray(points, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) >= self.min_range]
        if v < 0:  # backwards: mirror x so the motion is forwards on the same circle
            pts = pts * np.array([-1.0, 1.0])
        x, y = pts[:, 0], pts[:, 1]
        big = self.half_width
        k = w / v
        if abs(k) < 1e-6:
            hit = (x > 0) & (np.abs(y) < big)
            travel = x[hit] - np.sqrt(big * big - y[hit] ** 2)
        else:
            rho = 1.0 / k  # signed radius; centre at (0, rho)
            r = np.hypot(x, y - rho)
            off = r - abs(rho)
            hit = np.abs(off) < big
            # Angle swept from the robot (at angle -pi/2 or +pi/2 about the centre) to the point along the motion.
            phi = np.arctan2(y - rho, x)
            swept = (phi + math.pi / 2) if rho > 0 else (math.pi / 2 - phi)
            swept = np.mod(swept, 2.0 * math.pi)
            hit &= swept <= math.pi
            travel = swept[hit] * abs(rho) - np.sqrt(big * big - off[hit] ** 2)
        return float(np.maximum(travel, 0.0).min()) if travel.size else math.inf
