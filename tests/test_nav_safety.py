"""Safety stop: geometry of the swept corridor, and the Navigator stopping before a box in the thesis maze."""

import math

import numpy as np
import pytest

from assistloc_host.nav.go_to_point import GoToPoint
from assistloc_host.nav.navigator import Navigator, NavigatorConfig
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.nav.pure_pursuit import PurePursuit, PurePursuitLimits
from assistloc_host.nav.safety import SafetyMonitor
from assistloc_host.sim.world import MAZE_CSV, Box, World

MAZE = MAZE_CSV  # the copy shipped with the simulator
RADIUS = 0.15
DT = 0.02
BEAMS = np.linspace(-math.pi, math.pi, 360, endpoint=False)
CLIENT_WAYPOINTS = [(0, 0), (0, 3), (2, 3), (4, 4), (6, 3), (6, -2), (4.5, -3)]


def test_straight_corridor():
    s = SafetyMonitor(robot_radius=0.15, safety_distance=0.2, margin=0.0)
    assert s.clearance(0.3, 0.0, [[1.0, 0.0]]) == pytest.approx(0.85)
    assert s.clearance(0.3, 0.0, [[1.0, 0.12]]) == pytest.approx(1.0 - math.sqrt(0.15**2 - 0.12**2))
    assert s.clearance(0.3, 0.0, [[1.0, 0.16], [-0.5, 0.0]]) == math.inf  # beside the corridor, behind
    assert s.clearance(-0.3, 0.0, [[-0.5, 0.0]]) == pytest.approx(0.35)  # reversing towards it
    assert s.clearance(0.0, 1.0, [[0.16, 0.0]]) == math.inf  # turning in place is always safe
    assert s.should_stop(0.3, 0.0, [[0.4, 0.0]])  # 0.25 m free <= 0.2 + 0.3^2 / (2 * 0.5)
    assert not s.should_stop(0.3, 0.0, [[0.5, 0.0]])  # 0.35 m free


def test_curved_corridor_follows_the_arc():
    s = SafetyMonitor(robot_radius=0.15, margin=0.0)
    # left turn of radius 1: the point a quarter circle ahead lies on the arc, the straight-ahead point does not
    on_arc = [[1.0, 1.0]]
    assert s.clearance(0.5, 0.5, on_arc) == pytest.approx(math.pi / 2 - 0.15, abs=0.01)
    assert s.clearance(0.5, 0.5, [[1.5, 0.0]]) == math.inf
    assert s.clearance(0.5, -0.5, [[1.0, -1.0]]) == pytest.approx(math.pi / 2 - 0.15, abs=0.01)
    assert s.clearance(0.5, -0.5, on_arc) == math.inf


def test_ignores_self_hits_and_garbage():
    s = SafetyMonitor(robot_radius=0.15, min_range=0.05)
    assert s.clearance(0.3, 0.0, [[0.01, 0.0], [np.nan, 0.0], [np.inf, 0.0]]) == math.inf
    assert s.clearance(0.3, 0.0, np.zeros((0, 2))) == math.inf
    with pytest.raises(ValueError):
        SafetyMonitor(robot_radius=0.0)


@pytest.fixture(scope="module")
def maze():
    world = World.from_csv(MAZE)
    occupied, origin = world.rasterize(0.05)
    return world, OccupancyMap.from_occupied(occupied, 0.05, origin)


def simulate(nav, world, pose, t_max, lidar=True, world_at=None):
    """Unicycle driven by the navigator; 360-beam lidar every 0.1 s from `world` (or world_at(t))."""
    x, y, yaw = pose
    t, scan, rows = 0.0, None, []
    for step in range(int(t_max / DT)):
        w_now = world_at(t) if world_at else world
        if lidar and step % 5 == 0:
            r = w_now.raycast(x, y, yaw + BEAMS, max_range=12.0)
            ok = np.isfinite(r)
            scan = np.c_[r[ok] * np.cos(BEAMS[ok]), r[ok] * np.sin(BEAMS[ok])]
        v, w = nav.update(t, (x, y, yaw), scan)
        rows.append((t, x, y, yaw, v, w, nav.progress.state))
        x += v * math.cos(yaw) * DT
        y += v * math.sin(yaw) * DT
        yaw += w * DT
        t += DT
        if nav.progress.state in ("done", "failed") and v == 0.0 and w == 0.0:
            break
    return rows


def lead_navigator(occupancy, mark):
    lead = PurePursuit(PurePursuitLimits(max_speed=0.25, max_turn_rate=0.8))
    return Navigator(NavigatorConfig(mark_scan_obstacles=mark), lead, occupancy)


def test_lead_stops_before_a_box_on_its_path_and_resumes_when_it_is_gone(maze):
    world, occupancy = maze
    box = Box(0.0, 1.5, 0.4, 0.4, 0.0)  # not in the map
    with_box = World(world.boxes + (box,), world.circles)
    nav = lead_navigator(occupancy, mark=False)
    nav.set_goals([(0.0, 3.0)])
    rows = simulate(nav, world, (0.0, 0.0, math.pi / 2), 40.0, world_at=lambda t: with_box if t < 15.0 else world)
    xs, ys = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    states = [r[6] for r in rows]
    while_there = np.array([r[0] < 15.0 for r in rows])
    assert World([box]).clearance(xs[while_there], ys[while_there]).min() >= RADIUS + 0.1  # stopped short of it
    blocked = [r for r in rows if r[6] == "blocked"]
    assert blocked and all(r[4] == 0.0 for r in blocked)  # motors commanded to zero while blocked
    assert blocked[0][0] < 15.0 and "blocked" in states and states[-1] == "done"
    assert math.hypot(xs[-1] - 0.0, ys[-1] - 3.0) <= 0.1


def test_lead_replans_around_a_box_it_sees(maze):
    world, occupancy = maze
    box = Box(0.0, 1.5, 0.4, 0.4, 0.0)
    with_box = World(world.boxes + (box,), world.circles)
    nav = lead_navigator(occupancy, mark=True)
    nav.set_goals([(0.0, 3.0)])
    rows = simulate(nav, with_box, (0.0, 0.0, math.pi / 2), 60.0)
    xs, ys = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    assert rows[-1][6] == "done"
    assert World([box]).clearance(xs, ys).min() >= RADIUS
    assert math.hypot(xs[-1], ys[-1] - 3.0) <= 0.1
    assert nav.costmap.is_blocked(0.0, 1.5)  # the box went into the costmap


@pytest.mark.parametrize("controller", [PurePursuit(), GoToPoint.client()], ids=["pure_pursuit", "go_to_point"])
def test_client_runs_the_thesis_waypoints_through_the_maze(maze, controller):
    world, occupancy = maze
    nav = Navigator(controller=controller, occupancy=occupancy)
    nav.set_goals(CLIENT_WAYPOINTS)
    rows = simulate(nav, world, (-1.0, -1.0, 0.0), 120.0, lidar=False)
    xs, ys = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    assert nav.progress.state == "done"
    assert nav.progress.reached == list(range(len(CLIENT_WAYPOINTS)))
    assert nav.progress.node_index == len(CLIENT_WAYPOINTS)
    for px, py in CLIENT_WAYPOINTS:
        assert np.hypot(xs - px, ys - py).min() <= 0.1
    assert world.clearance(xs, ys).min() >= RADIUS


def test_without_a_map_nodes_are_joined_by_straight_lines():
    nav = Navigator()
    nav.set_goals([(1.0, 0.0), (1.0, 1.0)])
    rows = simulate(nav, World(), (0.0, 0.0, 0.0), 30.0, lidar=False)
    assert nav.progress.state == "done" and nav.progress.reached == [0, 1]
    assert nav.path == [(1.0, 0.0), (1.0, 1.0)]
    assert max(abs(r[2]) for r in rows if r[1] < 0.8) < 0.01


def test_cancel_and_idle_command_a_standstill():
    nav = Navigator()
    assert nav.update(0.0, (0.0, 0.0, 0.0)) == (0.0, 0.0) and nav.progress.state == "idle"
    nav.set_goals([(2.0, 0.0)])
    nav.update(0.0, (0.0, 0.0, 0.0))
    assert nav.update(0.5, (0.0, 0.0, 0.0))[0] > 0.0
    nav.cancel()
    assert nav.update(0.6, (0.0, 0.0, 0.0)) == (0.0, 0.0) and nav.progress.state == "idle"
    with pytest.raises(ValueError, match="nodes"):
        nav.set_goals([])
