"""Closure refinement after the last scan (Slam.refine_closures) and the pose graph's edge replacement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.slam.geometry import compose, relative, wrap
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig
from assistloc_host.slam.pose_graph import PoseGraph

from test_slam_core import ROOM, ring_scan

N = 50  # keyframes once round the room; the last one closes onto the first pass
CHAIN_INFO = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])


def _truth() -> list[np.ndarray]:
    """A lap of the 6 x 4 m room: an ellipse 2 x 1.2 m about its centre, facing along it."""
    return [np.array([2.0 * math.cos(a), 1.2 * math.sin(a), a + math.pi / 2])
            for a in np.linspace(0.0, 2 * math.pi * (N - 1) / N, N)]


def _lap(closure_error) -> tuple[Slam, list[np.ndarray], int]:
    """A Slam of one lap (true chain edges, 2 cm / 0.01 rad) whose last keyframe's closure onto keyframe 3 is off
    by `closure_error` (as if matched against a submap drawn from drifted poses), solved; and the truth."""
    truth = _truth()
    slam = Slam(SlamConfig())
    for k, p in enumerate(truth):
        pts = ring_scan(ROOM, p, seed=k + 1)
        kf = Keyframe(float(k), pts.astype(np.float32), np.zeros(2), 0.0)
        kf.mapped = slam.mapped_hits(kf)
        slam.keyframes.append(kf)
        slam.graph.add_node(p)
        slam._scan_refs.append((float(k), k, np.zeros(3)))
        if k:
            slam._chain_edges.append(slam.graph.add_edge(k - 1, k, relative(truth[k - 1], p), CHAIN_INFO))
            slam._chain_cov.append(np.linalg.inv(CHAIN_INFO))
    z = compose(relative(truth[3], truth[-1]), closure_error)
    e = slam.add_loop_edge(3, N - 1, z, np.diag([1 / 0.01 ** 2, 1 / 0.01 ** 2, 1 / 0.005 ** 2]))
    slam.graph.optimize()
    return slam, truth, e


def _node_error(slam: Slam, truth: list[np.ndarray]) -> float:
    """Largest keyframe position error after aligning on keyframe 0 (the graph's anchor)."""
    return max(math.hypot(*(n[:2] - t[:2])) for n, t in zip(slam.graph.nodes, truth))


def test_a_closure_from_a_drifted_submap_is_refined_on_the_optimised_graph() -> None:
    """The closure 6 cm / 1.1 deg off bends the lap; re-matched against keyframe 3's part of the first pass at the
    optimised poses it is within 1.5 cm and 0.3 deg of the truth (re-tied to whichever keyframe its scan lands on),
    and the lap's largest error falls below a third of what it was."""
    slam, truth, e = _lap([0.05, -0.035, 0.02])
    bent = _node_error(slam, truth)
    assert bent > 0.02
    slam.refine_closures()
    i, j, z, _ = slam.graph.edges[e]
    assert j == N - 1 and abs(i - 3) <= SlamConfig().submap_keyframes // 2
    d = relative(relative(truth[i], truth[j]), z)
    assert math.hypot(d[0], d[1]) < 0.015 and abs(wrap(d[2])) < math.radians(0.3)
    assert _node_error(slam, truth) < bent / 3
    traj = slam.trajectory()  # the scored output follows the refined graph
    np.testing.assert_allclose(traj[:, 1:3], np.array(slam.graph.nodes)[:, :2], atol=1e-9)


def test_a_right_closure_stays_and_a_wrong_refinement_is_refused() -> None:
    """A closure that is right stays within the match's precision in this room (1.5 cm); one the scan cannot confirm (its keyframe's scan
    replaced by a different room's, so the re-match lands elsewhere or fails its checks) keeps its edge."""
    slam, truth, e = _lap([0.0, 0.0, 0.0])
    slam.refine_closures()
    i, j, z, _ = slam.graph.edges[e]
    d = relative(relative(truth[i], truth[j]), z)
    assert math.hypot(d[0], d[1]) < 0.015 and abs(wrap(d[2])) < math.radians(0.3)
    assert _node_error(slam, truth) < 0.015

    slam, truth, e = _lap([0.05, -0.035, 0.02])
    before = slam.graph.edges[e]
    far = compose(truth[-1], [0.0, 0.0, math.pi / 2])  # the same room seen turned by a quarter: no fit near
    slam.keyframes[-1].points = ring_scan(ROOM, far, seed=99).astype(np.float32)
    slam.keyframes[-1].mapped = slam.mapped_hits(slam.keyframes[-1])
    slam.refine_closures()
    after = slam.graph.edges[e]
    assert after[0] == before[0]
    np.testing.assert_array_equal(after[2], before[2])


def test_replaced_edge_solves_as_if_it_had_been_added_so() -> None:
    """PoseGraph.replace_edge after a solve (its arrays cached, a node re-tied): the next solve equals that of a graph
    built with the new edge from the start; refused during a solve."""
    rng = np.random.default_rng(3)
    truth = [np.array([math.cos(a), math.sin(a), a + math.pi / 2]) for a in np.linspace(0, 5.5, 30)]
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])

    def graph(closure: tuple[int, np.ndarray]) -> PoseGraph:
        g = PoseGraph()
        g.add_node(truth[0])
        for k in range(1, len(truth)):
            g.add_node(compose(g.nodes[-1], relative(truth[k - 1], truth[k]) + rng.normal(0, [0.02, 0.02, 0.01])))
            g.add_edge(k - 1, k, relative(g.nodes[k - 1], g.nodes[k]), info)
        g.add_edge(closure[0], 29, closure[1], info * 4, robust=True)
        return g

    wrong, right = (2, relative(truth[2], truth[29]) + [0.3, 0.0, 0.0]), (4, relative(truth[4], truth[29]))
    a = graph(wrong)
    rng = np.random.default_rng(3)
    b = graph(right)
    a.optimize()
    a.nodes = [n.copy() for n in b.nodes]  # same start as b
    a.scales[:] = b.scales
    a.replace_edge(len(a.edges) - 1, *right, info * 4)
    a.optimize()
    b.optimize()
    np.testing.assert_allclose(np.array(a.nodes), np.array(b.nodes), atol=1e-9)
    np.testing.assert_allclose(a.edge_chi2(), b.edge_chi2(), atol=1e-9)
    b.start_solve()
    with pytest.raises(RuntimeError, match="during a solve"):
        b.replace_edge(0, 0, np.zeros(3), info)
