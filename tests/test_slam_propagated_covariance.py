"""The SLAM's propagated pose covariance (`SlamResult.propagated_covariance`): along a bare corridor, where the scans
see only the two side walls, the stated along-corridor sigma grows with the distance driven while the across one
stays small, and the slide stays within it; the match covariance (what the lead's fusion took as the reference's)
stays a cm however far the robot slid. Where the scans see, it is never below the grid's cell quantization: the
SLAM's half-cell offset across the corridor, and its error in the thesis maze, stay within it."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import MAZE_CSV, MAZE_LEAD_SQUARE, Box, World
from assistloc_host.slam.evaluation import run_slam, simulate
from assistloc_host.slam.geometry import compose
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.scan import Scan

# A 40 m corridor 2.2 m wide, a room with posts at its west end (every direction seen there); the corridor's far end
# is beyond the matcher's 5 m reach from everywhere the robot drives in it.
CORRIDOR = World(boxes=[Box(10.0, 1.1, 40.0, 0.1), Box(10.0, -1.1, 40.0, 0.1), Box(30.05, 0.0, 0.1, 2.3),
                        Box(-10.05, 0.0, 0.1, 2.3), Box(-8.0, 0.6, 0.3, 0.3), Box(-7.0, -0.5, 0.4, 0.2, 0.5),
                        Box(-9.0, -0.2, 0.2, 0.5)])
ANGLES = np.linspace(-math.pi, math.pi, 360, endpoint=False)


def _drive(xs: np.ndarray, scale: float = 1.03, seed: int = 3) -> list:
    """Drive along y = 0 through xs (one scan a step), odometry 3 % long; the SLAM results."""
    rng = np.random.default_rng(seed)
    slam = Slam(SlamConfig(loop_closure=False))
    odom = np.array([xs[0], 0.0, 0.0])
    out = []
    for k, x in enumerate(xs):
        if k:
            odom = compose(odom, np.array([scale * (x - xs[k - 1]), 0.0, 0.0]))
        r = CORRIDOR.raycast(x, 0.0, ANGLES, 12.0) + 0.005 * rng.standard_normal(len(ANGLES))
        out.append(slam.process(0.2 * k, Scan(ANGLES, np.where(np.isfinite(r), r, 0.0)), odom))
    return out


def test_along_a_bare_corridor_the_stated_along_sigma_grows_with_the_distance_while_across_stays() -> None:
    xs = np.arange(-8.0, 12.0, 0.05)
    res = _drive(xs)
    sx = np.array([math.sqrt(r.propagated_covariance[0, 0]) for r in res])
    sy = np.array([math.sqrt(r.propagated_covariance[1, 1]) for r in res])
    match_sx = np.array([math.sqrt(r.covariance[0, 0]) for r in res])
    at = {x: int(np.argmin(np.abs(xs - x))) for x in (-6.0, -2.0, 4.0, 10.0)}
    # in the room at the start (posts: every direction seen) it stays the match's order
    assert sx[at[-6.0]] < 0.02 and sy[at[-6.0]] < 0.02
    # along: grows with the distance driven in the bare part (odometry 0.01 m a step floor, 5 % of it)
    assert 0.05 < sx[at[-2.0]] < sx[at[4.0]] < sx[at[10.0]]
    assert sx[at[10.0]] > 0.15
    # across: the side walls are seen at every scan
    assert sy[at[10.0]] < 0.03
    # the match covariance says a few cm all along: what the fusion took as the reference's
    assert match_sx[at[10.0]] < 0.03
    # the slide (0.1-0.2 m past x = 6) is within the propagated sigma, many times the match's
    err_x = np.abs(np.array([r.pose[0] for r in res]) - xs)
    assert err_x[at[10.0]] > 5 * match_sx[at[10.0]]
    assert np.all(err_x[at[-2.0]:] < 2.0 * sx[at[-2.0]:])


def test_across_a_bare_corridor_the_slams_half_cell_offset_stays_within_the_stated_sigma() -> None:
    # The SLAM places the robot 0.025 m (half a cell) off the corridor's axis however well the side walls are seen;
    # main's stated across sigma (the match's plus the start keyframe's 0) was 0.004-0.008 m: 3-7 sigma all along.
    xs = np.arange(-8.0, 12.0, 0.05)
    for seed in (3, 4):
        res = _drive(xs, seed=seed)[1:]
        sy = np.array([math.sqrt(r.propagated_covariance[1, 1]) for r in res])
        ey = np.array([r.pose[1] for r in res])
        assert np.max(np.abs(ey)) > 0.02  # the offset is there
        assert np.all(np.abs(ey) < 2.0 * sy)
        # ... and the floor is a cell's quantization (0.0144 m), not a growth from keyframe to keyframe
        assert np.all(sy < 0.02)


def test_in_the_maze_the_propagated_sigma_does_not_understate_the_slams_error() -> None:
    # Every direction is seen in the maze, so the covariance is the match's plus the best-known keyframe's; main
    # stated 0.007 m along x and left 17 % of the scans beyond 2 sigma there (honest: 5 %).
    world = World.from_csv(MAZE_CSV)
    for seed in (1, 2):
        run = simulate(world, MAZE_LEAD_SQUARE, RPLidarA1Model(world, np.random.default_rng(seed), points_per_rev=360))
        res = run_slam(Slam(SlamConfig()), run)[1:]  # the first scan defines the map frame: 0 by construction
        t = np.array([r.t for r in res])
        err = np.array([r.pose[:2] for r in res]) - run.truth_at(t)[:, :2]
        sig = np.sqrt(np.array([np.diag(r.propagated_covariance)[:2] for r in res]))
        assert np.all(np.mean(np.abs(err) > 2.0 * sig, axis=0) <= 0.05)
        assert np.all(np.sqrt(np.mean(sig ** 2, axis=0)) < 0.03)  # a floor, not a blow-up
