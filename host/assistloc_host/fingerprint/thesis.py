"""The thesis' fingerprinting, reproduced as a baseline for comparison (FACTS §3, thesis §7.1.2-7.1.3).

Errors d = reference - GoT are stored per 0.1 m cell keyed by the truncated *reference* position, only when an
axis exceeds the tolerance, weighted e = d * exp(-(dx^2 + dy^2)/s). A cell keeps whichever error is smaller in
magnitude (the thesis code's behaviour; its text claims the larger). Unvisited cells return 0 ("holes").
"""
from __future__ import annotations

import math


class ThesisBaselineFingerprint:
    """Thesis baseline: exact-cell lookup, tolerance gate, exponential weight, no interpolation."""

    def __init__(self, resolution: float = 0.1, tolerance: float = 0.2, s: float = 400.0) -> None:
        self.resolution = resolution
        self.tolerance = tolerance
        self.s = s
        self._cells: dict[tuple[int, int], tuple[float, float]] = {}

    def _key(self, x: float, y: float) -> tuple[int, int]:
        # int() truncates toward zero, as the thesis' ((int)(x * k)) / k did
        return (int(x / self.resolution), int(y / self.resolution))

    def add_sample(self, t: float, got_xy, ref_xy, ref_cov=None) -> bool:
        """Store the weighted error at the reference position if it exceeds the tolerance on some axis."""
        dx, dy = ref_xy[0] - got_xy[0], ref_xy[1] - got_xy[1]
        if abs(dx) <= self.tolerance and abs(dy) <= self.tolerance:
            return False
        w = math.exp(-(dx * dx + dy * dy) / self.s)
        ex = dx * w if abs(dx) > self.tolerance else 0.0
        ey = dy * w if abs(dy) > self.tolerance else 0.0
        key = self._key(ref_xy[0], ref_xy[1])
        old = self._cells.get(key)
        if old is None or ex * ex + ey * ey < old[0] * old[0] + old[1] * old[1]:
            self._cells[key] = (ex, ey)
        return True

    def correction(self, x: float, y: float) -> tuple[float, float] | None:
        """Stored error at the queried cell, or None for a hole (the thesis returned 0 there)."""
        return self._cells.get(self._key(x, y))

    def patch(self, got_xy) -> tuple[float, float]:
        e = self.correction(got_xy[0], got_xy[1]) or (0.0, 0.0)
        return (got_xy[0] + e[0], got_xy[1] + e[1])

    def __len__(self) -> int:
        return len(self._cells)
