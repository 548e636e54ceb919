"""A rebuilt matching map checked against the last keyframe's own scan before it is matched in
(SlamConfig.rebuild_check_offset)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.scan import Scan

from test_slam_core import ROOM

ANGLES = np.linspace(-math.pi, math.pi, 360, endpoint=False)
POSES = [np.array([-1.6 + 0.4 * k, 0.3, 0.04 * k]) for k in range(8)]


def _scan(pose: np.ndarray) -> Scan:
    r = ROOM.raycast(pose[0], pose[1], pose[2] + ANGLES, 12.0)
    return Scan(ANGLES, np.where(np.isfinite(r), r, 0.0))


def _run(check: float | None, off: np.ndarray | None, move: np.ndarray = np.zeros(3)) -> Slam:
    """Three keyframes along the room with exact odometry; then (unless `off` is None) a solve ends that moves every
    node by `move` (the graph moved as one) and whose map rebuild draws the three `off` from their solved poses
    (a rebuild from older passes the solve left off the recent chain: not reconciled around the robot); it is
    applied on the next scan's keyframe, which is drawn at its node; four more keyframes follow."""
    slam = Slam(SlamConfig(loop_closure=False, rebuild_check_offset=check))
    for k, pose in enumerate(POSES[:3]):
        assert slam.process(float(k), _scan(pose), pose).map_updated
    if off is not None:
        g = slam.graph
        g.start_solve()
        g._x = np.array([compose(move, p) for p in g.nodes])
        g._phases = []  # ended
        rebuilt = slam._grid.empty_like()
        slam._integrate_many(rebuilt, [p + off for p in g._x], slam.keyframes)
        slam._update = [rebuilt, [], set(range(3)), [0]]  # the rebuild's keyframes integrated: applied next scan
    for k, pose in enumerate(POSES[3:], start=3):
        assert slam.process(float(k), _scan(pose), pose).map_updated
    assert slam.rebuilds == int(off is not None)
    return slam


def _step_errors(slam: Slam) -> list[float]:
    """Each chain edge's translation error against the true step (m)."""
    errors = []
    for e in slam._chain_edges:
        i, j, z, _ = slam.graph.edges[e]
        d = relative(relative(POSES[i], POSES[j]), z)
        errors.append(math.hypot(d[0], d[1]))
    return errors


def test_a_rebuilt_map_off_the_last_keyframe_is_held_back() -> None:
    """The rebuilt map drawn 12 cm off: the last keyframe's own scan lands 10 cm from its node there, beyond a cell,
    so the map is held back and the scans after are matched in the map they were matched in (the run is the one
    without the rebuild, to rounding); main's rule matches them in the rebuilt map (the nodes differ)."""
    off = np.array([0.12, 0.0, 0.0])
    checked, plain, unbuilt = _run(0.05, off), _run(None, off), _run(None, None)
    assert checked.rebuilds_held == 1 and checked.rebuild_offsets[0] > 0.05 and checked._held is not None
    nodes = [np.array(s.graph.nodes) for s in (checked, plain, unbuilt)]
    assert np.allclose(nodes[0], nodes[2], rtol=0.0, atol=1e-9)
    assert np.abs(nodes[1] - nodes[2]).max() > 1e-4


def test_a_held_map_moves_with_the_last_keyframe() -> None:
    """The solve moved the whole graph by 12 cm and 0.02 rad and its rebuilt map is held back: the held map is
    carried along by the last keyframe's move, so the scans after match in it in the new frame: every step within
    1.5 cm of the true one, every node at the moved true pose to 2 cm (carried wrongly the match would fight the
    12 cm with the odometry prior)."""
    move = np.array([0.12, -0.05, 0.02])
    checked = _run(0.05, np.array([0.12, 0.0, 0.0]), move)
    assert checked.rebuilds_held == 1
    assert max(_step_errors(checked)) < 0.015
    for pose, node in zip(POSES, checked.graph.nodes):
        assert math.hypot(*(compose(move, pose)[:2] - node[:2])) < 0.02


def test_a_rebuilt_map_that_agrees_is_matched_in() -> None:
    """The rebuilt map drawn where the nodes are: the last keyframe's scan lands on its node, nothing is held,
    and the run is the one without the check (same nodes)."""
    checked, plain = _run(0.05, np.zeros(3)), _run(None, np.zeros(3))
    assert checked.rebuilds_held == 0 and checked._held is None and checked.rebuild_offsets[0] < 0.01
    assert np.array_equal(np.array(checked.graph.nodes), np.array(plain.graph.nodes))
