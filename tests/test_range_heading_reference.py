"""The range filter's heading bias referred to the start pose (RangeFilterConfig.heading_bias_from_start; issue 12,
docs/localization.md "What holds the exact-input client off")."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent.estimators import range_config
from assistloc_host.ranging.range_filter import HEADING_BIAS, RangeFilterConfig, RangeLocalizer

SPIN_RATE = 0.5  # rad/s, the calibration spin of the simulated clients (thesis-maze: 16 s in place at 0.5 rad/s)
TURN_ERROR = 0.03  # the robot turns 3 % more than its encoders say (a wheelbase error and the scrub)


def _spin_then_headings(from_start: bool, headings: int = 20) -> tuple[RangeLocalizer, float]:
    """Started at the true pose (yaw sigma 3 deg), a 16 s spin in place with no heading (the encoders 3 % short,
    their turn-rate variance enough to state it), then standing and given the true heading at 1 deg every 0.1 s;
    the filter and its yaw error at the end."""
    f = RangeLocalizer(RangeFilterConfig(heading_bias_from_start=from_start))
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, math.radians(3.0) ** 2]))
    yaw, t = 0.0, 0.0
    for _ in range(320):
        t += 0.05
        yaw += SPIN_RATE * (1.0 + TURN_ERROR) * 0.05
        f.odometry(t, (0.0, 0.0, SPIN_RATE), (1e-6, 1e-6, 0.02))
    for _ in range(headings):
        t += 0.1
        f.odometry(t, (0.0, 0.0, 0.0), (1e-6, 1e-6, 1e-6))
        f.heading(t, math.remainder(yaw, math.tau), math.radians(1.0) ** 2)
    (_, _, est), _ = f.pose()
    return f, math.remainder(est - yaw, math.tau)


def test_a_true_heading_after_the_spin_corrects_the_yaw_when_referred_to_the_start():
    """The spin leaves the yaw 0.24 rad short. Its bias at the start spot being the start yaw's own error (3 deg),
    the first true headings put the yaw within 1.5 deg; main's free bias state (0.2 rad) takes about half of the
    error as a compass bias and keeps the yaw off, however many headings the standing robot gets."""
    _, err_ref = _spin_then_headings(True)
    _, err_free = _spin_then_headings(False)
    spin_error = SPIN_RATE * TURN_ERROR * 16.0
    assert abs(err_ref) < math.radians(1.5), err_ref
    assert abs(err_free) > 0.25 * spin_error, err_free


def test_the_bias_is_held_on_the_spot_and_walks_from_the_first_heading():
    """start_at adds the bias state correlated -1 with the start yaw (its error is the yaw's, negated) and no walk;
    the first heading starts its walk at heading_bias_rate. Off: no state before the first heading."""
    f = RangeLocalizer(RangeFilterConfig(heading_bias_from_start=True))
    p0 = math.radians(3.0) ** 2
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, p0]))
    h = f.bank[0]
    j = h.slot[HEADING_BIAS]
    assert h.P[j, j] == p0 and h.P[j, 2] == -p0 and h.q[j] == 0.0
    f.odometry(10.0, (0.0, 0.0, 0.0), (1e-6, 1e-6, 1e-6))
    assert h.P[j, j] == p0  # standing on the reference spot: no walk
    f.heading(10.0, 0.0, 1e-4)
    assert h.q[j] == RangeFilterConfig().heading_bias_rate
    g = RangeLocalizer(RangeFilterConfig())
    g.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, p0]))
    assert HEADING_BIAS not in g.bank[0].slot


def test_off_for_the_assisted_variant_by_default():
    """Measured mixed on replays: the assisted client's config keeps main's free bias."""
    assert not range_config("odom_mag_ranges_assisted", RangeFilterConfig(), 0.21).heading_bias_from_start
