"""`SlamConfig.surface_follow_gap`: far hits joined where they lie on one continuous surface, not by their distance.

Main joins consecutive hits closer than `surface_max_gap` (0.25 m). A far wall at grazing incidence is then a row of
dots, and matching against them lags along a corridor (docs/localization.md, "The lead's reference along the
aisles"); a fixed 0.5 m join also joins across occluding edges and openings. The option joins a pair farther apart
only where four consecutive beams lie on one line within the range noise (`grid._on_one_surface`). Off by default
(measured mixed: docs/slam.md, "Far surfaces joined by continuity"); each test fails on main's behaviour.
"""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import MAZE_CSV, MAZE_LEAD_ROUTE, World
from assistloc_host.slam import grid as G
from assistloc_host.slam.evaluation import simulate
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.mapper import Slam, SlamConfig
from test_slam_aisle_slide import _slide

FOLLOW = 0.5  # the bound measured (docs/slam.md)
WALL = 1.275  # a grazing wall's y (m): mid-cell, so its noisy hits stay in one row
A1_SIGMA = (0.002, 0.005)  # the simulator's A1: 2 mm + 0.5 % of the range (SlamConfig's defaults)


def _noisy(r: np.ndarray, seed: int) -> np.ndarray:
    return r + (A1_SIGMA[0] + A1_SIGMA[1] * r) * np.random.default_rng(seed).standard_normal(len(r))


def _grid(hits: np.ndarray, **options) -> OccupancyGrid:
    grid = OccupancyGrid(0.05, size_m=16.0, **options)
    grid.integrate((0.0, 0.0), hits)
    return grid


def test_a_far_wall_at_grazing_incidence_is_joined_where_its_beams_follow_it() -> None:
    """A wall along y = 1.275 m (mid-cell) seen from the origin at 1 deg steps between 3.3 and 6 m: hits 0.2-0.5 m
    apart."""
    angles = np.radians(np.arange(12.0, 22.5, 1.0))
    r = _noisy(WALL / np.sin(angles), seed=1)
    hits = r[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    row = lambda g: g.occupied()[g.cell_of(np.array([[0.0, WALL]]))[0, 1]]  # noqa: E731
    main, follow = _grid(hits), _grid(hits, surface_follow_gap=FOLLOW, range_sigma=A1_SIGMA)
    cols = np.arange(*sorted(follow.cell_of(hits[[1, -2]])[:, 0]))
    assert row(main)[cols].mean() < 0.5  # main: dots
    # the inner pairs (the end ones lack a neighbour on the line) below the bound, most beyond main's 0.25 m
    inner = [k for k in range(1, len(hits) - 2) if np.hypot(*(hits[k + 1] - hits[k])) < FOLLOW]
    assert sum(np.hypot(*(hits[k + 1] - hits[k])) > 0.25 for k in inner) >= 4
    covered = np.concatenate([np.arange(*sorted(follow.cell_of(hits[[k, k + 1]])[:, 0])) for k in inner])
    assert row(follow)[covered].all()  # joined, cell for cell
    assert follow.empty_like().surface_follow_gap == FOLLOW and follow.empty_like().range_sigma == A1_SIGMA


def test_an_occluding_edge_is_not_joined_to_the_wall_behind_it() -> None:
    """A face at x = 2.025 m for |y| <= 0.5 m in front of a wall at x = 2.375 m, head-on at 1 deg steps: the edge's
    hit and the wall's next one are 0.37 m apart, across free space."""
    angles = np.radians(np.arange(-30.0, 30.5, 1.0))
    x = np.where(np.abs(2.025 * np.tan(angles)) <= 0.5, 2.025, 2.375)
    hits = _noisy(x / np.cos(angles), seed=2)[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    between = np.array([[2.2, y] for y in np.arange(-0.6, 0.61, 0.01) if abs(y) > 0.5 and abs(y) < 0.56])
    fixed = _grid(hits, surface_max_gap=FOLLOW)  # a fixed 0.5 m join crosses the free space between the two
    assert fixed.occupied()[tuple(fixed.cell_of(between)[:, ::-1].T)].any()
    follow = _grid(hits, surface_follow_gap=FOLLOW, range_sigma=A1_SIGMA)
    assert not follow.occupied()[tuple(follow.cell_of(between)[:, ::-1].T)].any()
    # both faces are still continuous (main's join: their hits are 3.5-4.5 cm apart)
    for face, ys in ((2.025, np.linspace(-0.45, 0.45, 20)), (2.375, np.r_[-1.2:-0.6:10j, 0.6:1.2:10j])):
        cells = follow.cell_of(np.column_stack([np.full(20, face), ys]))
        assert follow.occupied()[cells[:, 1], cells[:, 0]].all()


def test_a_gap_a_beam_went_through_is_an_opening_not_a_surface() -> None:
    """The grazing wall of the first test with a 0.16 m opening at x = 3.42-3.58 m where one beam got no return (nothing
    behind within range): its neighbours are on the wall's line, 0.38 m apart, but two beam steps."""
    angles = np.radians(np.arange(12.0, 30.5, 1.0))
    wall_x = WALL / np.tan(angles)
    keep = (wall_x < 3.42) | (wall_x > 3.58)
    assert (~keep).sum() == 1
    a = angles[keep]
    hits = _noisy(WALL / np.sin(a), seed=3)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    opening = np.array([[x, WALL] for x in np.arange(3.43, 3.575, 0.02)])
    fixed = _grid(hits, surface_max_gap=FOLLOW)
    assert fixed.occupied()[tuple(fixed.cell_of(opening)[:, ::-1].T)].all()  # a fixed join closes it
    follow = _grid(hits, surface_follow_gap=FOLLOW, range_sigma=A1_SIGMA)
    assert not follow.occupied()[tuple(follow.cell_of(opening)[:, ::-1].T)].any()


def test_a_range_jump_seen_almost_along_the_beams_is_not_a_surface() -> None:
    """freiburg-079's ranges at an edge (a SICK at 0.5 deg steps, its 1.5 cm): 1.41 and 1.42 m, then 1.79 and 1.99 m.
    The four hits lie within 1.2 cm of the line through the middle two, which runs 2.4 deg off the beams (as any
    such line would); across a surface seen at 2.4 deg the range noise moves a hit only a few mm, so the 0.37 m step
    is not joined (a tolerance floor of a quarter cell, 1.25 cm, would join it). A wall seen at 4-6.5 deg is."""
    angles = np.radians(np.arange(6) * 0.5)
    r = np.array([1.41, 1.41, 1.42, 1.79, 1.99, 2.51])
    hits = r[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    join = G._on_one_surface(hits, hits, r, np.array([6]), 1.0, (0.015, 0.0))
    assert not join[2]
    wall = np.radians(4.0 + np.arange(6) * 0.5)  # a wall at y = 0.3 m seen at 4-6.5 deg: hits 0.2-0.5 m apart
    hits = (0.3 / np.sin(wall))[:, None] * np.column_stack([np.cos(wall), np.sin(wall)])
    r = np.hypot(*hits.T)
    assert G._on_one_surface(hits, hits, r, np.array([6]), 1.0, (0.015, 0.0))[1:4].all()


def test_in_the_maze_the_joined_far_pairs_lie_on_walls_where_a_fixed_gap_joins_across_openings() -> None:
    """The maze bench's lead route (thesis-maze, the A1 at 1 deg, every 10th scan of the first 200 s, true poses):
    of the pairs 0.25-0.5 m apart a fixed gap joins a fifth across free space; the continuity join, almost none
    (measured on the whole route, seed 3: 18.7 % and 0.2 %)."""
    world = World.from_csv(MAZE_CSV)
    run = simulate(world, MAZE_LEAD_ROUTE, RPLidarA1Model(world, np.random.default_rng(3)))
    joined = {"fixed": [0, 0], "follow": [0, 0]}
    for rev in run.revolutions[:1100:10]:
        ok = (rev.ranges > 0) & (rev.ranges <= SlamConfig.map_max_range)
        pose = run.truth_at(rev.times[ok])
        a = rev.angles[ok] + pose[:, 2]
        hits = pose[:, :2] + rev.ranges[ok][:, None] * np.column_stack([np.cos(a), np.sin(a)])
        d = hits - pose[:, :2].mean(axis=0)
        follow = G._on_one_surface(hits, d, np.hypot(*d.T), np.array([len(hits)]), FOLLOW, A1_SIGMA)
        seg = np.diff(hits, axis=0)
        gap = np.hypot(*seg.T)
        inside = hits[:-1, None, :] + np.linspace(0.1, 0.9, 9)[None, :, None] * seg[:, None, :]
        off = world.clearance(inside[..., 0], inside[..., 1]).max(axis=1) > 0.05  # 5 cm off every wall
        far = (gap >= 0.25) & (gap < FOLLOW)
        for name, m in (("fixed", far), ("follow", far & follow)):
            joined[name][0] += int(m.sum())
            joined[name][1] += int((m & off).sum())
    (n_fixed, off_fixed), (n_follow, off_follow) = joined["fixed"], joined["follow"]
    assert n_follow > 0.3 * n_fixed  # it joins most of the far wall pairs
    assert off_fixed > 0.1 * n_fixed and off_follow <= 0.01 * n_follow


def test_along_a_bare_corridor_with_exact_odometry_far_walls_joined_by_continuity_keep_the_pose_from_lagging() -> None:
    # main: every slide ends behind the truth, 0.74 m here (measured; seeds 1-4: 0.41-0.77 m)
    assert _slide()[-1] < -0.3
    # joined by continuity up to 0.5 m: within 0.035 m all the way (measured; seeds 1-4: 0.025-0.035 m)
    assert np.abs(_slide(surface_follow_gap=FOLLOW)).max() < 0.1


def test_the_slams_grids_take_the_option_and_the_sensors_noise_and_main_is_the_default() -> None:
    cfg = SlamConfig(surface_follow_gap=FOLLOW, range_sigma_const=0.015, range_sigma_rel=0.0)
    slam = Slam(cfg)
    assert slam.grid.surface_follow_gap == FOLLOW and slam.grid.range_sigma == (0.015, 0.0)
    assert SlamConfig().surface_follow_gap is None and Slam().grid.surface_follow_gap is None
    # off, the fill is main's: no pair beyond surface_max_gap is joined
    hits = np.column_stack([np.arange(8) * 0.3, np.ones(8)])
    fill, fills = G._surface_fill(hits, np.array([8]), 0.05)
    assert len(fill) == 0 and fills.tolist() == [0]
    assert math.isclose(float(np.hypot(*(hits[1] - hits[0]))), 0.3)
