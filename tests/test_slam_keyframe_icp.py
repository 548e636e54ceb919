"""Scan-to-keyframe ICP (slam/scan_icp.py) and the chain edge it checks (SlamConfig.keyframe_icp)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.geometry import relative, wrap
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.scan import Scan
from assistloc_host.slam.scan_icp import point_to_line_icp

from test_slam_core import ROOM, ring_scan

ANGLES = np.linspace(-math.pi, math.pi, 360, endpoint=False)


def test_icp_recovers_the_relative_pose_of_two_scans_and_states_its_spread() -> None:
    """Two noisy (5 mm) scans of the room 0.3 m / 0.2 rad apart, started 6 cm / 0.04 rad off: within 5 mm and
    2 mrad, over ten noise draws; the stated covariance is of the draws' spread (each draw's error within 4 of its
    own sigmas: a Hessian covariance that were a hundred times too tight or too loose would fail)."""
    a_pose, b_pose = np.array([-0.8, 0.2, 0.1]), np.array([-0.55, 0.35, 0.3])
    truth = relative(a_pose, b_pose)
    for seed in range(10):
        a, b = ring_scan(ROOM, a_pose, seed=2 * seed + 1), ring_scan(ROOM, b_pose, seed=2 * seed + 2)
        res = point_to_line_icp(a, b, truth + [0.05, -0.03, 0.04])
        assert res is not None
        err = res.pose - truth
        err[2] = wrap(err[2])
        assert math.hypot(err[0], err[1]) < 0.005 and abs(err[2]) < 0.002
        sig = np.sqrt(np.diag(res.covariance))
        assert np.all(np.abs(err) < 4 * sig + 1e-4)
        assert np.all(sig < 0.005)


def test_icp_refuses_scans_that_do_not_overlap() -> None:
    """The second scan from 5 m away (outside the room's other half, guessed at the origin): too few pairs."""
    a = ring_scan(ROOM, (-2.0, -1.0, 0.0), seed=1)
    b = ring_scan(ROOM, (2.5, 1.6, 2.0), seed=2)
    assert point_to_line_icp(a, b, np.zeros(3)) is None


def test_icp_refuses_a_bare_corridor() -> None:
    """Two walls 2 m apart and 40 m long, scans 0.3 m apart along them: nothing holds the lengthwise position, so no
    alignment (a Hessian covariance would rest on the few far hits and not be believed); the same pair with an end
    wall in reach is aligned."""
    walls = [Box(0.0, 1.0, 40.0, 0.1), Box(0.0, -1.0, 40.0, 0.1)]
    pa, pb = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.02, 0.01])
    bare = World(boxes=walls)
    a, b = ring_scan(bare, pa, max_range=8.0, seed=1), ring_scan(bare, pb, max_range=8.0, seed=2)
    assert point_to_line_icp(a, b, relative(pa, pb) + [0.04, 0.0, 0.0]) is None
    ended = World(boxes=walls + [Box(2.5, 0.0, 0.1, 2.0)])
    a, b = ring_scan(ended, pa, max_range=8.0, seed=1), ring_scan(ended, pb, max_range=8.0, seed=2)
    res = point_to_line_icp(a, b, relative(pa, pb) + [0.04, 0.0, 0.0])
    assert res is not None and math.hypot(*(res.pose[:2] - relative(pa, pb)[:2])) < 0.01


def _slid_run(keyframe_icp: bool) -> tuple[Slam, list[np.ndarray]]:
    """Three keyframes 0.5 m apart along the room with exact odometry; then the matching map is replaced by one drawn
    from the same keyframes 8 cm / 0.01 rad off (a rebuild from poses the graph has not reconciled), and the next
    scan is matched there: the match slides by that, inside the odometry gate of a 0.5 m step."""
    slam = Slam(SlamConfig(loop_closure=False, keyframe_icp=keyframe_icp))
    poses = [np.array([-1.6 + 0.5 * k, 0.3, 0.05 * k]) for k in range(5)]
    for k, pose in enumerate(poses[:3]):
        r = ROOM.raycast(pose[0], pose[1], pose[2] + ANGLES, 12.0)
        assert slam.process(float(k), Scan(ANGLES, np.where(np.isfinite(r), r, 0.0)), pose).map_updated
    wrong = slam._grid.empty_like()
    off = np.array([0.08, -0.0, 0.01])
    slam._integrate_many(wrong, [p + off for p in poses[:3]], slam.keyframes)
    slam._grid = wrong
    for k, pose in enumerate(poses[3:], start=3):
        r = ROOM.raycast(pose[0], pose[1], pose[2] + ANGLES, 12.0)
        assert slam.process(float(k), Scan(ANGLES, np.where(np.isfinite(r), r, 0.0)), pose).map_updated
    return slam, poses


def test_a_chain_edge_slid_in_a_wrong_map_takes_the_scans_own_alignment() -> None:
    """Without the check the chain edge into keyframe 3 is off by most of the map's 8 cm (the odometry prior holds
    the rest), and the graph would keep it; with it, that edge is the ICP's, within 1 cm and 3 mrad of the true step,
    and the edges before and after (which agree with their map) are as they were."""
    for keyframe_icp in (False, True):
        slam, poses = _slid_run(keyframe_icp)
        errors = []
        for e in slam._chain_edges:
            i, j, z, _ = slam.graph.edges[e]
            d = relative(relative(poses[i], poses[j]), z)
            errors.append((math.hypot(d[0], d[1]), abs(wrap(d[2]))))
        slid = errors[2]
        if keyframe_icp:
            assert slid[0] < 0.01 and slid[1] < 0.003
            assert slam.icp_replaced == 1
        else:
            assert slid[0] > 0.04
        assert errors[0][0] < 0.015 and errors[1][0] < 0.015 and errors[3][0] < 0.015
