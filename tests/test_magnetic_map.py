"""The magnetic map (localization.magnetic_map): the lead's field-vector map and a client's heading against it."""

import math

import numpy as np
import pytest

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.fingerprint import FingerprintConfig
from assistloc_host.fleet.range_sharing import MagneticReplica, MagneticTiles, RangeErrorReplica
from assistloc_host.fleet.sharing import TileOutbox
from assistloc_host.localization import Beacon, BeaconTable
from assistloc_host.localization.mag_calibration import MagCalibration
from assistloc_host.localization.magnetic_map import MagneticMap, MagneticMapError
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.ranging.error_map_store import ErrorMapStore, ErrorMapStoreError

EARTH = np.array([0.0, 0.17])  # gauss, map frame: north along +y
NOISE = 0.003  # gauss per component


def anomaly(x: float, y: float) -> np.ndarray:
    """A smooth building anomaly, about 0.05 G per component, varying over 1-2 m, plus a steel post at (3, 0.5)."""
    smooth = np.array([0.05 * math.sin(1.3 * x + 0.4) * math.cos(0.9 * y),
                       0.05 * math.cos(1.1 * x) * math.sin(1.4 * y + 0.7)])
    r2 = (x - 3.0) ** 2 + (y - 0.5) ** 2
    return smooth + np.array([0.04, -0.03]) * math.exp(-r2 / (2 * 0.5 ** 2))


def true_field(x: float, y: float) -> np.ndarray:
    return EARTH + anomaly(x, y)


def rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def body(x: float, y: float, yaw: float, rng, scale: float = 1.0, mount: float = 0.0) -> np.ndarray:
    """A calibrated magnetometer's body-frame field: the map-frame field seen at yaw, its own scale and a mounting
    offset its calibration left (both constant per magnetometer), white noise."""
    return scale * (rot(-(yaw + mount)) @ true_field(x, y)) + rng.normal(0, NOISE, 2)


def lawnmower(rows=(0.1, 0.5, 0.9, 1.3), length=6.0, step=0.05):
    for k, y in enumerate(rows):
        xs = np.arange(0.0, length, step)
        yaw = 0.0 if k % 2 == 0 else math.pi
        for x in (xs if k % 2 == 0 else xs[::-1]):
            yield float(x), float(y), yaw


def survey(m: MagneticMap, seed: int = 0, yaw_sigma: float = math.radians(0.5)) -> MagneticMap:
    rng = np.random.default_rng(seed)
    t = 0.0
    for x, y, yaw in lawnmower():
        for _ in range(3):
            b = body(x, y, yaw, rng)
            m.add_field(t, x, y, yaw + rng.normal(0, yaw_sigma), *b, NOISE ** 2, yaw_sigma ** 2)
            t += 0.04
    m.fit_prior()
    return m


@pytest.fixture(scope="module")
def surveyed() -> MagneticMap:
    return survey(MagneticMap())


def test_map_recovers_a_known_anomaly_within_its_stated_variance(surveyed):
    pts = [(x, y) for x in np.linspace(0.3, 5.7, 25) for y in (0.1, 0.5, 0.9, 1.3)]
    z, err = [], []
    for x, y in pts:
        fx, fy, vx, vy = surveyed.field(x, y)
        e = np.array([fx, fy]) - true_field(x, y)
        err.append(e)
        z += [e[0] / math.sqrt(vx), e[1] / math.sqrt(vy)]
    err = np.array(err)
    assert np.sqrt(np.mean(err ** 2)) < 0.01  # the anomaly's own spread is ~0.035 G per component
    assert 0.4 < np.sqrt(np.mean(np.square(z))) < 2.0  # the stated variance is the error's
    ex, ey = surveyed.earth_field()  # the fitted constant: the earth field, up to the anomaly's mean over the floor
    assert abs(ex - EARTH[0]) < 0.03 and abs(ey - EARTH[1]) < 0.03


def test_variance_grows_away_from_the_data_to_the_prior(surveyed):
    sd = [math.sqrt(surveyed.field(3.0, y)[2]) for y in (0.9, 2.0, 2.8, 6.0)]
    assert sd[0] < sd[1] < sd[2] <= sd[3] + 1e-12
    prior_sd = math.sqrt(surveyed.hyper["x"][1])
    assert sd[3] == pytest.approx(prior_sd, rel=1e-3)
    assert surveyed.covers(3.0, 0.9, math.radians(3)) and not surveyed.covers(3.0, 6.0, math.radians(3))


def test_a_client_on_a_disturbed_field_gets_a_smaller_heading_error_with_the_map(surveyed):
    # Another magnetometer: its calibration scaled the field by 0.9 and left a 7 degree offset (its calibration
    # spot's anomaly, its mounting); it drives between the lead's rows, headings it never turned to on the survey.
    rng = np.random.default_rng(3)
    mount = math.radians(7.0)
    north = math.atan2(EARTH[1], EARTH[0])
    raw, mapped, var = [], [], []
    for x in np.linspace(0.3, 5.7, 200):
        y, yaw = 0.7 + 0.2 * math.sin(x), 0.8 * math.sin(2 * x)
        b = body(x, y, yaw, rng, scale=0.9, mount=mount)
        compass = north - math.atan2(b[1], b[0])  # the compass: the earth field's direction as reference
        h, v = surveyed.heading(x, y, *b, NOISE ** 2)
        raw.append(math.remainder(compass - yaw, math.tau))
        mapped.append(math.remainder(h - yaw, math.tau))
        var.append(v)
    raw, mapped = np.array(raw), np.array(mapped)

    def p95(e):  # each magnetometer's own constant removed: that is the filter's heading-bias state's job
        return np.percentile(np.abs(e - np.mean(e)), 95)
    assert p95(mapped) < 0.5 * p95(raw)
    assert np.mean(mapped) == pytest.approx(mount, abs=math.radians(1.5))  # only the constant offset is left
    z = (mapped - np.mean(mapped)) / np.sqrt(var)
    assert np.sqrt(np.mean(z ** 2)) < 2.0  # the stated variance is not overconfident


def test_tiles_round_trip_into_a_replica_that_gives_the_same_heading(surveyed, tmp_path):
    replica = MagneticReplica.open(tmp_path / "magnetic.sqlite")
    outbox = TileOutbox(surveyed, "fleet", MagneticTiles)
    messages = outbox.take()
    assert messages and all(topic.startswith("assistloc/fleet/magnetic/") for topic, _ in messages)
    assert all(replica.apply(payload) is not None for _, payload in messages)
    replica.flush()
    for x, y in ((1.0, 0.5), (3.0, 0.6), (5.5, 1.2), (3.0, 4.0)):
        assert replica.map.heading(x, y, 0.1, 0.1, NOISE ** 2) == pytest.approx(
            surveyed.heading(x, y, 0.1, 0.1, NOISE ** 2), abs=1e-9)
    replica.close()
    again = MagneticReplica.open(tmp_path / "magnetic.sqlite")  # a client restarting from its SQLite replica
    assert again.map.heading(3.0, 0.6, 0.1, 0.1, NOISE ** 2) == pytest.approx(
        surveyed.heading(3.0, 0.6, 0.1, 0.1, NOISE ** 2), abs=1e-9)
    again.close()


def test_bad_input_is_counted_and_refused_with_a_clear_error(surveyed, tmp_path):
    m = MagneticMap()
    assert not m.add_field(0.0, 1.0, 1.0, 0.0, math.nan, 0.1, NOISE ** 2)
    assert not m.add_field(0.0, 1.0, 1.0, 0.0, 0.1, 0.1, 0.0)
    assert not m.add_field(0.0, 1.0, 1.0, 0.0, 5.0, 0.1, NOISE ** 2)  # beyond the sensor's range
    assert m.rejected >= 3 and "max_error" in m.last_rejected and not m.cells.get("y")
    assert m.heading(1.0, 1.0, 0.1, 0.1, NOISE ** 2) is None  # no fitted earth field: no heading
    with pytest.raises(MagneticMapError, match="not a finite"):
        surveyed.heading(1.0, 1.0, math.nan, 0.1, NOISE ** 2)
    replica = MagneticReplica.open(tmp_path / "magnetic.sqlite")
    _, payload = TileOutbox(surveyed, "fleet", MagneticTiles).take()[0]
    corrupt = bytearray(payload)
    corrupt[40] ^= 0xFF
    assert replica.apply(bytes(corrupt)) is None
    assert replica.counters.refused == 1 and "checksum" in replica.counters.last_error
    replica.close()
    # a range-error map's file is not a magnetic map's, nor the other way round
    ErrorMapStore(tmp_path / "range.sqlite").close()
    with pytest.raises(ErrorMapStoreError, match="RangeErrorMap, not a MagneticMap"):
        MagneticReplica.open(tmp_path / "range.sqlite")
    with pytest.raises(ErrorMapStoreError, match="MagneticMap, not a RangeErrorMap"):
        RangeErrorReplica.open(tmp_path / "magnetic.sqlite")
    assert isinstance(RangeErrorReplica.open(tmp_path / "range.sqlite").map, RangeErrorMap)


@pytest.mark.parametrize("reference, recorded", [("fused_slam", False), ("fused", True)])
def test_lead_maps_the_field_only_against_a_live_reference(reference, recorded):
    """As for the range-error map: a SLAM reference without a recent scan is no heading reference."""
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 4.0, 0.0, 2.5)])
    agent = RobotAgent(AgentConfig(robot_id="lead", role="lead", beacons=beacons, initial_pose=(1.0, 1.0, 0.0),
                                   magnetometer=MagCalibration().to_dict(),
                                   fingerprint=FingerprintConfig(reference=reference)))
    for k in range(4):
        agent.on_magnetometer(1.0 + 0.02 * k, 0, 185, -500, 0)  # 0.17 G along the body's +y
    assert bool(agent.magnetic_map.cells) == recorded
    if recorded:  # facing +x (yaw 0), a field along body +y is along map +y
        fy = agent.magnetic_map.cells["y"]
        assert next(iter(fy.values())).mean == pytest.approx(185 / 1090.0)


def test_the_assisted_client_takes_its_heading_from_the_map_and_its_twin_from_the_compass(surveyed):
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5)])
    agent = RobotAgent(AgentConfig(robot_id="c", role="client", beacons=beacons, initial_pose=(1.5, 0.5, 0.3)),
                       magnetic_map=surveyed)
    bank = agent.bank
    bank.range_odometry(0.0, 0.04, 0.0, 0.0, np.diag([1e-4, 1e-4]))
    b = rot(-0.3) @ true_field(1.5, 0.5)
    bank.range_heading(0.04, 0.9)  # a compass the building's field turned by 0.6 rad
    bank.range_field(0.04, *b, NOISE ** 2)
    twin, assisted = bank.ranging["odom_mag_ranges"], bank.ranging["odom_mag_ranges_assisted"]
    assert [h[1] for h in twin.headings] == [0.9]
    (_, yaw, var), = assisted.headings
    assert abs(yaw - 0.3) < 3 * math.sqrt(var) < 0.1  # the map's heading, within its stated sigma


def test_a_robot_standing_still_gains_no_more_than_one_map_error_worth_of_heading():
    """The map's heading error is the place's: repeated 500 times at one spot it is one measurement's worth of
    information (the OU map-residual state), where fused as white noise it would claim 500."""
    from assistloc_host.ranging.range_filter import HEADING_BIAS, RangeFilterConfig, RangeLocalizer

    map_var, yaw_var0 = math.radians(3.0) ** 2, math.radians(20.0) ** 2
    known = {}
    for name, kw in (("state", {"correction_var": map_var, "correction_length": 2.0}), ("white", {})):
        f = RangeLocalizer(RangeFilterConfig())
        f.start_at(0.0, (1.0, 1.0, 0.0), np.diag([0.01, 0.01, yaw_var0]))
        for k in range(1, 501):
            f.odometry(0.04 * k, (0.0, 0.0, 0.0), (1e-6, 1e-6, 1e-6))  # standing still
            f.heading(0.04 * k, 0.0, 1e-8 if name == "state" else map_var, **kw)
        h = f.bank[0]
        j = h.slot[HEADING_BIAS]  # the compass-like sum yaw + heading bias: what the measurements tell
        known[name] = h.P[2, 2] + 2 * h.P[2, j] + h.P[j, j]
    assert known["state"] >= 0.9 * map_var
    assert known["white"] < 0.1 * map_var
