"""World geometry: CSV import, ray casting, collision and rasterisation against hand-computed answers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from assistloc_host.sim.world import MAZE_CSV, Box, Circle, Segment, World, WorldFormatError

@pytest.fixture(scope="module")
def maze() -> World:
    return World.from_csv(MAZE_CSV)


def test_csv_import_counts_and_bounds(maze: World) -> None:
    kinds = [b.kind for b in maze.boxes]
    assert kinds.count("wall") == 64
    assert len(maze.circles) == 1 and maze.circles[0].r == pytest.approx(0.3)
    xmin, ymin, xmax, ymax = maze.bounds
    # Outer walls enclose x in [-3, 6.95], y in [-5, 5] (FACTS §3), walls are 0.1 m thick.
    assert xmin == pytest.approx(-3.05, abs=0.01) and xmax == pytest.approx(7.0, abs=0.01)
    assert ymin == pytest.approx(-5.05, abs=0.01) and ymax == pytest.approx(5.05, abs=0.01)


def test_csv_errors_name_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "w.csv"
    bad.write_text("kind,cx,cy,size_x,size_y,yaw\nwall,1,2,1,0.1,0\nteapot,0,0,1,1,0\n")
    with pytest.raises(WorldFormatError, match=r"w.csv:3: unknown obstacle kind 'teapot'"):
        World.from_csv(bad)
    bad.write_text("wall,1,x,1,0.1,0\n")
    with pytest.raises(WorldFormatError, match="non-numeric"):
        World.from_csv(bad)


def test_raycast_box_from_every_side() -> None:
    w = World(boxes=[Box(0.0, 0.0, 2.0, 1.0, 0.0)])
    r = w.raycast(np.array([5.0, -5.0, 0.0, 0.0]), np.array([0.0, 0.0, 4.0, -4.0]),
                  np.array([math.pi, 0.0, -math.pi / 2, math.pi / 2]))
    np.testing.assert_allclose(r, [4.0, 4.0, 3.5, 3.5], atol=1e-9)
    # A rotated box: 45 degrees, the corner points along +x at distance sqrt(2)/2 * 1.0.
    w = World(boxes=[Box(0.0, 0.0, 1.0, 1.0, math.pi / 4)])
    assert w.raycast(3.0, 0.0, math.pi) == pytest.approx(3.0 - math.sqrt(0.5), abs=1e-9)


def test_raycast_misses_and_max_range() -> None:
    w = World(segments=[Segment(2.0, -1.0, 2.0, 1.0)], circles=[Circle(-3.0, 0.0, 0.5)])
    r = w.raycast(0.0, 0.0, np.array([0.0, math.pi, math.pi / 2, math.atan2(1.0, 2.0), math.atan2(1.1, 2.0)]))
    np.testing.assert_allclose(r[:2], [2.0, 2.5], atol=1e-9)
    assert np.isinf(r[2])
    assert r[3] == pytest.approx(math.hypot(2.0, 1.0), abs=1e-9)  # grazes the end point
    assert np.isinf(r[4])
    assert np.isinf(w.raycast(0.0, 0.0, 0.0, max_range=1.5))


def test_raycast_matches_brute_force_marching(maze: World) -> None:
    rng = np.random.default_rng(3)
    angles = rng.uniform(-math.pi, math.pi, 50)
    r = maze.raycast(0.0, 0.0, angles, max_range=20.0)
    assert np.all(np.isfinite(r))  # the maze is closed
    # March along each ray: just before r is free, just after r is inside (walls are 0.1 m thick).
    before = maze.contains(np.cos(angles) * (r - 0.005), np.sin(angles) * (r - 0.005))
    after = maze.contains(np.cos(angles) * (r + 0.005), np.sin(angles) * (r + 0.005))
    assert not before.any() and after.all()


def test_contains_and_disc_collision(maze: World) -> None:
    assert not maze.contains(0.0, 0.0)
    assert maze.contains(0.9692, -1.5214)  # a wall centre
    assert maze.contains(6.54, -4.47)  # the barrel
    # The wall at x = 0.9668 (0.1 m thick): its face is at x = 0.917, so a 0.2 m disc at x = 0.71 clears it and one at x = 0.73 touches.
    assert not maze.disc_collides(0.71, 0.45, 0.2)
    assert maze.disc_collides(0.73, 0.45, 0.2)
    assert maze.path_collides(0.0, 0.45, 2.0, 0.45, 0.1)


def test_path_collision_is_exact_on_a_simple_wall() -> None:
    w = World(segments=[Segment(1.0, -1.0, 1.0, 1.0)])
    assert w.path_collides(0.0, 0.0, 2.0, 0.0, 0.1)
    assert not w.path_collides(0.0, 0.0, 0.85, 0.0, 0.1)
    assert w.path_collides(0.0, 0.0, 0.95, 0.0, 0.1)
    assert not w.path_collides(0.0, 1.2, 2.0, 1.2, 0.15)


def test_rasterize_thin_wall_and_box_area() -> None:
    w = World(boxes=[Box(0.0, 0.0, 1.0, 0.1, 0.0), Box(3.0, 3.0, 0.5, 0.4, 0.3)])
    occ, origin = w.rasterize(0.05)
    assert occ.dtype == bool
    # Both boxes present; the area is about the true area grown by half a cell around the outline.
    res = 0.05
    area = occ.sum() * res * res
    true_area = 1.0 * 0.1 + 0.5 * 0.4
    perimeter = 2 * 1.1 + 2 * 0.9
    assert true_area < area < true_area + perimeter * res
    # The raster cell holding a wall point is occupied; a point 0.2 m away is free.
    def cell(x, y):
        return occ[int((y - origin[1]) / res), int((x - origin[0]) / res)]
    assert cell(0.3, 0.0) and not cell(0.3, 0.2) and cell(3.0, 3.0) and not cell(2.0, 2.0)


def test_lead_route_is_collision_free(maze: World) -> None:
    from assistloc_host.sim.world import MAZE_LEAD_ROUTE, MAZE_LEAD_START

    legs = list(zip(((MAZE_LEAD_START[0], MAZE_LEAD_START[1]),) + MAZE_LEAD_ROUTE[:-1], MAZE_LEAD_ROUTE))
    assert MAZE_LEAD_ROUTE.count((2.0, 3.3)) == 2  # the square twice
    assert len(legs) > 20
    for (x0, y0), (x1, y1) in legs:
        assert not maze.path_collides(x0, y0, x1, y1, 0.15), ((x0, y0), (x1, y1))


def _raycast_all_segments(w: World, px: np.ndarray, py: np.ndarray, th: np.ndarray) -> np.ndarray:
    """The ray-segment hit over every segment at once (the caster before its nearest-first passes)."""
    return World._segment_hits(px, py, np.cos(th), np.sin(th), w._seg)


def test_raycast_nearest_first_equals_every_segment(maze: World) -> None:
    """Passes over the nearest segments first give bit for bit the hit over all of them, from inside the maze
    (a lidar revolution: origins moving a few cm) and from outside it (rays that miss everything)."""
    rng = np.random.default_rng(3)
    walls = World(boxes=maze.boxes)  # the maze without its barrel: segments only
    for _ in range(60):
        x0, y0 = rng.uniform(-4.0, 8.0), rng.uniform(-6.0, 6.0)
        px = x0 + np.linspace(0.0, rng.uniform(0.0, 0.1), 360)
        py = y0 + np.linspace(0.0, rng.uniform(-0.1, 0.1), 360)
        th = rng.uniform(-math.pi, math.pi, 360)
        assert np.array_equal(walls.raycast(px, py, th), _raycast_all_segments(walls, px, py, th))
