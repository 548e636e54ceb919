"""The range filter's turning scrub: a turn in place widens the effective wheelbase (issue 12, docs/localization.md)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent.estimators import RANGE_ODOMETRY_STATES, RANGE_VARIANTS, range_config
from assistloc_host.ranging.range_filter import (TYRE_CONTACT_WIDTH, RangeFilterConfig, RangeLocalizer,
                                                  odometry_error_sigmas, turn_scrub)
from assistloc_host.sim.physics import DriveParams

BASE = 0.21  # m, the simulated robots' nominal wheelbase


def _filter(scrub: float) -> RangeLocalizer:
    cfg = RangeFilterConfig(odometry_error_sigmas=odometry_error_sigmas(BASE), turn_scrub=scrub, wheel_base=BASE)
    f = RangeLocalizer(cfg)
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    return f


def _true_yaw_rate(v: float, w: float, b: float = BASE, width: float = TYRE_CONTACT_WIDTH) -> float:
    """The simulator's turning scrub (sim/physics.py): base + width / 2 * |v_r - v_l| / (|v_r| + |v_l|)."""
    v_l, v_r = v - 0.5 * w * b, v + 0.5 * w * b
    spin = abs(v_r - v_l) / (abs(v_r) + abs(v_l))
    return (v_r - v_l) / (b + 0.5 * width * spin)


def test_scrub_is_half_the_contact_width_over_the_base_and_the_simulators_width():
    """1.7 % at the 0.21 m base, the middle of the OptiOdom robot's measured +1.0..+2.4 %; the same contact width as
    the simulator's drive (a changed constant on one side fails)."""
    assert abs(turn_scrub(BASE) - 0.0167) < 5e-4
    assert TYRE_CONTACT_WIDTH == DriveParams().tyre_width


def test_predicted_heading_follows_the_scrubbed_turn_rate():
    """Turning in place and driving an arc for 10 s: the predicted yaw is the simulator's scrubbed turn (to first
    order in the scrub), not the encoders' nominal one; without the scrub the turn in place is 1.7 % long."""
    for v, w in ((0.0, 0.8), (0.2, 0.5), (0.3, -0.2)):
        want = _true_yaw_rate(v, w) * 10.0
        for scrub, tol in ((turn_scrub(BASE), 1e-3), (0.0, None)):
            f = _filter(scrub)
            for k in range(1, 101):
                f.odometry(0.1 * k, (v, 0.0, w), (1e-6, 1e-6, 1e-6))
            yaw = f.pose()[0][2]
            if tol is not None:
                assert abs(yaw - want) < tol * abs(want), (v, w, yaw, want)
            elif v == 0.0:
                assert abs(yaw - want) > 0.01 * abs(want), (yaw, want)  # nominal: the whole scrub is missing


def test_straight_driving_is_not_scrubbed():
    f = _filter(turn_scrub(BASE))
    for k in range(1, 51):
        f.odometry(0.1 * k, (0.3, 0.0, 0.0), (1e-6, 1e-6, 1e-6))
    (x, y, yaw), _ = f.pose()
    assert abs(x - 1.5) < 1e-9 and abs(y) < 1e-9 and yaw == 0.0


def test_only_the_variants_with_odometry_states_model_the_scrub():
    """range_config: the scrub goes with the odometry error states (the assisted filter and its wheel-error
    baseline); the unassisted twin the clients and the lead's check compare against keeps the nominal model."""
    base = RangeFilterConfig(stated_sigma=0.05)
    for variant in RANGE_VARIANTS:
        cfg = range_config(variant, base, 0.3)
        if variant in RANGE_ODOMETRY_STATES:
            assert cfg.turn_scrub == turn_scrub(0.3) and cfg.wheel_base == 0.3, variant
        else:
            assert cfg.turn_scrub == 0.0, variant
    assert math.isclose(turn_scrub(0.3), 0.5 * TYRE_CONTACT_WIDTH / 0.3)


def test_scrub_without_a_wheelbase_changes_nothing():
    """A scrub share given without the base (no spin share can be formed) leaves the nominal turn, no division by
    zero in a turn in place."""
    cfg = RangeFilterConfig(odometry_error_sigmas=odometry_error_sigmas(BASE), turn_scrub=turn_scrub(BASE))
    f = RangeLocalizer(cfg)
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    f.odometry(1.0, (0.0, 0.0, 0.5), (1e-6, 1e-6, 1e-6))
    assert abs(f.pose()[0][2] - 0.5) < 1e-12
