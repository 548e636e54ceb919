"""A range is the ping's flight from where the receiver was when the ping left: `RangeEstimator(sound_speed=)`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.estimators import RangeEstimator, _flight_start
from assistloc_host.localization import Beacon, BeaconTable
from assistloc_host.ranging.range_filter import RangeFilterConfig

BEACONS = {1: (0.0, 0.0, 3.0), 2: (12.0, 0.0, 3.0), 3: (0.0, 8.0, 3.0), 4: (12.0, 8.0, 3.0)}
RECEIVER_Z = 0.2
SOUND = 343.0


def test_the_pose_at_the_flights_start_is_the_twist_held_back():
    x, y, yaw, (dx, dy) = _flight_start(1.0, 2.0, 0.3, (0.5, 0.2), 0.03)
    assert yaw == pytest.approx(0.3 - 0.006)
    assert (dx, dy) == pytest.approx((0.015 * math.cos(0.297), 0.015 * math.sin(0.297)))
    assert (x, y) == pytest.approx((1.0 - dx, 2.0 - dy))
    assert _flight_start(1.0, 2.0, 0.3, (0.0, 0.0), 0.03) == (1.0, 2.0, 0.3, (0.0, 0.0))


def _drive(sound_speed: float | None, seed: int) -> float:
    """Mean along-track error (m, + ahead) over the last 10 s of 30 s driving east at 0.5 m/s, every range the
    distance from the receiver's position when its ping left (flight r / c before its time stamp), 5 mm noise."""
    rng = np.random.default_rng(seed)
    est = RangeEstimator(BeaconTable(Beacon(k, *v) for k, v in BEACONS.items()), RECEIVER_Z, (0.05, 0.0),
                         RangeFilterConfig(stated_sigma=0.01), 0.02 ** 2, sound_speed=sound_speed)
    v, dt = 0.5, 0.04
    est.start(0.0, np.array([1.0, 4.0, 0.0]), np.diag([0.01 ** 2, 0.01 ** 2, 0.01 ** 2]))
    along = []
    for k in range(1, 750):
        t = k * dt
        est.odometry(t, v, 0.0, np.diag([0.01 ** 2, 0.01 ** 2]))
        if k % 5 == 0:
            est.heading(t, rng.normal(0.0, 0.02))
        if k % 2 == 0:
            b = 1 + (k // 2) % 4
            bx, by, bz = BEACONS[b]
            r = 0.0
            for _ in range(3):  # the flight time and the receiver's position then, to convergence
                x = 1.0 + 0.05 + v * (t - r / SOUND)
                r = math.sqrt((x - bx) ** 2 + (4.0 - by) ** 2 + (bz - RECEIVER_Z) ** 2)
            est.range(t, b, r + rng.normal(0.0, 0.005), 0.01 ** 2)
        if t > 20.0:
            (x, _, _), _ = est.filter.pose()
            along.append(x - (1.0 + v * t))
    return float(np.mean(along))


def test_ranges_from_the_flights_start_leave_no_lag_behind_a_moving_robot():
    """Stamped when heard, a range is 20-40 ms of flight old: at 0.5 m/s the filter that takes it as from where the
    robot is now is pulled back along the track; with the flight time it is not."""
    seeds = range(1, 4)
    now = np.array([_drive(None, s) for s in seeds])
    flight = np.array([_drive(SOUND, s) for s in seeds])
    assert np.all(now < -0.004), now
    assert np.all(np.abs(flight) < 0.4 * np.abs(now)), (flight, now)
