"""RPLidar A1 measurement model: one revolution of timed, noisy range samples from a moving robot.

Angles are returned counter-clockwise in the laser frame (REP-103). The real head spins clockwise seen from
above and reports clockwise angles on the wire; `wire_angle_deg` / `laser_angle_rad` (from the driver's protocol
module, re-exported here) convert between the two, so an emulated device and the driver agree exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from assistloc_host.lidar.protocol import laser_angle_rad, wire_angle_deg
from assistloc_host.sim.world import World

__all__ = ["LidarRevolution", "RPLidarA1Model", "laser_angle_rad", "wire_angle_deg"]

# pose_at(times) -> (x, y, yaw) arrays of the base_link in the map frame at those times.
PoseAtTime = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass
class LidarRevolution:
    """One revolution, in measurement order. range 0 = no return (as on the wire)."""

    angles: np.ndarray  # rad, CCW, laser frame
    ranges: np.ndarray  # m, 0 = no return
    times: np.ndarray  # s, per point
    quality: np.ndarray  # 0..63, 0 for no return
    start_time: float
    end_time: float


class RPLidarA1Model:
    """Samples a spinning single-beam range finder in a World.

    Each point is taken from the pose at its own time (the caller's pose_at), so motion during the revolution
    skews the scan exactly as on the real device. Noise: Gaussian range error with sigma = abs + rel * range,
    quantised to the wire's 0.25 mm; random dropouts; returns outside [min_range, max_range] read 0.
    """

    def __init__(self, world: World, rng: np.random.Generator, points_per_rev: int = 360,
                 rate_hz: float = 5.5, rate_jitter: float = 0.02, range_sigma_abs: float = 0.002,
                 range_sigma_rel: float = 0.005, dropout: float = 0.01, min_range: float = 0.15,
                 max_range: float = 12.0, mount: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        if not 360 <= points_per_rev <= 1450:
            raise ValueError(f"points_per_rev must be 360..1450 for an RPLidar A1, got {points_per_rev}")
        if not 2.0 <= rate_hz <= 10.0:
            raise ValueError(f"rate_hz must be 2..10 Hz for an RPLidar A1, got {rate_hz}")
        self.world = world
        self.rng = rng
        self.points_per_rev = points_per_rev
        self.rate_hz = rate_hz
        self.rate_jitter = rate_jitter
        self.range_sigma_abs = range_sigma_abs
        self.range_sigma_rel = range_sigma_rel
        self.dropout = dropout
        self.min_range = min_range
        self.max_range = max_range
        self.mount = mount
        self._wire_phase = 0.0  # wire angle (deg) of the next revolution's first point

    def revolution(self, t0: float, pose_at: PoseAtTime) -> LidarRevolution:
        """Measure one revolution starting at time t0; the next one starts at the returned end_time."""
        n = self.points_per_rev
        period = 1.0 / (self.rate_hz * (1.0 + self.rate_jitter * float(self.rng.standard_normal())))
        step = 360.0 / n
        # Samples are not locked to whole degrees: the first angle drifts from revolution to revolution.
        wire = self._wire_phase + step * np.arange(n) + self.rng.uniform(-0.1, 0.1, n) * step
        wire = np.mod(wire, 360.0)
        self._wire_phase = float(np.mod(self._wire_phase + self.rng.uniform(0.0, step), step))
        times = t0 + period * np.arange(n) / n
        angles = laser_angle_rad(wire)

        bx, by, byaw = (np.asarray(v, float) for v in pose_at(times))
        mx, my, myaw = self.mount
        c, s = np.cos(byaw), np.sin(byaw)
        lx, ly, lyaw = bx + c * mx - s * my, by + s * mx + c * my, byaw + myaw
        true_r = self.world.raycast(lx, ly, lyaw + angles)

        sigma = self.range_sigma_abs + self.range_sigma_rel * np.where(np.isfinite(true_r), true_r, 0.0)
        r = true_r + sigma * self.rng.standard_normal(n)
        r = np.round(r * 4000.0) / 4000.0  # distance_q2 on the wire: 0.25 mm steps
        valid = np.isfinite(r) & (r >= self.min_range) & (r <= self.max_range) & (self.rng.random(n) >= self.dropout)
        ranges = np.where(valid, r, 0.0)
        quality = np.where(valid, np.clip(np.round(60.0 - 3.0 * np.where(valid, r, 0.0)), 10, 63), 0).astype(np.uint8)
        return LidarRevolution(angles, ranges, times, quality, float(t0), float(t0 + period))
