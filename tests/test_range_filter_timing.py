"""A range or heading between two odometry calls is predicted to with the velocity of the interval it lies in
(`RangeFilterConfig.hold_for_odometry`; docs/localization.md, issue 12zk): rocking in place, the range filter's yaw
stays on the odometry's integrated yaw."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from assistloc_host.agent import estimators
from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer

PERIOD = 0.04  # s: one mean twist per agent.core.FUSION_PERIOD
STEP = 0.15  # s: the motor-field excitation's step (localization.mag_spin.EXCITE_STEP_S)
RATE = 2.0  # rad/s
RANGE_EVERY = 2  # odometry periods: a range every 80 ms
RANGE_AT = 0.013  # s after an odometry call
BEACONS = {"A": (3.0, 0.0), "B": (0.0, 3.0), "C": (-3.0, -1.0)}
VAR = np.array([1e-6, 1e-6, 1e-6])


def rate(t: float) -> float:
    """The turn rate of rocking in place: +RATE and -RATE, STEP s each."""
    return RATE if int(t / STEP) % 2 == 0 else -RATE


def mean_rate(t0: float, t1: float, n: int = 400) -> float:
    ts = t0 + (np.arange(n) + 0.5) * (t1 - t0) / n
    return float(np.mean([rate(t) for t in ts]))


def rock(f: RangeLocalizer, seconds: float, headings: bool = False) -> tuple[float, float]:
    """Rock in place at the origin for `seconds`: odometry every PERIOD, the true ranges every RANGE_EVERY periods
    RANGE_AT after an odometry call, and (headings) a heading of no weight RANGE_AT after every other one. Returns
    the filter's yaw and the odometry's twists integrated, both at the last odometry (rad)."""
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    integrated = 0.0
    for k in range(round(seconds / PERIOD)):
        t0, t1 = k * PERIOD, (k + 1) * PERIOD
        w = mean_rate(t0, t1)
        f.odometry(t1, (0.0, 0.0, w), VAR)
        integrated += w * PERIOD
        tm = t1 + RANGE_AT
        if k % RANGE_EVERY == 0:
            for name, (bx, by) in BEACONS.items():
                f.range(tm, name, bx, by, math.hypot(bx, by), 0.01)
        elif headings:
            f.heading(tm, 0.0, 1e6)
    return float(f.pose()[0][2]), integrated


@pytest.mark.parametrize("headings", [False, True])
def test_rocking_keeps_the_yaw_on_the_odometry(headings: bool) -> None:
    yaw, odo = rock(RangeLocalizer(RangeFilterConfig(hold_for_odometry=True)), 6.0, headings)
    assert abs(math.degrees(yaw - odo)) < 0.2


def test_without_the_hold_the_yaw_leaves_the_odometry() -> None:
    """The defect the option fixes: each range predicted with the previous interval's velocity."""
    yaw, odo = rock(RangeLocalizer(RangeFilterConfig()), 6.0, headings=True)
    assert abs(math.degrees(yaw - odo)) > 1.0


def test_held_measurements_wait_for_the_odometry_and_keep_their_order() -> None:
    f = RangeLocalizer(RangeFilterConfig(hold_for_odometry=True))
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-2, 1e-2, 1e-2]))
    f.odometry(0.04, (0.0, 0.0, 0.0), VAR)
    f.range(0.07, "A", 3.0, 0.0, 3.1, 0.01)
    f.range(0.05, "B", 0.0, 3.0, 2.9, 0.01)
    assert f.heading(0.06, 0.1, 0.01) is None  # held: decided with the odometry
    assert [e[0] for e in f.held] == [0.07, 0.05, 0.06] and f.ranges_used == 0
    f.odometry(0.08, (0.0, 0.0, 0.0), VAR)
    assert f.held == [] and f.ranges_used == 2
    ref = RangeLocalizer(RangeFilterConfig())  # the same measurements in time order, no velocity to get wrong
    ref.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-2, 1e-2, 1e-2]))
    ref.odometry(0.04, (0.0, 0.0, 0.0), VAR)
    ref.range(0.05, "B", 0.0, 3.0, 2.9, 0.01)
    ref.heading(0.06, 0.1, 0.01)
    ref.range(0.07, "A", 3.0, 0.0, 3.1, 0.01)
    ref.odometry(0.08, (0.0, 0.0, 0.0), VAR)
    np.testing.assert_allclose(f.pose()[0], ref.pose()[0], atol=1e-12)
    np.testing.assert_allclose(f.pose()[1], ref.pose()[1], atol=1e-12)


def test_a_stall_takes_the_held_measurements_first() -> None:
    f = RangeLocalizer(RangeFilterConfig(hold_for_odometry=True))
    f.start_at(0.0, (0.0, 0.0, 0.0), np.diag([1e-2, 1e-2, 1e-2]))
    f.odometry(0.04, (0.0, 0.0, 0.0), VAR)
    f.range(0.05, "A", 3.0, 0.0, 3.1, 0.01)
    f.contact(0.06, np.array([[5.0, 5.0]]), 0.2, 0.05, 0.5)  # nothing in reach: only the release
    assert f.held == [] and f.ranges_used == 1


def test_the_option_sets_every_range_variant(monkeypatch) -> None:
    base = RangeFilterConfig()
    assert not any(estimators.range_config(v, base, 0.21).hold_for_odometry for v in estimators.RANGE_VARIANTS)
    monkeypatch.setattr(estimators, "RANGE_HOLD_FOR_ODOMETRY", True)
    assert all(estimators.range_config(v, base, 0.21).hold_for_odometry for v in estimators.RANGE_VARIANTS)
    assert estimators.range_config("odom_mag_ranges", replace(base, stated_sigma=0.3), 0.21).stated_sigma == 0.3


def test_the_first_fix_replay_holds_the_ranges_after_the_last_odometry() -> None:
    """One beacon per odometry period: the first fix takes three periods, and its replay predicts each later range
    with the odometry that covers it; the last one, after the last odometry, waits for the next."""
    f = RangeLocalizer(RangeFilterConfig(hold_for_odometry=True, stated_sigma=0.05))
    names = list(BEACONS)
    for k in range(3):
        f.odometry((k + 1) * PERIOD, (0.0, 0.0, 0.0), VAR)
        bx, by = BEACONS[names[k]]
        f.range((k + 1) * PERIOD + RANGE_AT, names[k], bx, by, math.hypot(bx, by), 0.0025)
    f.start()  # the first fix from what has arrived
    assert f.pose() is not None
    assert [(e[0], e[2][0]) for e in f.held] == [(3 * PERIOD + RANGE_AT, names[2])]
    assert f.ranges_used == 2
    f.odometry(4 * PERIOD, (0.0, 0.0, 0.0), VAR)
    assert f.held == [] and f.ranges_used == 3
    np.testing.assert_allclose(f.pose()[0][:2], (0.0, 0.0), atol=0.05)
