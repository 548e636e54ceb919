"""What bounds the worst scan on a building-sized map (issue 13, real time): the correlative search reads only the
part of the field its window covers, not a padded copy of the whole field."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from assistloc_host.slam.grid import LikelihoodField
from assistloc_host.slam.matcher import correlative_search


def scores_by_definition(fld: LikelihoodField, pts: np.ndarray, guess: np.ndarray, half_xy: float,
                         half_yaw: float) -> dict:
    """Every lattice pose's score: the mean over the points of the field at their cell (0 off the field), a point
    counting only where its own cell at the window's centre lies at most a cell outside the field."""
    cell = fld.cell
    dth = math.atan2(cell, max(float(np.hypot(pts[:, 0], pts[:, 1]).max()), cell))
    k = int(math.ceil(half_xy / cell))
    rows, cols = fld.field.shape
    scores = {}
    for a in range(-int(math.ceil(half_yaw / dth)), int(math.ceil(half_yaw / dth)) + 1):
        th = guess[2] + dth * a
        c, s = math.cos(th), math.sin(th)
        j0 = np.floor((guess[0] + c * pts[:, 0] - s * pts[:, 1] - fld.origin[0]) / cell).astype(int)
        i0 = np.floor((guess[1] + s * pts[:, 0] + c * pts[:, 1] - fld.origin[1]) / cell).astype(int)
        counted = (j0 >= -1) & (i0 >= -1) & (j0 <= cols) & (i0 <= rows)
        for di in range(-k, k + 1):
            for dj in range(-k, k + 1):
                i, j = i0 + di, j0 + dj
                ok = counted & (i >= 0) & (j >= 0) & (i < rows) & (j < cols)
                scores[(a, di, dj)] = fld.field[i[ok], j[ok]].sum() / len(pts)
    return scores


@pytest.mark.parametrize("corner", [(0, 0), (1, 1), (0, 1)])
def test_correlative_search_at_the_fields_edge_scores_as_defined(corner) -> None:
    """A window over the field's corner (some points beyond the field, some just at its edge, some in): the best
    pose, its score and the runner-up are those of scoring every lattice pose by definition."""
    rng = np.random.default_rng(sum(corner))
    rows, cols, cell = 40, 50, 0.1
    field = rng.random((rows, cols)) * (rng.random((rows, cols)) < 0.4)
    fld = LikelihoodField(field, cell, (1.0, -2.0))
    pts = rng.normal(0.0, 0.8, (60, 2))
    guess = np.array([1.0 + corner[1] * cols * cell + 0.03, -2.0 + corner[0] * rows * cell - 0.04, 0.2])
    pose, best, runner_up = correlative_search(fld, pts, guess, 0.35, 0.1, exclusion=0.2)
    scores = scores_by_definition(fld, pts, guess, 0.35, 0.1)
    (a, di, dj), top = max(scores.items(), key=lambda kv: kv[1])
    assert best == pytest.approx(top, abs=1e-12)
    dth = math.atan2(cell, float(np.hypot(pts[:, 0], pts[:, 1]).max()))
    assert pose == pytest.approx([guess[0] + dj * cell, guess[1] + di * cell, guess[2] + dth * a], abs=1e-12)
    far = max(v for (_, i, j), v in scores.items() if math.hypot(i - di, j - dj) * cell > 0.2)
    assert runner_up == pytest.approx(far, abs=1e-12)


def test_correlative_search_does_not_copy_the_whole_field() -> None:
    """On a 3,000 x 3,000-cell field (72 MB, a building's coarse level) a 0.5 m window allocates less than a
    twentieth of the field (main padded a copy of all of it: its whole size)."""
    rng = np.random.default_rng(4)
    fld = LikelihoodField(np.zeros((3000, 3000)), 0.1, (0.0, 0.0))
    fld.field[1000:1100, 1000:1100] = rng.random((100, 100))
    pts = rng.normal(0.0, 2.0, (180, 2))
    tracemalloc.start()
    try:
        correlative_search(fld, pts, np.array([105.0, 105.0, 0.0]), 0.5, 0.35)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < fld.field.nbytes / 20, f"{peak / 1e6:.1f} MB for a {fld.field.nbytes / 1e6:.0f} MB field"
