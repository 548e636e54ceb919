"""Along a bare corridor the end walls are the only along-corridor structure: the SLAM keeps its position along the
corridor only if it matches and maps points out to them (the warehouse aisles, docs/slam.md "Range limits").

A 2.2 m wide corridor 16 m long; the robot drives from 3 m left of the middle to 3 m right and back, so the end
walls stay 5-11 m away, beyond the 5 / 6 m limits the matcher had and inside the RPLidar A1's 12 m.
"""

from __future__ import annotations

import numpy as np
import pytest

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import Box, World
from assistloc_host.slam.evaluation import DriveConfig, run_slam, simulate
from assistloc_host.slam.mapper import Slam, SlamConfig

L, W = 8.0, 2.2  # half length, width


@pytest.fixture(scope="module")
def run():
    world = World(boxes=[Box(0, W / 2, 2 * L, 0.1), Box(0, -W / 2, 2 * L, 0.1),
                         Box(L, 0, 0.1, W), Box(-L, 0, 0.1, W)])
    drive = DriveConfig(left_scale_error=0.03, right_scale_error=0.03)  # odometry overstates travel by 3 %
    return simulate(world, [(3.0, 0.0), (-3.0, 0.0)], RPLidarA1Model(world, np.random.default_rng(3)),
                    start=(-3.0, 0.0, 0.0), cfg=drive, every=2)


def along_error(cfg: SlamConfig, run) -> float:
    """Largest error along the corridor (x) of the online estimate."""
    res = run_slam(Slam(cfg), run)
    t = np.array([r.t for r in res])
    x = np.array([r.pose[0] for r in res])
    return float(np.abs(x - run.truth_at(t)[:, 0]).max())


def test_end_walls_in_range_hold_the_position_along_the_corridor(run) -> None:
    err = along_error(SlamConfig(), run)
    print(f"largest along-corridor error {err:.3f} m")
    assert err < 0.07


def test_with_the_end_walls_out_of_range_the_estimate_slides(run) -> None:
    """The same run with the points cut at 5 / 6 m: the scans see two parallel walls only."""
    err = along_error(SlamConfig(match_max_range=5.0, map_max_range=6.0), run)
    print(f"largest along-corridor error with 5 / 6 m limits {err:.3f} m")
    assert err > 0.1
