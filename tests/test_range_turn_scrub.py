"""The range filter's turning scrub: a turn in place widens the effective wheelbase (issue 12, docs/localization.md)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent.estimators import RANGE_ODOMETRY_STATES, RANGE_VARIANTS, range_config
from assistloc_host.ranging.range_filter import (SCRUB, TYRE_CONTACT_SPREAD, TYRE_CONTACT_WIDTH, RangeFilterConfig,
                                                  RangeLocalizer, odometry_error_sigmas, turn_scrub)
from assistloc_host.sim.physics import DriveParams

BASE = 0.21  # m, the simulated robots' nominal wheelbase


def _filter(scrub: tuple[float, float], heading_bias_rate: float = RangeFilterConfig.heading_bias_rate
            ) -> RangeLocalizer:
    cfg = RangeFilterConfig(odometry_error_sigmas=odometry_error_sigmas(BASE), turn_scrub=scrub, wheel_base=BASE,
                            heading_bias_rate=heading_bias_rate)
    f = RangeLocalizer(cfg)
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    return f


def _true_yaw_rate(v: float, w: float, b: float = BASE, width: float = TYRE_CONTACT_WIDTH) -> float:
    """The simulator's turning scrub (sim/physics.py): base + width / 2 * |v_r - v_l| / (|v_r| + |v_l|)."""
    v_l, v_r = v - 0.5 * w * b, v + 0.5 * w * b
    spin = abs(v_r - v_l) / (abs(v_r) + abs(v_l))
    return (v_r - v_l) / (b + 0.5 * width * spin)


def test_scrub_prior_is_the_measured_contact_width_over_the_base():
    """1.7 % at the 0.21 m base, the middle of the OptiOdom robot's measured +1.0..+2.4 %; its sigma that of a width
    uniform over the measured 4.2..10.1 mm; the simulator's default robot lies at the prior's middle."""
    mean, sigma = turn_scrub(BASE)
    assert abs(mean - 0.0167) < 5e-4
    assert abs(sigma - 0.5 * TYRE_CONTACT_SPREAD / math.sqrt(3.0) / BASE) < 1e-12 and 0.003 < sigma < 0.005
    assert TYRE_CONTACT_WIDTH == DriveParams().tyre_width


def _drive(width: float, seconds: float, heading_sigma: float | None) -> RangeLocalizer:
    """5 s each turning in place at 0.8 rad/s, on an arc (0.3 m/s, 0.5 rad/s), and both the other way, on a robot
    whose tyres are `width` wide; the filter is fed the encoders' nominal motion and, every 0.1 s, the true heading with
    sigma `heading_sigma` (None: no heading) whose bias does not drift (a compass' drifting bias would take up most
    of a short test's scrub: the heading bias state's random walk)."""
    f = _filter(turn_scrub(BASE), heading_bias_rate=1e-12)
    yaw = 0.0
    for k in range(1, int(seconds * 10) + 1):
        t = 0.1 * k
        v, w = ((0.0, 0.8), (0.3, 0.5), (0.0, -0.8), (0.3, -0.5))[int(t // 5.0) % 4]
        yaw += _true_yaw_rate(v, w, width=width) * 0.1
        f.odometry(t, (v, 0.0, w), (1e-6, 1e-6, 1e-6))
        if heading_sigma is not None:
            f.heading(t, math.remainder(yaw, 2 * math.pi), heading_sigma ** 2)
    return f


def test_the_robots_own_scrub_is_estimated_from_its_heading():
    """Tyres 10 mm wide (the prior says 7 mm): turning in place and on arcs both ways (the arcs scrub less and tell
    the turn scale from the curvature, so the spins' excess is the scrub) with a heading to compare against, the filter's scrub state moves from the prior
    toward this robot's scrub and becomes surer; without a heading it stays at the prior."""
    truth = 0.5 * 0.010 / BASE
    prior, sigma = turn_scrub(BASE)
    h = _drive(0.010, 120.0, 0.01).bank[0]
    est, est_sigma = h.x[h.slot[SCRUB]], math.sqrt(h.P[h.slot[SCRUB], h.slot[SCRUB]])
    assert abs(est - truth) < 0.3 * abs(prior - truth), (est, truth, prior)
    assert est_sigma < 0.5 * sigma
    f = _drive(0.010, 120.0, None)
    g = f.bank[0]
    assert g.x[g.slot[SCRUB]] == prior and math.isclose(g.P[g.slot[SCRUB], g.slot[SCRUB]], sigma ** 2)
    assert SCRUB not in f.bias()


def test_predicted_heading_follows_the_scrubbed_turn_rate():
    """Turning in place and driving an arc for 10 s: the predicted yaw is the simulator's scrubbed turn (to first
    order in the scrub), not the encoders' nominal one; without the scrub the turn in place is 1.7 % long."""
    for v, w in ((0.0, 0.8), (0.2, 0.5), (0.3, -0.2)):
        want = _true_yaw_rate(v, w) * 10.0
        for scrub, tol in (((turn_scrub(BASE)[0], 1e-9), 1e-3), ((0.0, 0.0), None)):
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
            assert cfg.turn_scrub == (0.0, 0.0), variant
    assert math.isclose(turn_scrub(0.3)[0], 0.5 * TYRE_CONTACT_WIDTH / 0.3)


def test_scrub_without_a_wheelbase_changes_nothing():
    """A scrub given without the base (no spin share can be formed) is not modelled: the nominal turn, no division
    by zero in a turn in place."""
    cfg = RangeFilterConfig(odometry_error_sigmas=odometry_error_sigmas(BASE), turn_scrub=turn_scrub(BASE))
    f = RangeLocalizer(cfg)
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    f.odometry(1.0, (0.0, 0.0, 0.5), (1e-6, 1e-6, 1e-6))
    assert abs(f.pose()[0][2] - 0.5) < 1e-12 and SCRUB not in f.bank[0].slot
