"""Acceptance in the thesis maze: the lead robot's route with drifting odometry and the RPLidar A1 model.

ATE RMSE <= 0.03 m and yaw RMSE <= 1 deg against ground truth; the saved map matches the true obstacles with
IoU >= 0.8 at 0.05 m (tolerance one cell, see slam.evaluation.map_iou); localization-only on the saved map from a
start guess off by 0.3 m and 10 deg converges within 5 scans.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import MAZE_CSV, MAZE_LEAD_ROUTE, MAZE_LEAD_SQUARE, World
from assistloc_host.slam.evaluation import ate_rmse, map_iou, run_slam, simulate, trajectory_errors
from assistloc_host.slam.localizer import Localizer
from assistloc_host.slam.map_io import load_map, save_map
from assistloc_host.slam.mapper import Slam, SlamConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_csv(MAZE_CSV)


@pytest.fixture(scope="module")
def mapped(world, tmp_path_factory):
    # Every second revolution (2.75 Hz) keeps the file fast; that is the harder case for the matcher.
    run = simulate(world, MAZE_LEAD_ROUTE, RPLidarA1Model(world, np.random.default_rng(1)), every=2)
    slam = Slam(SlamConfig())
    run_slam(slam, run)
    yaml = save_map(slam.grid, tmp_path_factory.mktemp("map") / "map.yaml")
    return run, slam, yaml


def test_route_is_long_and_odometry_drifts(mapped) -> None:
    run, _, _ = mapped
    assert len(run.revolutions) > 900  # the full route, six minutes at 2.75 Hz
    drift = np.hypot(*(run.odom[-1, :2] - run.truth[-1, :2]))
    assert drift > 1.0  # without the lidar the pose would be metres off


def test_trajectory_error_against_ground_truth(mapped) -> None:
    run, slam, _ = mapped
    ate, yaw = ate_rmse(slam.trajectory(corrected=False), run)  # the online estimate, as the fusion sees it
    assert ate <= 0.03
    assert math.degrees(yaw) <= 1.0
    ate_c, yaw_c = ate_rmse(slam.trajectory(corrected=True), run)
    assert ate_c <= 0.03 and math.degrees(yaw_c) <= 1.0


def test_map_matches_true_obstacles(mapped, world) -> None:
    run, slam, yaml = mapped
    grid = load_map(yaml)
    assert grid.resolution == pytest.approx(0.05)
    iou = map_iou(grid, world, run)
    assert iou >= 0.8
    # The metric is not trivially satisfied: the same map shifted by 0.2 m fails it.
    shifted = load_map(yaml)
    shifted.origin = shifted.origin + np.array([0.2, 0.0])
    assert map_iou(shifted, world, run) < 0.5


def test_localization_only_converges_from_wrong_guess(mapped, world) -> None:
    _, _, yaml = mapped
    grid = load_map(yaml)
    run = simulate(world, MAZE_LEAD_SQUARE, RPLidarA1Model(world, np.random.default_rng(9)))
    run.revolutions = run.revolutions[:40]
    truth0 = run.truth_at(run.revolutions[0].times[-1])[0]
    for dx, dy, dyaw in ((0.3, 0.0, 10.0), (-0.21, 0.21, -10.0)):
        guess = truth0 + np.array([dx, dy, math.radians(dyaw)])
        loc = Localizer(grid, guess)
        results = run_slam(loc, run)
        pos, yaw = trajectory_errors(np.array([(r.t, *r.pose) for r in results]), run)
        assert pos[4] < 0.05 and abs(math.degrees(yaw[4])) < 1.0  # within 5 scans
        assert pos[4:].max() < 0.06 and np.abs(np.degrees(yaw[4:])).max() < 1.5  # and it stays there
