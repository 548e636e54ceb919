"""Surfaces placed within their cell (SlamConfig.subcell_surfaces): each occupied cell keeps the mean position of its
hits and the fields measure the distance to it, so the matcher finds a wall where it is, not on the cell lattice."""

from __future__ import annotations

import numpy as np

from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.matcher import MatcherConfig, gauss_newton
from test_slam_hot_path import scan_hits

RES = 0.05


def corner_map(x_wall: float, y_wall: float, subcell: bool) -> OccupancyGrid:
    """A grid of two walls, x = x_wall and y = y_wall, mapped from 20 poses about the origin with 3 mm range noise."""
    rng = np.random.default_rng(0)
    g = OccupancyGrid(RES, size_m=8.0, subcell=subcell)
    for _ in range(20):
        sensor = rng.uniform(-0.2, 0.2, 2)
        hx = np.column_stack([x_wall + rng.normal(0.0, 0.003, 200), rng.uniform(-1.4, 1.5, 200)])
        hy = np.column_stack([rng.uniform(-1.4, 1.9, 200), y_wall + rng.normal(0.0, 0.003, 200)])
        g.integrate(sensor, np.vstack([hx, hy]))
    return g


def located(g: OccupancyGrid, x_wall: float, y_wall: float) -> np.ndarray:
    """The pose the matcher finds for a noise-free scan of the two walls from the origin, seeded 9 mm off in x and y."""
    pts = np.vstack([np.column_stack([np.full(200, x_wall), np.linspace(-1.3, 1.4, 200)]),
                     np.column_stack([np.linspace(-1.3, 1.8, 200), np.full(200, y_wall)])])
    guess = np.array([0.009, -0.009, 0.0])
    return gauss_newton(g.likelihood_fields(3), pts, guess, MatcherConfig(), prior=guess)[0]


def test_a_wall_at_a_sub_cell_offset_is_found_where_it_is() -> None:
    """Walls 2.5 to 47 mm past a cell edge (cells are 50 mm): the scan is placed on them to < 5 mm. On the cell
    centres' field, walls 12 and 38 mm past the edge (their hits in one cell) are found on the cell's centre, 13 mm
    off."""
    for off in (0.0025, 0.012, 0.025, 0.038, 0.047):
        x_wall, y_wall = 2.0 + off, 1.6 + off
        pose = located(corner_map(x_wall, y_wall, subcell=True), x_wall, y_wall)
        assert abs(pose[0]) < 0.005 and abs(pose[1]) < 0.005, (off, pose)
        if off in (0.012, 0.038):
            centres = located(corner_map(x_wall, y_wall, subcell=False), x_wall, y_wall)
            assert np.allclose(centres[:2], 0.025 - off, atol=0.002), (off, centres)


def test_the_field_peaks_on_the_wall_and_keeps_the_bilinear_slopes() -> None:
    """Across a wall 12 mm past a cell edge the field is highest on the wall (to 1 mm), falls on both sides, and its
    slope from 4 mm off it on is the bilinear field's (1 - e^-1/2 per cell), not the flat top of a Gaussian."""
    g = corner_map(2.012, 1.6, subcell=True)
    fine = g.likelihood_fields(3)[0]
    xs = np.arange(1.9, 2.12, 0.0005)
    m, gx, _ = fine.sample(np.column_stack([xs, np.zeros_like(xs)]))
    assert abs(xs[np.argmax(m)] - 2.012) < 0.001
    near = np.abs(xs - 2.012) < 0.04
    slope = (1.0 - np.exp(-0.5)) / RES
    assert np.allclose(np.abs(gx[near & (np.abs(xs - 2.012) > 0.004)]), slope, rtol=0.05)


def test_a_cell_seen_through_restarts_its_surface() -> None:
    """A cell hit at one place, then cleared by rays passing through it (its log-odds below 0), then hit at another:
    its surface point is the second place only."""
    g = OccupancyGrid(RES, size_m=4.0, subcell=True)
    first, second = np.array([[1.012, 0.011]]), np.array([[1.038, 0.039]])
    g.integrate((0.0, 0.0), first)
    for _ in range(8):  # rays to beyond it pass through the cell
        g.integrate((0.0, 0.0), np.array([[1.6, 0.0]]))
    col, row = g.cell_of(first)[0]
    assert g.logodds[row, col] < 0.0
    g.integrate((0.0, 0.0), second)
    sx, sy, n = (a[row, col] for a in g.sums)
    corner = g.origin + np.array([col, row]) * RES
    assert n == 1 and np.allclose(corner + np.array([sx, sy]) * RES, second[0], atol=1e-6)


def test_the_sums_survive_growth_and_rebuild_and_the_fields_match_a_fresh_computation() -> None:
    """Scans integrated one at a time with growths in between, and the same scans rebuilt into empty_like() by
    integrate_many: equal surface sums; and each grid's incrementally kept fields equal those computed from scratch
    from its log-odds and sums."""
    poses = [(0.0, 0.0, 0.0), (1.5, 0.4, 0.4), (-1.2, -0.8, 2.0), (6.0, 0.5, 0.1)]  # the last makes the grid grow
    scans = [(p[:2], scan_hits(p, seed=k)) for k, p in enumerate(poses)]
    g = OccupancyGrid(RES, size_m=4.0, room=True, subcell=True)
    for sensor, hits in scans:
        g.integrate(sensor, hits)
        g.likelihood_fields()
    rebuilt = g.empty_like()
    rebuilt.integrate_many(scans)
    assert rebuilt.sums is not None and np.array_equal(rebuilt.origin, g.origin)
    for a, b in zip(g.sums, rebuilt.sums, strict=True):
        assert np.array_equal(a, b)
    assert g.sums[2].sum() > 1000  # the walls' hits are counted
    for grid in (g, rebuilt):
        fresh = OccupancyGrid.from_logodds(grid.logodds, RES, grid.origin)
        fresh.sums = [np.array(a) for a in grid.sums]
        for a, b in zip(grid.likelihood_fields(), fresh.likelihood_fields(), strict=True):
            assert np.array_equal(a.field, b.field)
            assert np.array_equal(a.vectors, b.vectors)


def test_a_hit_that_moves_an_occupied_cells_point_refreshes_the_field() -> None:
    """More hits in cells already occupied (no cell flips) move their surface points: the kept fields follow, equal
    to those computed from scratch."""
    g = OccupancyGrid(RES, size_m=6.0, subcell=True)
    wall = np.column_stack([np.full(40, 2.011), np.linspace(-1.0, 1.0, 40)])
    g.integrate((0.0, 0.0), wall)
    before = g.likelihood_fields()[0].field.copy()
    g.integrate((0.0, 0.0), wall + [0.03, 0.0])  # 41 mm: the same cells, still occupied
    fresh = OccupancyGrid.from_logodds(g.logodds, RES, g.origin)
    fresh.sums = [np.array(a) for a in g.sums]
    for a, b in zip(g.likelihood_fields(), fresh.likelihood_fields(), strict=True):
        assert np.array_equal(a.field, b.field) and np.array_equal(a.vectors, b.vectors)
    assert not np.array_equal(before, g.likelihood_fields()[0].field)
