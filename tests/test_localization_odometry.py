"""Wheel odometry: exact arcs, counter wrap, board resets, glitches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.localization import OdometryConfig, WheelOdometry

CFG = OdometryConfig(wheel_radius_left=0.04, wheel_radius_right=0.041, wheel_base=0.2)


def counts_for(distance, radius):
    return distance / (2 * math.pi * radius) * 1920


def test_constant_wheel_speeds_follow_the_exact_circle():
    # left 1920 counts (one rev), right 2 revs per second, for 2 s, in 1 step or 100 steps
    dl, dr = 2 * math.pi * 0.04 * 2, 2 * math.pi * 0.041 * 4
    radius = CFG.wheel_base * (dl + dr) / (2 * (dr - dl))
    dth = (dr - dl) / CFG.wheel_base
    expect = (radius * math.sin(dth), radius * (1 - math.cos(dth)), math.atan2(math.sin(dth), math.cos(dth)))
    for steps in (1, 64):  # 64 divides the counts: every step has the same curvature
        odo = WheelOdometry(CFG)
        odo.update(0.0, 0, 0)
        for k in range(1, steps + 1):
            step = odo.update(2.0 * k / steps, 2 * 1920 * k // steps, 4 * 1920 * k // steps)
        assert (odo.x, odo.y, odo.yaw) == pytest.approx(expect, abs=1e-9)
        assert step.v == pytest.approx((dl + dr) / 4.0) and step.w == pytest.approx(dth / 2.0)


def test_counter_wrap_is_invisible():
    base = 2**31 - 500  # i32 wraps during the drive
    plain, wrapped = WheelOdometry(CFG), WheelOdometry(CFG)
    for k in range(50):
        left, right = 37 * k, 41 * k
        plain.update(0.02 * k, left, right)
        wl, wr = (base + left + 2**31) % 2**32 - 2**31, (base + right + 2**31) % 2**32 - 2**31
        wrapped.update(0.02 * k, wl, wr)
    assert wrapped.x == pytest.approx(plain.x, abs=1e-12) and wrapped.yaw == pytest.approx(plain.yaw, abs=1e-12)
    assert wrapped.rejected["count_jump"] == 0


def test_board_reset_restarts_counting_without_a_jump():
    odo = WheelOdometry(OdometryConfig())  # equal wheels: straight line
    odo.update(10.0, 100000, 100000)
    odo.update(10.02, 100100, 100100)
    x_before = odo.x
    odo.reset()  # new HELLO: counters and device time start from zero
    assert odo.update(0.0, 0, 0) is None
    step = odo.update(0.02, 100, 100)
    assert step is not None and odo.x - x_before == pytest.approx(step.d_left / 2 + step.d_right / 2)


def test_glitches_and_time_going_back_are_rejected():
    odo = WheelOdometry(CFG)
    odo.update(0.0, 0, 0)
    assert odo.update(0.02, 50000, 0) is None  # 6.5 m in 20 ms
    assert odo.update(0.02, 50000, 0) is None
    assert odo.update(0.01, 50000, 0) is None
    assert odo.update(0.5, 1.5, 0) is None
    assert odo.update(0.5, math.nan, 0) is None
    assert odo.rejected == {"time_not_increasing": 2, "count_jump": 1, "bad_input": 2}
    assert odo.update(0.04, 50010.0, 10) is not None and odo.x > 0.0  # an integral float is a count


def test_twist_covariance_matches_the_wheel_noise_model():
    """Monte Carlo: wheel travel with slip noise; the reported covariance is the sample covariance."""
    rng = np.random.default_rng(0)
    cfg = OdometryConfig(slip_sigma=0.01, counts_per_rev=1_000_000)  # fine counts: slip dominates
    m_per_count = 2 * math.pi * cfg.wheel_radius_left / cfg.counts_per_rev
    twists = []
    for _ in range(3000):
        odo = WheelOdometry(cfg)
        odo.update(0.0, 0, 0)
        travel = np.array([0.01, 0.012]) + rng.normal(0, 1, 2) * cfg.slip_sigma * np.sqrt([0.01, 0.012])
        step = odo.update(0.02, *(int(c) for c in np.round(travel / m_per_count)))
        twists.append((step.v, step.w))
    sample = np.cov(np.array(twists).T)
    model = step.twist_cov
    assert np.diag(sample) == pytest.approx(np.diag(model), rel=0.1)
    standard_error = math.sqrt(model[0, 0] * model[1, 1] / len(twists))
    assert abs(sample[0, 1] - model[0, 1]) < 3 * standard_error


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="wheel_base"):
        OdometryConfig(wheel_base=0.0)
    with pytest.raises(ValueError, match="counts_per_rev"):
        OdometryConfig(counts_per_rev=0)
