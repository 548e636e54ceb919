"""Magnetometer field model: earth field rotated into the sensor frame, local disturbances, soft and hard iron,
white noise. Output in gauss, sensor frame = base_link (x forward, y left, z up)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from assistloc_host.sim.zones import Area


@dataclass(frozen=True)
class Disturbance:
    """Extra field (map frame, gauss) added inside an area, e.g. near steel shelving or a radiator."""

    area: Area
    field: tuple[float, float, float]


@dataclass
class MagnetometerParams:
    # Aalborg (IGRF): about 0.17 G horizontal, 0.47 G vertical (down); declination +0.0587 rad (FACTS 4).
    horizontal: float = 0.17
    vertical: float = 0.47
    north_yaw: float = math.pi / 2  # map-frame direction of magnetic north (map +y points north by default)
    hard_iron: tuple[float, float, float] = (0.0, 0.0, 0.0)  # gauss, sensor frame
    soft_iron: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    noise: float = 0.0  # gauss, std per axis
    disturbances: tuple[Disturbance, ...] = field(default_factory=tuple)


class Magnetometer:
    """m = S R(yaw)^T (B_earth + B_disturbance) + h + n."""

    def __init__(self, p: MagnetometerParams, rng: np.random.Generator) -> None:
        self.p = p
        self.rng = rng
        self.soft = np.asarray(p.soft_iron, float)
        if self.soft.shape != (3, 3):
            raise ValueError(f"soft_iron must be a 3x3 matrix, got shape {self.soft.shape}")
        self.hard = np.asarray(p.hard_iron, float)
        self.earth = np.array([p.horizontal * math.cos(p.north_yaw), p.horizontal * math.sin(p.north_yaw),
                               -p.vertical])

    def field(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        b = self.earth.copy()
        for d in self.p.disturbances:
            if d.area.contains(x, y):
                b += d.field
        c, s = math.cos(yaw), math.sin(yaw)
        body = np.array([c * b[0] + s * b[1], -s * b[0] + c * b[1], b[2]])
        m = self.soft @ body + self.hard
        if self.p.noise > 0.0:
            m = m + self.rng.standard_normal(3) * self.p.noise
        return float(m[0]), float(m[1]), float(m[2])

    def heading(self, mx: float, my: float) -> float:
        """Yaw a naive compass reads from a field sample: north_yaw - atan2(my, mx)."""
        h = self.p.north_yaw - math.atan2(my, mx)
        return math.atan2(math.sin(h), math.cos(h))
