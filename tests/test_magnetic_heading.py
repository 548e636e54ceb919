"""The magnetic map's heading as the assisted client takes it (issue 12 items 2-3, docs/localization.md "The magnetic
map's heading as the client takes it"): the heading-bias state's prior from the map's variance at the calibration
spot (RangeFilterConfig.heading_bias_from_map), the position's uncertainty through the map's slope
(RangeFilterConfig.heading_map_spread) and the finer length-scale grid (magnetic_map.FINE_PRIOR_LENGTHS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_magnetic_map import NOISE, rot, survey, true_field

from assistloc_host.agent.estimators import RangeEstimator, range_config
from assistloc_host.localization import Beacon, BeaconTable
from assistloc_host.localization.magnetic_map import FINE_PRIOR_LENGTHS, MagneticMap
from assistloc_host.ranging.range_filter import HEADING_BIAS, RangeFilterConfig, RangeLocalizer
from assistloc_host.sim.building_field import BuildingField, BuildingFieldParams

ON_DATA = (3.0, 0.9)  # on the surveyed rows (y 0.1-1.3, x 0-6)
OFF_DATA = (3.0, 3.3)  # 2 m beyond the last row


@pytest.fixture(scope="module")
def surveyed() -> MagneticMap:
    return survey(MagneticMap())


def _estimator(m: MagneticMap, spot, **options) -> RangeEstimator:
    """An assisted estimator on map m, calibrated at `spot` (the map's field direction there as its north), started
    there with yaw 0."""
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5)])
    est = RangeEstimator(beacons, 0.2, (0.0, 0.0), RangeFilterConfig(**options), math.radians(2.0) ** 2,
                         magnetic_map=m)
    a, _ = m.angle(*spot)
    est.heading_reference = (*spot, a)
    est.start(0.0, (*spot, 0.0), np.diag([1e-4, 1e-4, math.radians(1.0) ** 2]))
    return est


def _field_at(est: RangeEstimator, x: float, y: float, yaw: float, t: float) -> None:
    est.odometry(t, 0.0, 0.0, np.diag([1e-6, 1e-6]))
    est.field(t, *(rot(-yaw) @ true_field(x, y)), NOISE ** 2)


def test_the_filter_takes_the_given_reference_variance_as_the_bias_prior_and_walks_from_it():
    """With the option a mapped heading's bias state starts at bias_var and walks at heading_bias_rate; without it
    (main) it starts at heading_bias_sigma^2 whatever the map says."""
    var0 = math.radians(2.0) ** 2
    cfg = RangeFilterConfig()
    for on, expected in ((True, var0), (False, cfg.heading_bias_sigma ** 2)):
        f = RangeLocalizer(RangeFilterConfig(heading_bias_from_map=on))
        f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
        f.heading(0.0, 0.0, 1e12, bias_var=var0)  # a heading of no weight: the prior as added
        h = f.bank[0]
        j = h.slot[HEADING_BIAS]
        assert h.P[j, j] == pytest.approx(expected, rel=1e-6)
        f.odometry(100.0, (0.0, 0.0, 0.0), (1e-6, 1e-6, 1e-6))
        assert h.P[j, j] == pytest.approx(expected + 100.0 * cfg.heading_bias_rate, rel=1e-6)


def test_with_the_start_yaw_as_the_reference_the_maps_part_is_added_at_the_first_heading():
    """heading_bias_from_start holds the bias at the start yaw's error until the first heading; with the map's
    prior too, the first heading adds the reference's variance and starts the walk."""
    var0, p0 = math.radians(2.0) ** 2, math.radians(3.0) ** 2
    f = RangeLocalizer(RangeFilterConfig(heading_bias_from_start=True, heading_bias_from_map=True))
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, p0]))
    h = f.bank[0]
    j = h.slot[HEADING_BIAS]
    f.heading(0.0, 0.0, 1e12, bias_var=var0)
    assert h.P[j, j] == pytest.approx(p0 + var0, rel=1e-6)
    assert h.q[j] == RangeFilterConfig().heading_bias_rate
    f.heading(1.0, 0.0, 1e12, bias_var=var0)  # once only
    assert h.P[j, j] == pytest.approx(p0 + var0 + RangeFilterConfig().heading_bias_rate, rel=1e-6)


def test_the_bias_prior_is_the_maps_variance_at_the_calibration_spot(surveyed):
    """A client calibrated on the lead's data gets a tight bias prior, one calibrated 2 m off it the map's wide
    extrapolation there; main gives both 0.2 rad."""
    got = {}
    for spot in (ON_DATA, OFF_DATA):
        est = _estimator(surveyed, spot, heading_bias_from_map=True)
        calls = []
        heading = est.filter.heading
        est.filter.heading = lambda *a, **kw: calls.append(kw.get("bias_var")) or heading(*a, **kw)
        _field_at(est, *spot, 0.0, 0.04)
        got[spot] = calls[0]
        assert got[spot] == pytest.approx(surveyed.angle(*spot)[1], rel=1e-12)
    assert got[ON_DATA] < math.radians(1.5) ** 2  # 1.1 deg
    assert math.radians(5.0) ** 2 < got[OFF_DATA] < RangeFilterConfig().heading_bias_sigma ** 2  # 7.8 deg


def test_a_new_map_version_widens_the_bias_state_by_the_new_reference_variance(surveyed):
    """The reference is looked up again in a new map version: its error may have changed, so the bias state's
    variance grows by the new variance there (on main it is left as it was)."""
    m = survey(MagneticMap())
    for on in (True, False):
        est = _estimator(m, ON_DATA, heading_bias_from_map=on)
        _field_at(est, *ON_DATA, 0.0, 0.04)
        h = est.filter.bank[0]
        j = h.slot[HEADING_BIAS]
        before = h.P[j, j]
        x, y = ON_DATA
        m.add_field(99.0, x, y, 0.0, *(rot(0.0) @ true_field(x, y)), NOISE ** 2)  # a new version
        est._reference_offset()
        grown = h.P[j, j] - before
        assert grown == pytest.approx(m.angle(x, y)[1] if on else 0.0, rel=1e-9, abs=1e-15)


def test_the_position_uncertainty_enters_the_heading_variance_through_the_maps_slope(surveyed):
    """Where the field turns by 17 deg/m with the place, a position known to 0.1 m is a heading known to 1.7 deg. The
    stated variance of the mapped heading grows by g^T P g with g the map's angle gradient, which follows the true
    field's there; without the option it does not depend on the position's uncertainty."""
    spot = (4.5, 0.5)
    stated = {}
    for on in (True, False):
        est = _estimator(surveyed, spot, heading_map_spread=on)
        est.filter.bank[0].P[:2, :2] = np.diag([0.1 ** 2, 0.1 ** 2])
        _field_at(est, *spot, 0.0, 0.04)
        stated[on] = est.mapped[-1][2]
    g = surveyed.angle_gradient(*spot)
    assert stated[True] - stated[False] == pytest.approx(0.01 * (g[0] ** 2 + g[1] ** 2), rel=1e-3)
    h = 0.05
    a = [math.atan2(*true_field(spot[0] + dx, spot[1] + dy)[::-1]) for dx, dy in ((h, 0), (-h, 0), (0, h), (0, -h))]
    true_g = ((a[0] - a[1]) / (2 * h), (a[2] - a[3]) / (2 * h))
    assert math.hypot(*true_g) > math.radians(5.0)  # a place where it matters
    assert math.hypot(g[0] - true_g[0], g[1] - true_g[1]) < 0.35 * math.hypot(*true_g)


def test_the_sensor_scale_multiplies_the_mapped_headings_white_variance_alone(surveyed):
    """RangeFilterConfig.heading_sensor_scale: the sensor's part of a mapped heading (the field's variance over its
    squared horizontal magnitude) is taken k times, the map's part is not, and the heading then pulls the yaw less
    (issue 12zh: driving, the heading's fast error is about twice the calibration's scatter in sigma)."""
    spot = (4.5, 0.5)
    stated, yaw_var = {}, {}
    for k in (1.0, 4.0):
        est = _estimator(surveyed, spot, heading_sensor_scale=k)
        est.filter.bank[0].P[2, 2] = math.radians(5.0) ** 2
        _field_at(est, *spot, 0.0, 0.04)
        stated[k] = est.mapped[-1][2]
        yaw_var[k] = est.filter.bank[0].P[2, 2]
    bx, by = rot(0.0) @ true_field(*spot)
    sensor = NOISE ** 2 / (bx * bx + by * by)
    assert stated[4.0] - stated[1.0] == pytest.approx(3.0 * sensor, rel=1e-9)
    assert yaw_var[4.0] > yaw_var[1.0]
    with pytest.raises(ValueError, match="heading_sensor_scale"):
        RangeFilterConfig(heading_sensor_scale=0.0)


def test_the_fine_grid_fits_the_anomalys_correlation_length():
    """The simulator's anomaly (5.5 uT, 1.9 m correlation length, docs/scenarios.md) surveyed over 8 x 8 m: the
    range map's grid (1.5, 2.5 m around it) fits 0.4-0.6 m off; the finer grid closer, for three draws."""
    off = {None: [], FINE_PRIOR_LENGTHS: []}
    for seed in range(3):
        field = BuildingField(BuildingFieldParams(random_std=0.055, correlation_length=1.9),
                              np.random.default_rng(seed))
        rng = np.random.default_rng(100 + seed)
        for lengths in off:
            m = MagneticMap()
            if lengths is not None:
                m.prior_lengths = lengths
            t = 0.0
            for y in np.arange(0.0, 8.0, 0.4):
                for x in np.arange(0.0, 8.0, 0.1):
                    f = np.array([0.0, 0.17]) + field.field(float(x), float(y), 0.15)[:2] + rng.normal(0, 0.002, 2)
                    m.add_field(t, float(x), float(y), 0.0, *f, 0.002 ** 2)
                    t += 0.04
            m.fit_prior()
            off[lengths] += [abs(m.hyper[c][2] - 1.9) for c in ("x", "y")]
    assert np.mean(off[FINE_PRIOR_LENGTHS]) < 0.5 * np.mean(off[None])


def test_off_for_the_assisted_variant_by_default():
    """Measured mixed on replays and end to end: the assisted client's config and the map's grid are main's."""
    cfg = range_config("odom_mag_ranges_assisted", RangeFilterConfig(), 0.21)
    assert not cfg.heading_bias_from_map and not cfg.heading_map_spread and cfg.heading_sensor_scale == 1.0
    assert MagneticMap.prior_lengths != FINE_PRIOR_LENGTHS
