"""RPLidar A1 measurement model: geometry, timing, motion skew, gating, dropouts and reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.sim.lidar_model import RPLidarA1Model, laser_angle_rad, wire_angle_deg
from assistloc_host.sim.world import Box, World

ROOM = World(boxes=[Box(0.0, 3.05, 6.1, 0.1), Box(0.0, -3.05, 6.1, 0.1),
                    Box(3.05, 0.0, 0.1, 6.1), Box(-3.05, 0.0, 0.1, 6.1)])  # 6 x 6 m room, inner faces at +-3


def still(x=0.0, y=0.0, yaw=0.0):
    return lambda t: (np.full_like(t, x), np.full_like(t, y), np.full_like(t, yaw))


def test_static_scan_matches_room_geometry() -> None:
    m = RPLidarA1Model(ROOM, np.random.default_rng(1), points_per_rev=720, dropout=0.0)
    rev = m.revolution(10.0, still(0.5, -0.5, 0.3))
    assert rev.angles.shape == rev.ranges.shape == rev.times.shape == rev.quality.shape == (720,)
    # Ground truth: distance from (0.5, -0.5) along world angle yaw + a to the square's faces.
    wa = rev.angles + 0.3
    with np.errstate(divide="ignore"):
        tx = np.where(np.cos(wa) > 0, 2.5, 3.5) / np.abs(np.cos(wa))
        ty = np.where(np.sin(wa) > 0, 3.5, 2.5) / np.abs(np.sin(wa))
    truth = np.minimum(tx, ty)
    err = rev.ranges - truth
    assert np.all(rev.ranges > 0)
    assert np.abs(err).max() < 0.1
    assert 0.005 < err.std() < 0.04  # noise is present and about sigma = 2 mm + 0.5 %
    assert np.all(rev.quality > 0)


def test_timing_rate_and_clockwise_sweep() -> None:
    m = RPLidarA1Model(ROOM, np.random.default_rng(2), points_per_rev=360)
    rev = m.revolution(1.0, still())
    assert rev.times[0] == pytest.approx(1.0)
    assert np.all(np.diff(rev.times) > 0)
    assert 0.9 / 5.5 < rev.end_time - rev.start_time < 1.1 / 5.5
    # The head turns clockwise: the CCW laser angle decreases with time (mod 2 pi) on all but the wrap point.
    d = np.diff(np.unwrap(rev.angles))
    assert np.all(d < 0) and np.abs(d).mean() == pytest.approx(2 * math.pi / 360, rel=0.05)
    nxt = m.revolution(rev.end_time, still())
    assert nxt.start_time == rev.end_time


def test_motion_during_revolution_skews_scan() -> None:
    """Each point is measured from the pose at its own time: a robot driving at 1 m/s toward a wall sees it closer
    at the end of the revolution than at the start."""
    wall = World(boxes=[Box(5.0, 0.0, 0.1, 40.0)])
    m = RPLidarA1Model(wall, np.random.default_rng(3), points_per_rev=1450, range_sigma_abs=0.0,
                       range_sigma_rel=0.0, dropout=0.0)
    rev = m.revolution(0.0, lambda t: (1.0 * t, np.zeros_like(t), np.zeros_like(t)))
    ahead = np.abs(rev.angles) < math.radians(0.5)
    ahead_t = rev.times[ahead]
    np.testing.assert_allclose(rev.ranges[ahead], 4.95 - ahead_t, atol=1e-3)


def test_gates_and_dropouts() -> None:
    far = World(boxes=[Box(13.0, 0.0, 0.1, 2.0), Box(0.1, 0.0, 0.02, 0.3)])
    m = RPLidarA1Model(far, np.random.default_rng(4), points_per_rev=360, dropout=0.0)
    rev = m.revolution(0.0, still())
    assert np.all(rev.ranges[np.abs(rev.angles) < 0.5] == 0.0)  # the 0.09 m post is inside the 0.15 m gate
    assert np.all(rev.ranges[np.abs(np.abs(rev.angles) - math.pi / 2) < 0.3] == 0.0)  # nothing there: no return
    assert np.all(rev.quality[rev.ranges == 0] == 0)
    m = RPLidarA1Model(ROOM, np.random.default_rng(5), points_per_rev=1450, dropout=0.1)
    frac = np.mean([np.mean(m.revolution(0.0, still()).ranges == 0) for _ in range(5)])
    assert 0.07 < frac < 0.13


def test_seeded_runs_repeat_and_seeds_differ() -> None:
    a = RPLidarA1Model(ROOM, np.random.default_rng(7)).revolution(0.0, still())
    b = RPLidarA1Model(ROOM, np.random.default_rng(7)).revolution(0.0, still())
    c = RPLidarA1Model(ROOM, np.random.default_rng(8)).revolution(0.0, still())
    np.testing.assert_array_equal(a.ranges, b.ranges)
    np.testing.assert_array_equal(a.angles, b.angles)
    assert not np.array_equal(a.ranges, c.ranges)


def test_wire_angle_round_trip_and_bad_parameters() -> None:
    a = np.linspace(-math.pi + 0.001, math.pi - 0.001, 100)
    np.testing.assert_allclose(laser_angle_rad(wire_angle_deg(a)), a, atol=1e-12)
    assert wire_angle_deg(math.radians(10.0)) == pytest.approx(350.0)  # 10 deg to the left is 350 deg clockwise
    with pytest.raises(ValueError, match="points_per_rev"):
        RPLidarA1Model(ROOM, np.random.default_rng(0), points_per_rev=100)
