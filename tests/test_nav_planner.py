"""Global planning on the thesis maze: map files, costmap inflation, A*, shortcutting, replanning."""

import math

import numpy as np
import pytest

from assistloc_host.nav.astar import astar
from assistloc_host.nav.costmap import Costmap, cells_on_segment
from assistloc_host.nav.navigator import Navigator
from assistloc_host.nav.occupancy import FREE, OCCUPIED, UNKNOWN, MapFormatError, OccupancyMap
from assistloc_host.nav.planner import GlobalPlanner, NoPathError
from assistloc_host.sim.world import MAZE_CSV, Box, World

MAZE = MAZE_CSV  # the copy shipped with the simulator
RADIUS = 0.15
RES = 0.05
QUERIES = [((-1, -1), (0, 0)), ((0, 0), (0, 3)), ((0, 3), (2, 3)), ((2, 3), (4, 4)), ((4, 4), (6, 3)),
           ((6, 3), (6, -2)), ((6, -2), (4.5, -3)), ((0, 0), (6.2, -3.5)), ((-2.5, -4.5), (6.5, 4.5)),
           ((1.5, 0.0), (0.5, 0.0))]


@pytest.fixture(scope="module")
def world():
    return World.from_csv(MAZE)


@pytest.fixture(scope="module")
def maze_map(world):
    occupied, origin = world.rasterize(RES)
    return OccupancyMap.from_occupied(occupied, RES, origin)


def dense(path, step=RES / 10):
    pts = []
    for a, b in zip(path, path[1:]):
        n = max(2, int(math.dist(a, b) / step) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(np.asarray(a) + s * (np.asarray(b) - np.asarray(a)))
    return np.vstack(pts)


@pytest.mark.parametrize("start,goal", QUERIES)
def test_path_never_enters_an_inflated_cell_and_clears_the_real_walls(world, maze_map, start, goal):
    cm = Costmap(maze_map, RADIUS)
    path = GlobalPlanner(cm).plan(start, goal)
    assert path[0] == pytest.approx(start) and path[-1] == pytest.approx(goal)
    pts = dense(path)
    assert not cm.is_blocked(pts[:, 0], pts[:, 1]).any()
    assert world.clearance(pts[:, 0], pts[:, 1]).min() >= RADIUS


def test_path_is_close_to_shortest(maze_map):
    """Behind the wall at x = 0.97: the detour around its top end (y = 0.96) is the shortest way."""
    cm = Costmap(maze_map, RADIUS)
    path = GlobalPlanner(cm).plan((1.5, 0.0), (0.5, 0.0))
    length = sum(math.dist(a, b) for a, b in zip(path, path[1:]))
    around_end = math.dist((1.5, 0.0), (0.97, 0.96 + RADIUS)) + math.dist((0.97, 0.96 + RADIUS), (0.5, 0.0))
    assert around_end <= length <= 1.15 * around_end


def test_astar_cost_is_octile_on_an_empty_grid_and_never_cuts_corners():
    free = np.zeros((20, 30), bool)
    cells = astar(free, (2, 3), (12, 25))
    steps = np.abs(np.diff(np.array(cells), axis=0))
    cost = float(np.sum(np.where(steps.sum(axis=1) == 2, math.sqrt(2), 1.0)))
    assert cost == pytest.approx(10 * math.sqrt(2) + 12)
    # a diagonal gap between two blocked cells must not be squeezed through
    grid = np.zeros((3, 3), bool)
    grid[0, 1] = grid[1, 0] = True
    grid[2, 0] = grid[2, 1] = grid[0, 2] = True
    assert astar(grid, (0, 0), (1, 1)) is None
    assert astar(np.ones((3, 3), bool), (0, 0), (2, 2)) is None


def test_unknown_cells_follow_the_configuration():
    data = np.full((10, 40), FREE, np.int8)
    data[:, 20] = UNKNOWN
    occ = OccupancyMap(data, 0.1, (0.0, 0.0))
    assert len(GlobalPlanner(Costmap(occ, 0.1)).plan((0.5, 0.5), (3.5, 0.5))) == 2
    with pytest.raises(NoPathError, match="no path"):
        GlobalPlanner(Costmap(occ, 0.1, unknown_is_obstacle=True)).plan((0.5, 0.5), (3.5, 0.5))


def test_goal_inside_an_obstacle_is_reported(maze_map):
    planner = GlobalPlanner(Costmap(maze_map, RADIUS))
    with pytest.raises(NoPathError, match="goal .* inside an obstacle"):
        planner.plan((0.0, 0.0), (-3.0, 0.0))  # the outer wall
    with pytest.raises(NoPathError, match="start .* off the map"):
        planner.plan((40.0, 0.0), (0.0, 0.0))


def test_start_just_inside_the_inflation_is_snapped_out(world, maze_map):
    cm = Costmap(maze_map, RADIUS)
    start = (0.97 + 0.05 + 0.15, 0.0)  # 0.15 m from the wall face: inside the inflated band
    assert cm.is_blocked(*start)
    path = GlobalPlanner(cm).plan(start, (2.0, 0.0))
    pts = dense(path[1:])
    assert not cm.is_blocked(pts[:, 0], pts[:, 1]).any()


def test_segment_traversal_covers_every_cell_the_segment_crosses():
    rng = np.random.default_rng(7)
    for _ in range(300):
        a, b = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        cells = set(cells_on_segment(a, b, (-2.5, -2.5), 0.1))
        s = np.linspace(0, 1, 4000)[:, None]
        pts = a + s * (b - a)
        sampled = set(map(tuple, np.floor((pts - (-2.5)) / 0.1).astype(int)[:, ::-1].tolist()))
        assert sampled <= cells
        (r0, c0), (r1, c1) = cells_on_segment(a, a, (-2.5, -2.5), 0.1)[0], cells_on_segment(b, b, (-2.5, -2.5), 0.1)[0]
        assert len(cells) == len(set(cells)) == abs(r1 - r0) + abs(c1 - c0) + 1  # no extra cells either


def test_map_server_files_round_trip(tmp_path, maze_map):
    data = maze_map.data.copy()
    data[:10, :10] = UNKNOWN
    original = OccupancyMap(data, RES, maze_map.origin)
    original.save(tmp_path / "maze.yaml")
    loaded = OccupancyMap.load(tmp_path / "maze.yaml")
    assert np.array_equal(loaded.data, original.data)
    assert loaded.resolution == RES and loaded.origin == pytest.approx(maze_map.origin)
    assert (tmp_path / "maze.pgm").read_bytes().startswith(b"P5\n")


def test_map_server_thresholds_and_orientation(tmp_path):
    # ASCII PGM, top row first: the top-left pixel is black (occupied), a mid grey is unknown, white is free.
    (tmp_path / "m.pgm").write_text("P2\n# comment\n3 2\n255\n0 128 255\n255 255 255\n")
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\n"
                                     "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    m = OccupancyMap.load(tmp_path / "m.yaml")
    assert m.data.tolist() == [[FREE, FREE, FREE], [OCCUPIED, UNKNOWN, FREE]]  # row 0 = bottom
    row, col = m.world_to_cell(-0.9, 2.9)
    assert m.data[row, col] == OCCUPIED
    (tmp_path / "n.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 1\n")
    assert OccupancyMap.load(tmp_path / "n.yaml").data.tolist() == [[OCCUPIED] * 3, [FREE, UNKNOWN, OCCUPIED]]


@pytest.mark.parametrize("yaml_text,match", [
    ("image: m.pgm\nresolution: 0.5\n", "missing keys"),
    ("image: m.pgm\nresolution: 0.5\norigin: [0, 0, 0.3]\n", "rotated"),
    ("image: nothere.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n", "cannot read map image"),
    ("image: [unclosed\n", "cannot read map YAML"),
])
def test_bad_map_files_give_clear_errors(tmp_path, yaml_text, match):
    (tmp_path / "m.pgm").write_bytes(b"P5\n2 2\n255\n\x00\x00\x00\x00")
    (tmp_path / "m.yaml").write_text(yaml_text)
    with pytest.raises(MapFormatError, match=match):
        OccupancyMap.load(tmp_path / "m.yaml")


def test_truncated_pgm_is_refused(tmp_path):
    (tmp_path / "m.pgm").write_bytes(b"P5\n20 20\n255\n\x00\x00")
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="pixels"):
        OccupancyMap.load(tmp_path / "m.yaml")


def test_navigator_replans_when_a_box_is_dropped_onto_the_path(world, maze_map):
    nav = Navigator(occupancy=maze_map)
    nav.set_goals([(0.0, 3.0)])
    nav.update(0.0, (0.0, 0.0, math.pi / 2))
    first = list(nav.path)
    box = Box(0.0, 1.5, 0.4, 0.4, 0.0)
    assert World([box]).path_collides(0.0, 0.0, 0.0, 3.0, RADIUS)  # the straight path runs through it
    occupied, origin = World(world.boxes + (box,), world.circles).rasterize(RES, maze_map.origin, maze_map.shape)
    nav.set_map(OccupancyMap.from_occupied(occupied, RES, origin))
    nav.update(0.1, (0.0, 0.0, math.pi / 2))
    assert nav.path != first
    pts = dense([(0.0, 0.0)] + nav.path)
    assert World([box]).clearance(pts[:, 0], pts[:, 1]).min() >= RADIUS
    assert not nav.costmap.is_blocked(pts[:, 0], pts[:, 1]).any()
    assert nav.progress.state == "driving"


def test_navigator_fails_cleanly_when_a_node_is_unreachable(maze_map):
    nav = Navigator(occupancy=maze_map)
    nav.set_goals([(0.0, 3.0), (-3.0, 0.0)])
    assert nav.update(0.0, (0.0, 0.0, 0.0)) == (0.0, 0.0)
    assert nav.progress.state == "failed"
    assert "no path" in nav.progress.error and "inside an obstacle" in nav.progress.error


def test_reached_nodes_survive_a_replan(world, maze_map):
    """A box dropped onto the second leg after the first node: the replan keeps node 0 as reached."""
    nav = Navigator(occupancy=maze_map)
    nav.set_goals([(0.0, 1.0), (0.0, 3.0)])
    x, y, yaw, t = 0.0, 0.0, math.pi / 2, 0.0
    box = Box(0.0, 2.0, 0.4, 0.4, 0.0)
    dropped = False
    trail = []
    while t < 60.0 and nav.progress.state != "done":
        if nav.progress.reached == [0] and not dropped:
            occupied, origin = World(world.boxes + (box,), world.circles).rasterize(RES, maze_map.origin,
                                                                                    maze_map.shape)
            nav.set_map(OccupancyMap.from_occupied(occupied, RES, origin))
            dropped = True
        v, w = nav.update(t, (x, y, yaw))
        x, y, yaw, t = x + v * math.cos(yaw) * 0.02, y + v * math.sin(yaw) * 0.02, yaw + w * 0.02, t + 0.02
        trail.append((x, y))
    assert dropped and nav.progress.state == "done" and nav.progress.reached == [0, 1]
    trail = np.array(trail)
    assert World([box]).clearance(trail[:, 0], trail[:, 1]).min() >= RADIUS
    assert math.hypot(x, y - 3.0) <= 0.1


def pillar_room(gap=None):
    """6 m x 4 m room at 0.05 m, a 0.4 m pillar at (3, 2); with gap, walls leave only that wide a passage."""
    data = np.full((80, 120), FREE, np.int8)
    data[36:44, 56:64] = OCCUPIED
    if gap is not None:
        half = int(round(gap / 2 / 0.05))
        data[:40 - half, 60] = OCCUPIED
        data[40 + half:, 60] = OCCUPIED
        data[36:44, 56:64] = FREE
    return OccupancyMap(data, 0.05, (0.0, 0.0))


def pillar_clearance(path):
    pts = dense(path)
    # distance to the pillar square [2.8, 3.2] x [1.8, 2.2]
    dx = np.maximum(np.abs(pts[:, 0] - 3.0) - 0.2, 0.0)
    dy = np.maximum(np.abs(pts[:, 1] - 2.0) - 0.2, 0.0)
    return float(np.hypot(dx, dy).min())


def test_uncertain_estimate_plans_further_from_obstacles_within_bounds():
    def plan(cov, gap=None):
        nav = Navigator(occupancy=pillar_room(gap))
        nav.position_cov = None if cov is None else np.diag([cov, cov])
        nav.set_goals([(5.5, 2.1)])
        nav.update(0.0, (0.5, 2.1, 0.0))
        return nav

    certain = plan(None)
    sure = pillar_clearance(certain.path)
    margin = plan(0.1 ** 2)  # 2 sigma = 0.2 m more
    assert margin.uncertainty_margin() == pytest.approx(0.2)
    assert pillar_clearance(margin.path) >= sure + 0.2 - RES
    lost = plan(1.0)          # 1 m sigma: bounded at 0.3 m, not a detour round the room
    assert lost.uncertainty_margin() == pytest.approx(0.3)
    assert pillar_clearance(lost.path) < sure + 0.3 + 2 * RES
    # a 0.7 m door: the inflated robot (2 x 0.275 m) fits, with the 0.2 m margin it would not: plain plan kept
    door = plan(0.1 ** 2, gap=0.7)
    assert door.progress.state == "driving" and door.path
    assert margin.costmap.inflation == certain.costmap.inflation  # the navigator's own costmap is untouched
