"""MatcherConfig.prediction_levels: the Gauss-Newton from the prediction on the finest levels only, and with
prediction_keep_pyramid the pyramid's as well, the better score kept.

A coarse level of the matching pyramid is max-pooled occupancy: its walls sit on its own cell lattice (0.2 m at the
third level). Along a corridor whose only lengthwise feature is a short stub, the pyramid started at the true pose
leaves it by up to 0.12 m, and the finest level's basin (a few 5 cm cells) does not bring it back. The finest level
alone stays within 2 cm, but a prediction 0.27 m off can leave it in a wrong place that scores well (docs/slam.md,
"Why the Karto-style peer's relative translation beats ours on orebro and seattle")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.matcher import MatcherConfig, ScanMatcher
from test_slam_match_evidence import ROOM

# A corridor 2 m wide; a 0.4 m stub on its left wall at x = 2.075 m, between the 0.2 m lattice's nodes, is all that
# fixes the position along it.
STUB = World(boxes=[Box(0.013, 1.021, 40.0, 0.1), Box(0.013, -0.979, 40.0, 0.1), Box(2.075, 0.8, 0.1, 0.4)])
TRUTH = np.array([1.0, 0.0, 0.0])
PRIOR = np.diag([0.15 ** 2, 0.15 ** 2, 0.03 ** 2])  # a 2 m step's odometry prior (SlamConfig's 1 cm + 5 % of it)


def _scan(world: World, pose, noise: float, seed: int, reach: float) -> np.ndarray:
    """A SICK-like half scan (181 beams over 180 degrees), points in the robot frame."""
    a = np.linspace(-math.pi / 2, math.pi / 2, 181)
    r = world.raycast(pose[0], pose[1], pose[2] + a, reach) + noise * np.random.default_rng(seed).standard_normal(181)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def _fields(world: World, poses):
    grid = OccupancyGrid(0.05, size_m=24.0)
    for p in poses:
        grid.integrate((p[0], p[1]), _scan(world, p, 0.0, 1, 10.0) + np.asarray(p[:2]))
    return grid.likelihood_fields(3)


def _along_errors(levels: int | None, keep_pyramid: bool = False) -> np.ndarray:
    fields = _fields(STUB, [(-1.0, 0.0, 0.0), (0.0, 0.0, 0.0)])
    matcher = ScanMatcher(MatcherConfig(prediction_levels=levels, prediction_keep_pyramid=keep_pyramid))
    return np.array([abs(matcher.match(fields, _scan(STUB, TRUTH, 0.01, seed, 5.0), TRUTH, prior_cov=PRIOR).pose[0]
                         - TRUTH[0]) for seed in range(30)])


def test_from_the_true_pose_the_pyramid_slides_along_the_corridor_and_the_finest_level_does_not() -> None:
    main, fine, both = _along_errors(None), _along_errors(1), _along_errors(1, keep_pyramid=True)
    assert (main > 0.04).sum() >= 3 and main.max() > 0.1  # main's pyramid: 5 of 30 draws 4-12 cm along
    assert fine.max() < 0.025 and fine.mean() < 0.5 * main.mean()
    assert both.max() < 0.025  # the finest level's result scores better wherever the pyramid slid


def test_a_prediction_beyond_the_finest_basin_needs_the_pyramid() -> None:
    # In the room, a prediction 0.27 m and 0.1 rad off: the finest level alone converges 0.17 m off at a score of
    # 0.92 (no fallback runs); kept beside it, the pyramid's result scores better and is taken.
    fields = _fields(ROOM, [(0.0, 0.0, 0.0)])
    truth = np.array([0.3, -0.2, 0.05])
    pts = _scan(ROOM, truth, 0.01, 3, 10.0)
    guess = truth + np.array([0.25, -0.1, 0.1])
    cov = np.diag([0.15 ** 2, 0.15 ** 2, 0.05 ** 2])

    def error(**options) -> float:
        res = ScanMatcher(MatcherConfig(**options)).match(fields, pts, guess, prior_cov=cov)
        assert not res.rejected and not res.fallback
        return float(np.hypot(*(res.pose - truth)[:2]))
    assert error() < 0.015
    assert error(prediction_levels=1) > 0.1
    assert error(prediction_levels=1, prediction_keep_pyramid=True) == error()


def test_off_every_level_runs_as_on_main() -> None:
    fields = _fields(STUB, [(-1.0, 0.0, 0.0), (0.0, 0.0, 0.0)])
    pts = _scan(STUB, TRUTH, 0.01, 0, 5.0)
    off = ScanMatcher(MatcherConfig()).match(fields, pts, TRUTH, prior_cov=PRIOR)
    every = ScanMatcher(MatcherConfig(prediction_levels=3)).match(fields, pts, TRUTH, prior_cov=PRIOR)
    np.testing.assert_array_equal(off.pose, every.pose)
    np.testing.assert_array_equal(off.covariance, every.covariance)
    # prediction_keep_pyramid alone (prediction_levels None) changes nothing
    alone = ScanMatcher(MatcherConfig(prediction_keep_pyramid=True)).match(fields, pts, TRUTH, prior_cov=PRIOR)
    np.testing.assert_array_equal(off.pose, alone.pose)


def test_no_level_at_all_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="prediction_levels"):
        MatcherConfig(prediction_levels=0)
