"""The honest-world error sources, one at a time: each produces the statistics it is configured for, and
switching it off in [sources] removes it."""

import dataclasses
import math

import numpy as np
import pytest

from assistloc_host.sim.building_field import (MU0, BuildingField, BuildingFieldParams, Dipole, dipole_field,
                                               induced_moment)
from assistloc_host.sim.got import (GotParams, GotReceiver, Beacon, TallObstacles, air_speed, nlos_detour,
                                    reflected_detour, reflection_paths)
from assistloc_host.sim.magnetometer import Magnetometer, MagnetometerParams
from assistloc_host.sim.physics import DriveParams, DiffDrive, FloorZone, GRAVITY
from assistloc_host.sim.scenario import SOURCES, load_scenario
from assistloc_host.sim.world import World
from assistloc_host.sim.zones import Circle

OPEN = World([], [], [])


# ---------------------------------------------------------------- the building's field
def test_random_anomaly_has_the_configured_std_and_correlation_length():
    std, ell = 0.05, 1.0
    field = BuildingField(BuildingFieldParams(random_std=std, correlation_length=ell, features=512),
                          np.random.default_rng(3))
    step = 0.05
    xs = np.arange(0.0, 60.0, step)
    rows = [field.random_part(np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, 0.15)]))
            for y in np.arange(0.0, 60.0, 2.5)]  # 24 rows across a 60 x 60 m world
    b = np.stack(rows)  # (rows, x, component)
    for k in range(3):
        v = b[:, :, k] - b[:, :, k].mean()
        assert v.std() == pytest.approx(std, rel=0.15), k
        # Autocorrelation along x over the world; the SE kernel falls to exp(-1/2) at one correlation length.
        ac = np.array([np.mean(v[:, :v.shape[1] - j] * v[:, j:]) for j in range(60)]) / np.mean(v * v)
        lag = step * np.argmax(ac < math.exp(-0.5))
        assert lag == pytest.approx(ell, rel=0.15), k


def test_calibrated_heading_in_a_known_dipole_field_matches_the_analytic_error():
    """A robot 1.2 m north of a dipole whose moment points east (map +x; north is +y): there the dipole's field is
    -mu0 m / (4 pi r^3) along east, so a compass facing east reads yaw off by -atan(k / H)."""
    m, r = 30.0, 1.2
    building = BuildingField(BuildingFieldParams(random_std=0.0, dipoles=(Dipole((0.0, 0.0, 0.15), (m, 0.0, 0.0)),)),
                             np.random.default_rng(0))
    p = MagnetometerParams(height=0.15, motor_field=False)  # calibrated: no hard or soft iron, no noise
    mag = Magnetometer(p, np.random.default_rng(0), building)
    mx, my, _ = mag.field(0.0, r, 0.0)
    k = MU0 / (4 * math.pi) * m / r**3 * 1e4  # gauss
    assert mag.heading(mx, my) - 0.0 == pytest.approx(-math.atan(k / p.horizontal), abs=1e-9)
    assert k > 0.01  # a real error: several degrees
    off = Magnetometer(p, np.random.default_rng(0), BuildingField(
        dataclasses.replace(building.p, enabled=False), np.random.default_rng(0)))
    assert off.heading(*off.field(0.0, r, 0.0)[:2]) == pytest.approx(0.0, abs=1e-12)


def test_steel_induces_a_moment_along_the_earth_field_and_live_loads_come_and_go():
    earth = np.array([0.0, 0.17, -0.47])
    mom = induced_moment(78.5, earth)  # 0.01 m^3 of steel
    assert mom == pytest.approx(3.0 * 0.01 * earth * 1e-4 / MU0)
    load = Dipole((0.0, 0.0, 0.15), tuple(mom), t_on=10.0, t_off=20.0)
    f = BuildingField(BuildingFieldParams(random_std=0.0, dipoles=(load,)), np.random.default_rng(0))
    at = np.array([[0.5, 0.0, 0.15]])
    assert np.allclose(f.field_at(at, 5.0), 0.0) and np.allclose(f.field_at(at, 25.0), 0.0)
    assert np.allclose(f.field_at(at, 15.0)[0], dipole_field(mom, at[0] - np.array(load.position)))


def test_one_point_field_equals_the_batch_field_bit_for_bit():
    """field() (each magnetometer sample) takes a shorter path than field_at(): the same numbers, live loads too."""
    dipoles = tuple(Dipole((x, 2.0, 1.0), (3.0, -5.0, 8.0)) for x in (1.0, 4.0, 7.0))
    load = Dipole((5.0, 5.0, 0.3), (1.0, 2.0, 3.0), t_on=10.0, t_off=20.0)
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-1.0, 9.0, 300), rng.uniform(-1.0, 7.0, 300), np.full(300, 0.15)])
    pts[:3, :2] = [(1.0, 2.0), (4.01, 2.0), (5.0, 5.02)]  # at a dipole, and within the 5 cm cap
    for ds, times in ((dipoles, (0.0,)), (dipoles + (load,), (5.0, 15.0, 25.0))):
        f = BuildingField(BuildingFieldParams(dipoles=ds), np.random.default_rng(1))
        for t in times:
            one = np.array([f.field(*p, t) for p in pts])
            assert np.array_equal(one, np.array([f.field_at(p[None, :], t)[0] for p in pts])), t


def test_switching_the_building_field_off_leaves_the_earth_field():
    on = load_scenario("aau-lab")
    off = load_scenario("aau-lab", sources_off={"building_field"})
    assert on.building.enabled and not off.building.enabled and len(on.building.dipoles) == 3
    pts = np.array([[6.9, 0.2, 0.15], [3.0, 1.0, 0.15], [8.0, -2.0, 0.15]])
    f_on = BuildingField(on.building, np.random.default_rng(1)).field_at(pts)
    f_off = BuildingField(off.building, np.random.default_rng(1)).field_at(pts)
    assert np.abs(f_on).max() > 0.005 and np.all(f_off == 0.0)


# ---------------------------------------------------------------- the robot's own field
def test_motor_current_field_has_the_lead_pair_biot_savart_magnitude_and_switches_off():
    p = MagnetometerParams(motor_lead_distance=0.05, motor_lead_spacing=0.005)
    mag = Magnetometer(p, np.random.default_rng(0), None, np.random.default_rng(4))
    still = np.array(mag.field(0.0, 0.0, 0.3))
    for side in (0, 1):
        cur = [0.0, 0.0]
        cur[side] = 1.5
        delta = np.array(mag.field(0.0, 0.0, 0.3, currents=tuple(cur))) - still
        # Two leads 5 mm apart, 5 cm away: mu0 I s / (2 pi r^2) = 0.4 uT per ampere.
        assert np.linalg.norm(delta) == pytest.approx(1.5 * 2e-7 * 0.005 / 0.05**2 * 1e4, rel=1e-9)
    quiet = Magnetometer(dataclasses.replace(p, motor_field=False), np.random.default_rng(0), None,
                         np.random.default_rng(4))
    assert quiet.field(0.0, 0.0, 0.3, currents=(1.5, -2.0)) == quiet.field(0.0, 0.0, 0.3)
    assert not load_scenario("empty", sources_off={"motor_field"}).robots[0].magnetometer.motor_field


# ---------------------------------------------------------------- odometry
def test_wheel_errors_are_drawn_uniformly_within_the_published_range():
    p = DriveParams()
    draws = np.array([DiffDrive(p, (0, 0, 0), OPEN, np.random.default_rng(0), np.random.default_rng(s)).errors
                      for s in range(600)])
    for k, spread in ((0, p.radius_spread), (1, p.radius_spread), (2, p.base_spread)):
        assert np.abs(draws[:, k]).max() <= spread
        assert draws[:, k].std() == pytest.approx(spread / math.sqrt(3), rel=0.15)
    assert abs(np.corrcoef(draws[:, 0], draws[:, 1])[0, 1]) < 0.15  # left and right drawn independently
    fixed = dataclasses.replace(p, systematic=False, radius_error=(0.004, -0.003), base_error=0.01)
    assert DiffDrive(fixed, (0, 0, 0), OPEN, np.random.default_rng(0), np.random.default_rng(9)).errors == (
        0.004, -0.003, 0.01)


def _drive(p, left, right, seconds, dt=0.002, start=(0.0, 0.0, 0.0)):
    body = DiffDrive(p, start, OPEN, np.random.default_rng(0), np.random.default_rng(0))
    body.motors[0].command(left, False)
    body.motors[1].command(right, False)
    yaw = 0.0
    for _ in range(round(seconds / dt)):
        y0 = body.yaw
        body.step(dt, 12.0)
        yaw += math.remainder(body.yaw - y0, 2 * math.pi)
    return body, yaw


def test_acceleration_slip_costs_v_squared_over_2_g_c_and_a_polished_floor_scales_it():
    base = DriveParams(systematic=False, slip_model=False)
    on = dataclasses.replace(base, slip_model=True, tyre_width=0.0)
    b_off, _ = _drive(base, 0.5, 0.5, 1.0)
    b_on, _ = _drive(on, 0.5, 0.5, 1.0)
    v = b_off.v
    expected = v * v / (2 * GRAVITY * on.slip_stiffness)
    assert b_off.x - b_on.x == pytest.approx(expected, rel=0.1)
    polished = dataclasses.replace(on, floors=(FloorZone(Circle(0.0, 0.0, 5.0), 3.0),))
    b_pol, _ = _drive(polished, 0.5, 0.5, 1.0)
    assert b_off.x - b_pol.x == pytest.approx(3.0 * expected, rel=0.1)


def test_turning_in_place_scrubs_half_a_tyre_width_of_wheelbase():
    base = DriveParams(systematic=False, slip_model=False)
    on = dataclasses.replace(base, slip_model=True, slip_stiffness=1e4)  # only the scrub
    _, yaw_off = _drive(base, -0.3, 0.3, 3.0)
    _, yaw_on = _drive(on, -0.3, 0.3, 3.0)
    assert yaw_on / yaw_off == pytest.approx(base.wheel_base / (base.wheel_base + 0.5 * on.tyre_width), rel=1e-3)
    sc = load_scenario("empty", sources_off={"slip_model", "wheel_systematic"})
    assert not sc.robots[0].drive.slip_model and not sc.robots[0].drive.systematic


# ---------------------------------------------------------------- GoT
def _box(cx, cy, hx, hy, height):
    c = np.array([[cx + hx, cy + hy], [cx - hx, cy + hy], [cx - hx, cy - hy], [cx + hx, cy - hy]])
    e = np.hstack([c, np.roll(c, -1, axis=0)])
    return TallObstacles(e, np.full(4, height), np.zeros(4, int))


def test_nlos_side_detour_matches_its_geometry():
    """Receiver and beacon on either side of a box 0.4 x 1.0 m taller than the beacon: the sound goes round
    the box's corners (+-0.2, 0.5), rising evenly."""
    r, b = np.array([-2.0, 0.0, 0.2]), np.array([2.0, 0.0, 3.0])
    tall = _box(0.0, 0.0, 0.2, 0.5, 10.0)
    direct = float(np.linalg.norm(b - r))
    flat = 2 * math.hypot(1.8, 0.5) + 0.4
    assert nlos_detour(tall, r, b) == pytest.approx(math.hypot(flat, 2.8) - direct, abs=1e-9)
    # Over the top (the only path without side paths): via the farther of the two top edges it crosses.
    over = max(math.dist(r, (x, 0.0, 10.0)) + math.dist((x, 0.0, 10.0), b) for x in (-0.2, 0.2)) - direct
    assert nlos_detour(tall, r, b, side_paths=False) == pytest.approx(over, abs=1e-9)
    # A low, long box and a low beacon: over the top is shorter than around, so it wins.
    low_b = np.array([2.0, 0.0, 0.8])
    low = _box(0.0, 0.0, 0.2, 3.0, 0.6)
    over_low = max(math.dist(r, (x, 0.0, 0.6)) + math.dist((x, 0.0, 0.6), low_b) for x in (-0.2, 0.2))
    assert nlos_detour(low, r, low_b) == pytest.approx(over_low - float(np.linalg.norm(low_b - r)), abs=1e-9)


def test_a_blocked_ping_is_carried_by_the_wall_reflection_when_it_is_shorter():
    """A tall screen (y -5 .. 1.9) between receiver and beacon and a wall at y = 2: the image beacon (2, 4, 3)
    gives the reflected path, whose legs pass the screen's end; without side paths the only other way is over
    the 10 m screen, far longer."""
    wall = np.array([[-10.0, 2.0, 10.0, 2.0]])
    screen = _box(0.0, -1.55, 0.05, 3.45, 10.0)
    obs = TallObstacles(np.vstack([screen.edges, wall]), np.concatenate([screen.heights, [4.0]]),
                        np.concatenate([screen.shape, [1]]))
    r, b = np.array([-2.0, 0.0, 0.2]), np.array([2.0, 0.0, 3.0])
    direct = float(np.linalg.norm(b - r))
    image = math.dist(r, (2.0, 4.0, 3.0))
    assert reflected_detour(obs, r, b) == pytest.approx(image - direct, abs=1e-9)
    beacons = (Beacon(1, *b),)
    on = GotReceiver(GotParams(side_paths=False), beacons, 1, np.random.default_rng(0), obs)
    off = GotReceiver(GotParams(side_paths=False, reflections=False), beacons, 1, np.random.default_rng(0), obs)
    assert on.path_excess(r, b) == pytest.approx(image - direct, abs=1e-9)
    assert off.path_excess(r, b) == pytest.approx(nlos_detour(obs, r, b, side_paths=False), abs=1e-12)
    assert off.path_excess(r, b) > on.path_excess(r, b) + 5.0
    # With side paths the squeeze between screen end and wall (diffraction) is shorter than the reflection.
    both = GotReceiver(GotParams(), beacons, 1, np.random.default_rng(0), obs)
    assert both.path_excess(r, b) == pytest.approx(nlos_detour(obs, r, b), abs=1e-12)
    assert both.path_excess(r, b) < image - direct


def test_air_temperature_drift_moves_the_sound_speed_and_switches_off():
    p = GotParams(speed_of_sound=343.0, temperature_drift=1.1, temperature_swing=0.55, temperature_period=900.0)
    assert air_speed(p, 3600.0) == pytest.approx(343.0 + 0.606 * 1.1, abs=1e-9)
    assert air_speed(p, 225.0) == pytest.approx(343.0 + 0.606 * (1.1 * 225 / 3600 + 0.55), abs=1e-9)
    off = load_scenario("thesis-maze", sources_off={"got_temperature_drift"}).got
    assert air_speed(off, 1800.0) == off.speed_of_sound
    got = load_scenario("thesis-maze").got
    assert got.temperature_drift > 0 and got.side_paths and got.reflections


# A tall wall along y = 0 and one along x = -1; the receiver 0.1 m from the first, the beacon on the same side.
WALLS = TallObstacles(np.array([[-10.0, 0.0, 10.0, 0.0], [-1.0, -10.0, -1.0, 10.0]]), np.array([3.0, 3.0]),
                      np.array([0, 1]))
NEAR_WALL, BEACON = np.array([0.0, 0.1, 0.2]), np.array([2.0, 3.0, 2.5])


def _ranges(p, obstacles, r, n):
    rx = GotReceiver(p, (Beacon(7, *BEACON),), 1, np.random.default_rng(5), obstacles)
    for _ in range(n):
        rx.ping(*r)
    return np.array([ping.range for ping in rx.pings])


def test_an_echo_within_the_dead_time_fades_pings_near_a_wall_as_often_as_its_phase_statistics_say():
    """0.1 m from the wall its echo trails the direct pulse by 0.14 m of path, inside the 0.9 ms dead time (0.31 m):
    with a uniform phase, |1 + rho e^(i phi)| < threshold for a fraction 1 - arccos(c0)/pi of the pings,
    c0 = (threshold^2 - 1 - rho^2) / (2 rho). Those pings are lost, or carried by the x = -1 wall's echo, which
    arrives outside the dead time: a range 1.24 m too long."""
    p = GotParams(sigma=0.0, dropout=0.0, temperature_drift=0.0, temperature_swing=0.0)
    direct = float(np.linalg.norm(BEACON - NEAR_WALL))
    echo = math.dist(NEAR_WALL, (2.0, -3.0, 2.5))  # the beacon mirrored in y = 0
    late = math.dist(NEAR_WALL, (-4.0, 3.0, 2.5))  # mirrored in x = -1
    assert reflection_paths(WALLS, NEAR_WALL, BEACON) == pytest.approx([echo, late], abs=1e-9)
    assert echo - direct < p.speed_of_sound * p.dead_time < late - direct
    rho = p.wall_reflectance * direct / echo
    c0 = (p.fade_threshold ** 2 - 1 - rho ** 2) / (2 * rho)
    expected = 1.0 - math.acos(c0) / math.pi  # about 0.16
    one_wall = TallObstacles(WALLS.edges[:1], WALLS.heights[:1], WALLS.shape[:1])
    lost = np.isnan(_ranges(p, one_wall, NEAR_WALL, 4000))
    assert lost.mean() == pytest.approx(expected, abs=0.025)
    both = _ranges(p, WALLS, NEAR_WALL, 4000)
    jumped = np.abs(both - late) < 0.002  # the late echo, to the receiver's 1 us time resolution
    assert jumped.mean() == pytest.approx(expected, abs=0.025)
    assert np.all(jumped | (np.abs(both - direct) < 0.002))


def test_far_from_walls_and_with_the_receiver_model_off_every_ping_is_heard_with_the_same_draws():
    p = GotParams(sigma=0.03, dropout=0.0, temperature_drift=0.0, temperature_swing=0.0)
    off = dataclasses.replace(p, receiver_model=False)
    far = np.array([5.0, 5.0, 0.2])  # both echoes trail by more than the dead time
    assert np.array_equal(_ranges(p, WALLS, far, 500), _ranges(off, WALLS, far, 500))
    near_off = _ranges(off, WALLS, NEAR_WALL, 2000)
    assert not np.isnan(near_off).any()
    assert np.abs(near_off - np.linalg.norm(BEACON - NEAR_WALL)).max() < 0.2  # noise only, no late echoes
    assert not load_scenario("thesis-maze", sources_off={"got_receiver"}).got.receiver_model


def test_every_source_is_on_in_every_builtin_and_all_can_be_switched_off():
    for name in ("thesis-maze", "aau-lab", "empty", "warehouse-long", "warehouse-small"):
        on = load_scenario(name)
        assert all(on.sources.values()), name
        off = load_scenario(name, sources_off=set(SOURCES))
        assert not any(off.sources.values())
        assert not off.got.side_paths and not off.got.reflections and off.got.temperature_drift == 0.0
        assert on.got.receiver_model and not off.got.receiver_model
        for r in off.robots:
            assert not r.drive.systematic and not r.drive.slip_model and not r.magnetometer.motor_field
