"""Growth of a large matching grid (a rebuilt local map over a building's extent): the fields carried over equal
those made from scratch, and no level is recomputed over the whole grid (that took 100-350 ms a growth on the
25 M-cell long-loop logs)."""

from __future__ import annotations

import numpy as np

from assistloc_host.slam.grid import LikelihoodField, OccupancyGrid
from test_slam_hot_path import scan_hits


def assert_fields_made_anew(g: OccupancyGrid, what: str) -> None:
    fresh = OccupancyGrid.from_logodds(g.logodds, g.resolution, g.origin).likelihood_fields()
    for k, (a, b) in enumerate(zip(g.likelihood_fields(), fresh, strict=True)):
        assert np.array_equal(a.field, b.field), f"{what}: level {k}"
        assert np.array_equal(a.known, b.known) and np.array_equal(a.origin, b.origin), what


def test_growth_of_a_large_grid_carries_its_fields_without_recomputing_them(monkeypatch) -> None:
    """A 60 m grid, blank but for a room in the middle and a wall half a metre from the side about to grow (its
    field reaches into the new margin): grown on every side by pads that are and are not multiples of the coarse
    levels' blocks, with a scan pending, every level equals its computation from scratch on the grown log-odds (a
    misaligned level or a stale border breaks it) and the growth computed no level's field from the occupancy."""
    g = OccupancyGrid(0.05, size_m=2.0)
    g.ensure_contains(-30.0, -30.0, 30.0, 30.0)
    g = g.empty_like()
    for k, pose in enumerate([(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3)]):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
    g.likelihood_fields()
    made = []
    real = LikelihoodField.from_occupied.__func__
    monkeypatch.setattr(LikelihoodField, "from_occupied",
                        classmethod(lambda cls, occ, *a, **kw: made.append(occ.shape) or real(cls, occ, *a, **kw)))
    res, offsets = g.resolution, set()
    for k, extra in enumerate([1, 2, 5, 6, 3, 4, 7, 8]):
        side = k % 4  # left, bottom, right, top
        origin = g.origin.copy()
        rows, cols = g.shape
        x1, y1 = origin + np.array([cols, rows]) * res
        at = [origin[0] + 0.52, origin[1] + 0.52, x1 - 0.52, y1 - 0.52][side]
        along, inward = np.linspace(-0.3, 0.3, 13) + 0.4 * k, at + (1.0 if side < 2 else -1.0)
        if side % 2 == 0:
            g.integrate((inward, 0.4 * k), np.column_stack([np.full(13, at), along]))
        else:
            g.integrate((0.4 * k, inward), np.column_stack([along, np.full(13, at)]))
        g.likelihood_fields()  # the wall is in the fields when its side grows
        pose = (0.3 * k - 1.0, 0.2, 0.5 * k)
        g.integrate(pose[:2], scan_hits(pose, seed=k + 10))  # pending
        box = [-1.0, -1.0, 1.0, 1.0]
        box[side] = [*origin, x1, y1][side] + (extra - 0.5) * res * (1 if side > 1 else -1)  # `extra` cells out
        made.clear()
        g.ensure_contains(*box)
        assert made == [], f"growth {k} computed fields from the occupancy of {made}"
        offsets.update(int(p) % 4 for p in np.rint((origin - g.origin) / res).astype(int) if p)
        assert_fields_made_anew(g, f"grown {k}")
    assert {1, 2, 3} <= offsets  # pads misaligned with the coarse levels' blocks, every way
