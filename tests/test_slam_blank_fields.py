"""A blank grid's first fields (a loop-closure submap, a rebuilt map) stamped straight from its occupied cells: the
same, to the bit, as the fields made from the whole occupancy raster (pooled, distance transform per level)."""

from __future__ import annotations

import numpy as np
import pytest

from assistloc_host.slam import grid
from assistloc_host.slam.grid import OccupancyGrid


def _scans(rng: np.random.Generator, n: int, spread: float) -> list:
    """n scans of random rooms: a sensor near the origin, hits on a few walls of random extent and noise."""
    scans = []
    for _ in range(n):
        sensor = rng.uniform(-spread, spread, 2)
        walls = []
        for _ in range(4):
            a, b = sensor + rng.uniform(-6, 6, 2), sensor + rng.uniform(-6, 6, 2)
            t = rng.uniform(0, 1, (rng.integers(20, 120), 1))
            walls.append(a + t * (b - a) + rng.normal(0, 0.01, (len(t), 2)))
        scans.append((sensor, np.concatenate(walls)))
    return scans


def _reference(g: OccupancyGrid, levels: int) -> list:
    """The fields from the whole raster: a grid of the same log-odds whose fields are all to be made."""
    return OccupancyGrid.from_logodds(np.array(g.logodds), g.resolution, g.origin).likelihood_fields(levels)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("room", [False, True])
def test_a_blank_grids_first_fields_equal_the_whole_rasters(seed: int, room: bool) -> None:
    """Random scans into a fresh grid (growing, so the dirty box moves) and into one made by empty_like of a grown
    map (views into buffers with room): every level equal to the reference's, the known mask too; and after more
    scans (refreshed over their box, no longer blank) still equal."""
    rng = np.random.default_rng(seed)
    levels = 3
    if room:
        big = OccupancyGrid(0.05, room=True)
        big.integrate_many(_scans(rng, 6, 8.0))
        g = big.empty_like()
    else:
        g = OccupancyGrid(0.05)
    calls = []
    refresh = grid.LikelihoodField.refresh
    grid.LikelihoodField.refresh = lambda self, *a, **k: calls.append(1) or refresh(self, *a, **k)
    try:
        g.integrate_many(_scans(rng, 5, 4.0))
        got = g.likelihood_fields(levels)
        assert not calls  # the blank grid's fields were stamped, not refreshed
        want = _reference(g, levels)
        for a, b in zip(got, want):
            assert a.field.shape == b.field.shape and np.array_equal(a.field, b.field)
            assert a.cell == b.cell and np.array_equal(a.origin, b.origin)
        assert np.array_equal(got[0].known, g.known())
        assert (got[0].field > 0).any() and (got[2].field > 0).any()
        g.integrate_many(_scans(rng, 3, 4.0))
        got = g.likelihood_fields(levels)
        assert calls
        for a, b in zip(got, _reference(g, levels)):
            assert np.array_equal(a.field, b.field)
    finally:
        grid.LikelihoodField.refresh = refresh

