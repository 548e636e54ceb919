"""OccupancyGrid(coarse_fine_field=...) / SlamConfig.coarse_fine_field: the coarse levels from the fine cells instead of
the max-pooled occupancy, so a wall stays where the fine map has it, not on the coarse lattice. "offsets" (the only
mode): the fine cells' centres stamped as sub-cell surface points (docs/slam.md, "Coarse levels without the lattice
bias")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.sim.world import World
from assistloc_host.slam.grid import LikelihoodField, OccupancyGrid
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.slam.matcher import MatcherConfig, ScanMatcher
from assistloc_host.validation import FieldError, build
from test_slam_core import ROOM, mapped_room, ring_scan
from test_slam_prediction_levels import PRIOR, STUB, TRUTH, _scan


def _wall_fields(mode: str | None, row: int):
    """The third level (0.2 m) of a wall along x on fine row `row` (its centre at y = (row + 0.5) * 5 cm)."""
    logodds = np.zeros((64, 64), np.float32)
    logodds[row, 8:56] = 2.0
    g = OccupancyGrid.from_logodds(logodds, 0.05, (0.0, 0.0))
    g.coarse_fine_field = mode
    return g.likelihood_fields(3)[2], (row + 0.5) * 0.05


@pytest.mark.parametrize("row", [32, 33, 34, 35])
def test_a_wall_between_the_coarse_nodes_stays_where_it_is(row) -> None:
    """Rows 32-35 are the four fine rows of one 0.2 m cell, the wall 7.5, 2.5, -2.5, -7.5 cm from its node at
    y = 1.7 m. Main's pooled level centres the wall on the node; with "offsets" the sampled field peaks on the wall
    itself."""
    ys = np.arange(1.2, 2.2, 0.001)
    peaks, centroids = {}, {}
    for mode in (None, "offsets"):
        fld, wall = _wall_fields(mode, row)
        column = fld.field[:, 8]
        centroids[mode] = (column * (np.arange(len(column)) + 0.5) * 0.2).sum() / column.sum() - wall
        peaks[mode] = ys[np.argmax(fld.sample(np.column_stack([np.full(len(ys), 1.6), ys]))[0])] - wall
    node = 1.7 - wall
    assert abs(centroids[None] - node) < 1e-3 and abs(peaks[None] - node) < 2e-3
    assert abs(peaks["offsets"]) < 2e-3


def _grid(mode: str, **kw) -> OccupancyGrid:
    g = OccupancyGrid(0.05, size_m=4.0, coarse_fine_field=mode, **kw)
    for k, p in enumerate(((0.0, 0.0, 0.0), (-1.0, 0.5, 0.3))):
        pts = ring_scan(ROOM, p, seed=k + 1)
        c, s = math.cos(p[2]), math.sin(p[2])
        g.integrate(p[:2], np.column_stack([p[0] + c * pts[:, 0] - s * pts[:, 1],
                                            p[1] + s * pts[:, 0] + c * pts[:, 1]]))
    return g


def _assert_rebuilt(g: OccupancyGrid, fields) -> None:
    """The fields equal those of a grid that has only these log-odds (every level recomputed at once)."""
    full = OccupancyGrid.from_logodds(g.logodds.copy(), g.resolution, g.origin)
    full.coarse_fine_field = g.coarse_fine_field
    for k, (f, r) in enumerate(zip(fields, full.likelihood_fields(len(fields)))):
        np.testing.assert_array_equal(f.field, r.field)
        assert (f.vectors is None) == (r.vectors is None) == (k == 0)
        if f.vectors is not None:
            np.testing.assert_array_equal(f.vectors, r.vectors)


@pytest.mark.parametrize("room", [False, True])
def test_refreshed_grown_and_rebuilt_fields_equal_a_full_recompute(room) -> None:
    g = _grid("offsets", room=room)
    g.likelihood_fields(3)
    g.integrate((1.0, -1.0), ring_scan(ROOM, (1.0, -1.0, 0.0)) + [1.0, -1.0])  # a refresh
    _assert_rebuilt(g, g.likelihood_fields(3))
    empty = World(boxes=ROOM.boxes[:4])  # the block and the post cleared
    for _ in range(12):
        g.integrate((0.5, -0.5), ring_scan(empty, (0.5, -0.5, 0.0)) + [0.5, -0.5])
        inc = g.likelihood_fields(3)
    _assert_rebuilt(g, inc)
    for box in ((-3.05, -3.0, 3.0, 3.0), (-6.0, -7.3, 3.0, 3.0)):  # growths by whole blocks and by odd cells
        g.ensure_contains(*box)
        g.integrate((0.0, 0.0), ring_scan(ROOM, (0.0, 0.0, 0.0), seed=5))
        _assert_rebuilt(g, g.likelihood_fields(3))
    fresh = g.empty_like()  # a rebuild: stamped from what it got since blank
    fresh.integrate((1.0, -1.0), ring_scan(ROOM, (1.0, -1.0, 0.0)) + [1.0, -1.0])
    _assert_rebuilt(fresh, fresh.likelihood_fields(3))
    assert fresh.coarse_fine_field == "offsets"


def test_the_finest_level_is_main_s_and_the_option_off_is_main() -> None:
    on, off = _grid("offsets"), mapped_room()
    fon, foff = on.likelihood_fields(3), off.likelihood_fields(3)
    np.testing.assert_array_equal(fon[0].field, foff[0].field)
    assert fon[0].vectors is None
    assert not np.array_equal(fon[2].field, foff[2].field)
    for k, f in enumerate(foff):  # off: max-pooled, as main
        assert f.vectors is None
        np.testing.assert_array_equal(f.field, LikelihoodField.from_occupied(off.occupied(), 0.05 * (1 << k),
                                                                             off.origin, 1 << k).field)


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="coarse_fine_field"):
        OccupancyGrid(0.05, subcell=True, coarse_fine_field="offsets")
    with pytest.raises(ValueError, match="coarse_fine_field"):  # the removed mode
        OccupancyGrid(0.05, coarse_fine_field="nodes")
    with pytest.raises(ValueError, match="coarse_fine_field"):
        OccupancyGrid(0.05, coarse_fine_field="pooled")
    with pytest.raises(FieldError, match=r"\[slam\].*coarse_fine_field"):
        build(SlamConfig, {"coarse_fine_field": "pooled"}, "[slam]")
    with pytest.raises(FieldError, match=r"\[slam\].*coarse_fine_field"):
        build(SlamConfig, {"coarse_fine_field": "nodes"}, "[slam]")
    with pytest.raises(FieldError, match=r"\[slam\].*coarse_fine_field and subcell_surfaces"):
        build(SlamConfig, {"coarse_fine_field": "offsets", "subcell_surfaces": True}, "[slam]")
    assert build(SlamConfig, {"coarse_fine_field": "offsets"}, "[slam]").coarse_fine_field == "offsets"


def _along(mode: str | None) -> np.ndarray:
    grid = OccupancyGrid(0.05, size_m=24.0, coarse_fine_field=mode)
    for p in ((-1.0, 0.0, 0.0), (0.0, 0.0, 0.0)):
        grid.integrate((p[0], p[1]), _scan(STUB, p, 0.0, 1, 10.0) + np.asarray(p[:2]))
    fields = grid.likelihood_fields(3)
    matcher = ScanMatcher(MatcherConfig())
    return np.array([abs(matcher.match(fields, _scan(STUB, TRUTH, 0.01, seed, 5.0), TRUTH, prior_cov=PRIOR).pose[0]
                         - TRUTH[0]) for seed in range(30)])


def test_from_the_true_pose_the_offsets_pyramid_no_longer_slides_along_the_corridor() -> None:
    """13zc's corridor, whose only lengthwise feature is a stub between the 0.2 m lattice's nodes: main's pyramid
    slides 4-12 cm in 5 of 30 draws; with "offsets" it stays within about 1 cm."""
    main, offsets = _along(None), _along("offsets")
    assert (main > 0.04).sum() >= 3 and main.max() > 0.1
    assert offsets.max() < 0.02 and offsets.mean() < 0.5 * main.mean()
