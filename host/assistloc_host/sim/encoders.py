"""Quadrature encoder: cumulative 4x-decoded counts = shaft rotation / 2 pi * counts per revolution."""

from __future__ import annotations

import math


class QuadratureEncoder:
    """Counts of a wheel whose shaft angle (rad, forward positive) is known; floor keeps counts monotone in angle."""

    def __init__(self, counts_per_rev: int) -> None:
        if counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev must be positive, got {counts_per_rev}")
        self.counts_per_rev = counts_per_rev
        self._per_rad = counts_per_rev / (2.0 * math.pi)

    def counts(self, shaft_angle: float) -> int:
        return math.floor(shaft_angle * self._per_rad)
