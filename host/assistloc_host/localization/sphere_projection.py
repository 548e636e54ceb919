"""The thesis' GoT position fix, kept only as a baseline to compare against: iterated sphere projection.

Each range moves the 3-D estimate onto that beacon's sphere, x <- b + (x - b) d / |x - b|, one beacon at a time,
with the estimate carried over between packets. It has no noise model, no covariance and no outlier handling.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from assistloc_host.localization.beacons import Beacon, BeaconTable


class ThesisSphereProjection:
    """Baseline estimator; `update` takes one range, `solve` a packet of ranges, both return (x, y, z)."""

    def __init__(
        self,
        beacons: BeaconTable | Iterable[Beacon],
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        min_range: float = 1.0,
        max_range: float = 10.0,
    ):
        self.beacons = beacons if isinstance(beacons, BeaconTable) else BeaconTable(beacons)
        self.position = tuple(float(v) for v in start)
        self.min_range = min_range
        self.max_range = max_range

    def update(self, beacon_id: int, distance: float) -> tuple[float, float, float]:
        b = self.beacons.get(beacon_id)
        if b is None or not (self.min_range <= distance <= self.max_range):
            return self.position
        px, py, pz = self.position
        ex, ey, ez = px - b.x, py - b.y, pz - b.z
        norm = math.sqrt(ex * ex + ey * ey + ez * ez)
        if norm > 0.0:
            s = distance / norm
            self.position = (b.x + ex * s, b.y + ey * s, b.z + ez * s)
        return self.position

    def solve(self, ranges: Iterable[tuple], iterations: int = 1) -> tuple[float, float, float]:
        """Project onto each range's sphere in turn, `iterations` passes (the thesis did one)."""
        ranges = list(ranges)
        for _ in range(iterations):
            for r in ranges:
                self.update(r[0], r[1])
        return self.position
