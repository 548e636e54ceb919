"""A synthetic thesis-maze GoT world (FACTS §3) to validate fingerprinting without the full simulator.

Five beacons at 5 m height, beacon 0 reporting its range x1.1 inside a zone around it, Gaussian range noise,
the 1-10 m gate, and a 2-D Gauss-Newton least-squares multilateration of the receiver at z = 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BEACONS = np.array([(-2.0, 4.0, 5.0), (-2.0, -4.0, 5.0), (2.0, 0.0, 5.0), (6.0, 4.0, 5.0), (6.0, -4.0, 5.0)])
CLIENT_START = (-1.0, -1.0)
CLIENT_WAYPOINTS = [(0, 0), (0, 3), (2, 3), (4, 4), (6, 3), (6, -2), (4.5, -3)]


@dataclass(frozen=True)
class FaultyBeaconWorld:
    """Range model: beacon `faulty` scales its range by `scale` while the receiver is within `zone_radius`."""

    faulty: int = 0
    scale: float = 1.1
    zone_radius: float = 3.0
    range_noise: float = 0.02
    gate: tuple[float, float] = (1.0, 10.0)

    def in_zone(self, xy: np.ndarray) -> np.ndarray:
        return np.hypot(xy[:, 0] - BEACONS[self.faulty, 0], xy[:, 1] - BEACONS[self.faulty, 1]) < self.zone_radius

    def ranges(self, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Measured ranges (n, beacons); NaN where gated out."""
        p = np.column_stack([xy, np.zeros(len(xy))])
        d = np.linalg.norm(p[:, None, :] - BEACONS[None, :, :], axis=2)
        d[:, self.faulty] = np.where(self.in_zone(xy), d[:, self.faulty] * self.scale, d[:, self.faulty])
        d = d + rng.normal(0.0, self.range_noise, d.shape)
        return np.where((d >= self.gate[0]) & (d <= self.gate[1]), d, np.nan)

    def fixes(self, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return multilaterate(self.ranges(xy, rng))


def multilaterate(ranges: np.ndarray, iterations: int = 15) -> np.ndarray:
    """Gauss-Newton least squares min sum (|p - b_i| - d_i)^2 for p = (x, y, 0), batched over rows."""
    ok = np.isfinite(ranges)
    d = np.where(ok, ranges, 0.0)
    w = ok.astype(float)
    p = np.tile(BEACONS[:, :2].mean(axis=0), (len(ranges), 1))
    for _ in range(iterations):
        diff = np.concatenate([p[:, None, :] - BEACONS[None, :, :2], -BEACONS[None, :, 2:3].repeat(len(p), 0)],
                              axis=2)
        dist = np.linalg.norm(diff, axis=2)
        r = (dist - d) * w
        jac = diff[:, :, :2] / dist[:, :, None] * w[:, :, None]
        jtj = np.einsum("nki,nkj->nij", jac, jac) + 1e-9 * np.eye(2)
        jtr = np.einsum("nki,nk->ni", jac, r)
        p = p - np.linalg.solve(jtj, jtr[:, :, None])[:, :, 0]
    return p


def route(waypoints, step: float) -> np.ndarray:
    """Points every `step` metres along straight segments through the waypoints."""
    pts = [np.asarray(waypoints[0], float)]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.array(pts)


def lawnmower(x_range, y_range, spacing: float) -> list[tuple[float, float]]:
    """Boustrophedon waypoints: lanes along x, `spacing` apart in y."""
    wps = []
    for k, y in enumerate(np.arange(y_range[0], y_range[1] + 1e-9, spacing)):
        xs = x_range if k % 2 == 0 else x_range[::-1]
        wps += [(xs[0], float(y)), (xs[1], float(y))]
    return wps
