"""Scenario files: built-ins are usable as documented, bad files fail with a message naming the key."""

import math
import textwrap

import pytest

from assistloc_host.sim.scenario import ScenarioError, load_scenario

THESIS_CLIENT = [(0, 0), (0, 3), (2, 3), (4, 4), (6, 3), (6, -2), (4.5, -3)]


@pytest.mark.parametrize("name", ["thesis-maze", "aau-lab", "warehouse-long", "warehouse-small", "empty"])
def test_builtin_routes_are_collision_free(name):
    sc = load_scenario(name)
    for r in sc.robots:
        pts = [r.start[:2]] + list(r.route.waypoints)
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            assert not sc.world.path_collides(x0, y0, x1, y1, r.drive.footprint_radius + 0.05), (r.id, (x1, y1))


def test_thesis_maze_matches_the_thesis_setup():
    sc = load_scenario("thesis-maze")
    assert [(b.x, b.y, b.z) for b in sc.beacons] == [(-2, 4, 5), (-2, -4, 5), (2, 0, 5), (6, 4, 5), (6, -4, 5)]
    zone = sc.beacons[0].zones[0]
    assert zone.scale == 1.1 and zone.area.contains(-2.0, 4.0) and not zone.area.contains(2.0, 0.0)
    assert all(not b.zones for b in sc.beacons[1:])
    lead, client = sc.robot("lead"), sc.robot("client")
    assert lead.start == (0, 0, 0) and "lidar" in lead.sensors and "lidar" not in client.sensors
    assert client.start[:2] == (-1, -1) and list(client.route.waypoints) == THESIS_CLIENT
    assert (lead.route.speed, lead.route.turn_rate, client.route.speed, client.route.turn_rate) == (0.25, 0.4, 0.5, 0.7)
    square = list(lead.route.waypoints[:4])
    assert lead.route.waypoints[4:8] == tuple(square)  # twice
    sides = [math.dist(a, b) for a, b in zip([(0, 0)] + square, square)]
    assert sides == pytest.approx([2, 2, 2, 2])
    pts = [(0.0, 0.0)] + list(lead.route.waypoints)
    length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
    assert length / lead.route.speed < 200  # driving time; turns add about a minute
    assert len(sc.world.boxes) + len(sc.world.circles) == 81


def test_aau_lab_has_the_five_lab_beacons_and_a_five_lap_square():
    sc = load_scenario("aau-lab")
    assert {b.id: (b.x, b.y, b.z) for b in sc.beacons}[42867] == (6.195, 0.0, 5.499)
    assert len(sc.beacons) == 5
    route = sc.robot("lead").route.waypoints
    assert len(route) == 20 and route[:4] == route[16:]
    assert len(sc.tall_obstacles(0.2).edges) > 4  # the shelf, column and cabinet block the ultrasound


def _off_path(p, path):
    """Distance from point p to the polyline `path`."""
    best = math.inf
    for (x0, y0), (x1, y1) in zip(path, path[1:]):
        dx, dy = x1 - x0, y1 - y0
        u = min(1.0, max(0.0, ((p[0] - x0) * dx + (p[1] - y0) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(p[0] - x0 - u * dx, p[1] - y0 - u * dy))
    return best


def test_warehouse_small_is_the_held_back_worlds_kind():
    """issue 12's held-back world: 16 x 10 m, shelf rows, six beacons at uneven heights, a bias zone on one
    beacon and a x1.08 zone on another, steel at a rack; clients up to ~0.5 m off the lead's path."""
    sc = load_scenario("warehouse-small")
    walls = [p for s in sc.world.segments for p in ((s.x0, s.y0), (s.x1, s.y1))]
    assert (min(x for x, _ in walls), max(x for x, _ in walls), min(y for _, y in walls), max(y for _, y in walls)) \
        == (0.0, 16.0, 0.0, 10.0)
    assert len(sc.beacons) == 6 and len({b.z for b in sc.beacons}) == 3
    zoned = {b.id: b.zones for b in sc.beacons if b.zones}
    assert len(zoned) == 2
    (bias,), (scale,) = zoned[201], zoned[205]
    assert (bias.bias, bias.scale) == (0.23, 1.0) and (scale.bias, scale.scale) == (0.0, 1.08)
    rack = max(sc.building.dipoles, key=lambda d: math.hypot(*d.moment))  # the heavy rack's induced dipole
    assert rack.position[:2] == (8.0, 9.5) and math.hypot(*rack.moment) > 5 * math.hypot(*sc.building.dipoles[0].moment)
    lead = sc.robot("lead")
    lead_path = [lead.start[:2]] + list(lead.route.waypoints)
    for rid in ("client", "client2"):
        r = sc.robot(rid)
        pts = [r.start[:2]] + list(r.route.waypoints)
        off = []  # along each leg every 0.1 m
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            n = max(1, int(math.dist((x0, y0), (x1, y1)) / 0.1))
            off += [_off_path((x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n), lead_path) for k in range(n + 1)]
        assert 0.45 <= max(off) <= 0.51, rid  # leaves the lead's path by up to 0.5 m ...
        assert min(off) < 0.05, rid  # ... and meets it in places
        # each client's loop crosses one of the zones
        assert any(z.area.contains(x, y) for z in (bias, scale) for x, y in pts), rid


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


MINIMAL = """
[[beacons]]
id = 1
position = [0.0, 0.0, 3.0]
[[robots]]
id = "r"
role = "client"
start = [1.0, 1.0, 0.0]
"""


def test_minimal_file_gets_defaults(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    r = sc.robots[0]
    assert sc.name == "s" and r.counts_per_rev == 1920 and r.route.waypoints == ()
    assert r.sensors == {"encoders", "magnetometer", "got"} and sc.got.poll_interval == 0.08


@pytest.mark.parametrize("extra, fragment", [
    ("[run]\nduraton = 3\n", "run: unknown key(s) ['duraton']"),
    ("[run]\nseed = 'x'\n", "run.seed: expected an integer"),
    ("[got]\nsigma = -1\n", "got.sigma: -1 is outside"),
    ("[got]\nrange_gate = [5, 1]\n", "got.range_gate"),
    ("[world]\ncsv = 'nope.csv'\n", "world.csv: no such file"),
    ("[world]\nboxes = [{center = [1.0, 1.0], size = [0.5, 0.5]}]\n", "start (1.0, 1.0) is inside"),
    ("[world]\nboxes = [{centre = [1.0, 1.0]}]\n", "world.boxes[0].center: required key is missing"),
])
def test_bad_files_name_the_key(tmp_path, extra, fragment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, MINIMAL + extra))
    assert fragment in str(exc.value)


@pytest.mark.parametrize("text, fragment", [
    (MINIMAL.replace('"client"', '"boss"'), "robots[0].role: 'boss' is not one of"),
    (MINIMAL.replace("start = [1.0, 1.0, 0.0]", "start = [1.0, 1.0]"), "robots[0].start: expected 3 numbers"),
    (MINIMAL + "[[robots]]\nid = \"r\"\nrole = \"lead\"\nstart = [2.0, 2.0, 0.0]\n", "duplicate ids"),
    (MINIMAL.replace("[[robots]]", "[[robots]]\nsensors = [\"sonar\"]"), "robots[0].sensors"),
    ("[[robots", "not valid TOML"),
])
def test_bad_robot_tables(tmp_path, text, fragment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, text))
    assert fragment in str(exc.value)


def test_unknown_name_lists_the_builtins():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("thesis-maez")
    assert "aau-lab, empty, thesis-maze" in str(exc.value)


@pytest.mark.parametrize("extra, fragment", [
    # non-finite numbers, in old and new keys
    ("[got]\nsigma = nan\n", "got.sigma: expected a finite number"),
    ("[run]\nduration = inf\n", "run.duration: expected a finite number"),
    ("[magnetic]\nrandom_std = nan\n", "magnetic.random_std: expected a finite number"),
    ("[[beacons]]\nid = 2\nposition = [0.0, nan, 3.0]\n", "beacons[1].position: expected 3 numbers, all finite"),
    # wrong types
    ("[sources]\nbuilding_field = 1\n", "sources.building_field: expected true or false"),
    ("[sources]\nmagnets = false\n", "sources: unknown key(s) ['magnets']"),
    ("[got]\ntemperature_drift = '1'\n", "got.temperature_drift: expected a number"),
    ("[got]\nside_paths = false\n", "got: unknown key(s) ['side_paths']"),  # switches live in [sources]
    ("[got]\nomit_quiet_time = 1\n", "got.omit_quiet_time: expected true or false"),
    ("[magnetic]\nfeatures = 2.5\n", "magnetic.features: expected an integer"),
    # out of range
    ("[got]\ndropout = 1.5\n", "got.dropout: 1.5 is outside"),
    ("[got]\nspeed_of_sound = 34.3\n", "got.speed_of_sound: 34.3 is outside"),
    ("[got]\nmultipath_jump = [1.0, 0.3]\n", "got.multipath_jump"),
    ("[magnetic]\ncorrelation_length = 0.0\n", "magnetic.correlation_length: 0.0 is outside"),
    ("[run]\nstep = 0.01\nphysics_step = 0.02\n", "run.physics_step: 0.02 must not exceed step"),
    ("[[magnetic.live_loads]]\nposition = [0.0, 0.0, 0.0]\nsteel_kg = 10.0\nt_on = 5.0\nt_off = 1.0\n",
     "magnetic.live_loads[0].t_off: must be later than t_on"),
    ("[[magnetic.live_loads]]\nposition = [0.0, 0.0, 0.0]\nsteel_kg = -1.0\n",
     "magnetic.live_loads[0].steel_kg: -1.0 is outside"),
    ("[world]\nboxes = [{center = [5.0, 5.0], size = [0.5, 0.5], steel_kg = -3.0}]\n",
     "world.boxes[0].steel_kg: -3.0 is outside"),
    ("[[world.floors]]\nshape = 'circle'\ncenter = [0.0, 0.0]\nradius = 1.0\nslip_scale = -1.0\n",
     "world.floors[0].slip_scale: -1.0 is outside"),
    ("[[world.floors]]\nshape = 'circle'\ncenter = [0.0, 0.0]\nradius = 1.0\n",
     "world.floors[0].slip_scale: required key is missing"),
])
def test_bad_values_name_the_key(tmp_path, extra, fragment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, MINIMAL + extra))
    assert fragment in str(exc.value)


@pytest.mark.parametrize("robot_extra, fragment", [
    ("[robots.drive]\nradius_spread = 0.5\n", "robots[0].drive.radius_spread: 0.5 is outside"),
    ("[robots.drive]\nslip_stiffness = inf\n", "robots[0].drive.slip_stiffness: expected a finite number"),
    ("[robots.drive]\nsystematic = false\n", "robots[0].drive: unknown key(s) ['systematic']"),
    ("[robots.drive.motor]\nstall_current = -2.0\n", "robots[0].drive.motor.stall_current: -2.0 is outside"),
    ("[robots.magnetometer]\nmotor_lead_distance = 0.0\n", "robots[0].magnetometer.motor_lead_distance"),
    ("[robots.magnetometer]\nhard_iron = [0.0, nan, 0.0]\n", "robots[0].magnetometer.hard_iron"),
    ("[robots.battery]\nempty_voltage = 13.0\n", "robots[0].battery.empty_voltage: must be below"),
    ("[robots.lidar]\nmin_range = 20.0\n", "robots[0].lidar.min_range: must be below"),
    ("[robots.route]\nwork_time = -5.0\n", "robots[0].route.work_time: -5.0 is outside"),
    ("[robots.route]\nspeed = 0.0\n", "robots[0].route.speed: 0.0 is outside"),
])
def test_bad_robot_values_name_the_key(tmp_path, robot_extra, fragment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, MINIMAL + robot_extra))
    assert fragment in str(exc.value)


def test_sensors_of_the_wrong_type_are_refused_by_name(tmp_path):
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.sensors"):
        load_scenario(write(tmp_path, MINIMAL.replace("[[robots]]", "[[robots]]\nsensors = [[1]]")))


def test_unknown_source_names_are_refused():
    with pytest.raises(ScenarioError, match="unknown error source"):
        load_scenario("empty", sources_off={"gremlins"})
