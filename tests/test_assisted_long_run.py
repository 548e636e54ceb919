"""Issue 12, warehouse-long target: the assisted client's error stays bounded for 30 minutes (p95 <= 0.08 m in the
last 10 minutes) while odometry + magnetometer grows. The metric on synthetic error tracks with known answers."""

import numpy as np
import pytest

from assistloc_host.report.assisted import bounded_error_figures

T0, DURATION = 300.0, 1900.0


def _tracks(assisted, odom, got=None, dt=0.1, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T0 - 50.0, T0 + DURATION + 50.0, dt)  # rows outside the route must not count
    s = t - T0
    out = {"odom_mag_ranges_assisted": (t, np.abs(assisted(s) + rng.normal(0, 0.002, len(t)))),
           "odom_mag": (t, np.abs(odom(s)))}
    if got is not None:
        out["odom_mag_got"] = (t, np.abs(got(s)))
    return out


def test_bounded_assisted_error_and_growing_dead_reckoning_meet_the_target():
    tracks = _tracks(lambda s: 0.03 + 0.01 * np.sin(s / 40.0), lambda s: 0.02 + 0.001 * s,
                     got=lambda s: 0.12 + 0.0 * s)
    f = bounded_error_figures(tracks, T0, T0 + DURATION)
    assert f["long_enough"] and f["route_s"] == pytest.approx(DURATION)
    assert f["last10min_p95_m"] == pytest.approx(0.04, abs=0.005)
    # odom_mag grows 1 mm/s: p95 of 0.02 + 0.001 s over the first [0, 600] s is ~0.59 m, the last ~1.89 m
    assert f["odom_mag_first10min_p95_m"] == pytest.approx(0.02 + 0.001 * 570, abs=0.01)
    assert f["odom_mag_last10min_p95_m"] == pytest.approx(0.02 + 0.001 * 1870, abs=0.01)
    assert f["odom_mag_error_slope_m_per_min"] == pytest.approx(0.06, rel=0.02)
    assert f["best_unassisted_last10min"] == "odom_mag_got"
    assert f["best_unassisted_last10min_p95_m"] == pytest.approx(0.12, abs=1e-6)
    assert f["odom_mag_grows"] and f["bounded"] and f["target_met"]


def test_an_error_that_grows_only_in_the_last_minutes_misses_the_bound():
    # bounded 0.03 m until 1500 s, then a 0.2 m excursion over the last 400 s: 2/3 of the last 10 minutes
    tracks = _tracks(lambda s: np.where(s > 1500.0, 0.2, 0.03), lambda s: 0.001 * s)
    f = bounded_error_figures(tracks, T0, T0 + DURATION)
    assert f["first10min_p95_m"] == pytest.approx(0.03, abs=0.005)
    assert f["last10min_p95_m"] == pytest.approx(0.2, abs=0.005)
    assert not f["bounded"] and not f["target_met"]


def test_a_short_route_or_a_dead_reckoning_that_does_not_grow_is_not_the_target():
    flat = _tracks(lambda s: 0.03 + 0.0 * s, lambda s: 0.05 + 0.0 * s)
    f = bounded_error_figures(flat, T0, T0 + DURATION)
    assert f["bounded"] and not f["odom_mag_grows"] and not f["target_met"]
    short = bounded_error_figures(_tracks(lambda s: 0.03 + 0.0 * s, lambda s: 0.001 * s), T0, T0 + 900.0)
    assert not short["long_enough"] and not short["bounded"] and short["route_s"] == pytest.approx(900.0)


def test_a_robot_that_stops_driving_does_not_meet_the_target():
    """Bounded error and growing dead reckoning, but the robot stood still for the last 15 minutes (truth)."""
    tracks = _tracks(lambda s: 0.03 + 0.0 * s, lambda s: 0.001 * s)
    t = np.arange(T0, T0 + DURATION, 0.1)
    x = 0.3 * np.minimum(t - T0, 1000.0)  # 0.3 m/s, then standing from 1000 s on
    truth = np.column_stack([t, x, np.zeros_like(t)])
    f = bounded_error_figures(tracks, T0, T0 + DURATION, truth)
    assert f["first10min_driven_m"] == pytest.approx(180.0, abs=0.5) and f["last10min_driven_m"] == 0.0
    assert f["bounded"] and f["odom_mag_grows"] and not f["still_driving"] and not f["target_met"]
    moving = np.column_stack([t, 0.3 * (t - T0), np.zeros_like(t)])
    g = bounded_error_figures(tracks, T0, T0 + DURATION, moving)
    assert g["still_driving"] and g["target_met"]
