"""A closure that alone vouches for a place (slam/verification.py, lone_closures; Slam.verification): a long loop
closed once by a look-alike leaves every pair certain and no closure that disagrees, so neither the consistency flag
nor the pairs' verdict sees it; the verdict re-matches such a closure in the largest window at the end. And the
consistency flag's rejected matches re-tested against the final graph (standing_rejections: counted)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.geometry import relative
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.slam.pose_graph import PoseGraph, edge_covariance
from test_slam_core import _straight_chain
from test_slam_loop_search import DOORS, DRIFTING, HALL, LOOSE, START, _long_loop

# Back in the door corridor (a door every 3.5 m), the estimate one door period off lengthwise: the fixed window
# holds one door pattern, the wrong one (test_slam_place_recognition.py: kept where the largest window likely holds
# the truth, a limit of the first stage).
DOOR_START = [np.array([0.8 * k - 1.0, 0.05 * math.sin(k), 0.0]) for k in range(10)]
DOOR_HERE, DOOR_OFFSET = np.array([1.5, 0.1, 0.0]), [3.5, 0.0, 0.0]


def test_others_covariance_is_the_graphs_without_the_edge() -> None:
    """Per edge, the covariance of its relative pose from every other edge equals the relative covariance of its
    two nodes in the graph without that edge (in the edge's error frame); a second, parallel closure makes the
    first's the tighter."""
    poses = [np.array([0.5 * k, 0.2 * math.sin(k / 4), 0.05 * k]) for k in range(30)]
    nodes = poses  # at the solution of its own edges: the edge's error frame is node j's
    tight = np.linalg.inv(np.diag([0.01, 0.01, 0.003]) ** 2)

    def chain() -> PoseGraph:
        g = PoseGraph()
        for k, p in enumerate(nodes):
            g.add_node(p)
            if k:
                g.add_edge(k - 1, k, relative(poses[k - 1], poses[k]), np.linalg.inv(np.diag([0.02, 0.03, 0.01]) ** 2))
        return g

    g = chain()
    first = g.add_edge(2, 27, relative(poses[2], poses[27]), tight, robust=True)
    alone = g.others_covariances([first])[0]
    without = edge_covariance(chain().relative_covariances(np.array([2, 27]))[0, 1], nodes[27][2])
    np.testing.assert_allclose(alone, without, rtol=1e-6, atol=1e-12)
    second = g.add_edge(4, 25, relative(poses[4], poses[25]), tight, robust=True)
    both = g.others_covariances([first, second])
    assert np.linalg.eigvalsh(alone - both[0]).min() > 0  # the second closure is information the first's others hold
    only_second = chain()
    only_second.add_edge(4, 25, relative(poses[4], poses[25]), tight, robust=True)
    np.testing.assert_allclose(both[0], edge_covariance(only_second.relative_covariances(np.array([2, 27]))[0, 1],
                                                        nodes[27][2]), rtol=1e-6, atol=1e-12)


def test_a_look_alike_closing_a_long_loop_alone_makes_the_map_unverified() -> None:
    """The door corridor's return one door off, the loop's chain LOOSE (the reach of its uncertainty beyond the
    largest window, which likely holds the truth): the first stage closes at the wrong door, 3.5 m off, and the
    graph agrees with itself (consistent; every pair that may overlap within reach: main's verdict said verified).
    The closure is all that ties the loop's ends (its others' sigma 3.5 m), and re-matched in the largest window
    the doors alike fail its margin: unverified, naming the closure."""
    slam = _long_loop(DOORS, DOOR_START, DOOR_HERE, DOOR_OFFSET, SlamConfig(), LOOSE, 4.0)
    cur = len(slam.graph.nodes) - 1
    assert slam._try_loop_closure() and len(slam._loop_edges) == 1
    slam.finish()
    assert abs(slam.graph.nodes[cur][0] - DOOR_HERE[0]) > 3.0  # one door off
    assert slam.consistency()[0]
    v = slam.verification()
    assert v.unverified_pairs == 0 and v.pairs > 0  # the pairs' verdict alone would vouch for it
    i, j = slam.graph.edges[slam._loop_edges[0]][:2]
    assert v.lone == [(i, j)] and v.unvouched == [(i, j)] and j == cur
    assert not v.verified and "look-alike" in v.message() and f"{i} -> {j}" in v.message()
    assert v.as_dict()["closures_lone_unvouched"] == [[i, j]]


def test_a_right_return_closing_a_long_loop_alone_stays_verified() -> None:
    """A long loop's return to a distinct place (the hall), the chain as loose: the closure is as alone, but it
    stands out in the largest window where it put the robot: verified."""
    here = np.array([0.4, -0.3, 0.1])
    slam = _long_loop(HALL, START, here, [0.6, -0.3, 0.05], SlamConfig(), LOOSE)
    cur = len(slam.graph.nodes) - 1
    assert slam._try_loop_closure()
    slam.finish()
    assert math.hypot(*(slam.graph.nodes[cur][:2] - here[:2])) < 0.1
    v = slam.verification()
    assert len(v.lone) == 1 and v.unvouched == [] and v.verified
    assert "alone vouch for a place" in v.message()


def test_a_closure_whose_others_reach_is_within_the_largest_window_is_not_re_matched() -> None:
    """With the chain's reach within the largest window (DRIFTING) the same wrong door is closed and nothing is
    lone: the verdict holds the closure to the search's windows, as the pairs (a limit: a look-alike the fixed
    window verified within the largest window's reach is not re-tested)."""
    slam = _long_loop(DOORS, DOOR_START, DOOR_HERE, DOOR_OFFSET, SlamConfig(), DRIFTING, 4.0)
    cur = len(slam.graph.nodes) - 1
    assert slam._try_loop_closure()
    slam.finish()
    assert abs(slam.graph.nodes[cur][0] - DOOR_HERE[0]) > 3.0
    called = []
    slam._stands_out = lambda e: called.append(e) or True
    v = slam.verification()
    assert v.lone == [] and called == [] and v.verified


def test_rejected_matches_are_re_tested_against_the_final_graph() -> None:
    """Four closures on a straight chain and two matches rejected during the run (as orebro seed 7's keyframe 168,
    matched in two submaps 0.6 m apart: both dropped). The final graph agrees with the right one and not with the one
    0.6 m off: one of the two still disagrees, and the flag counts that one: one in six, consistent (main counted
    both: more than one in four, inconsistent; docs/slam.md, "The verdict against the truth"). Both 0.6 m off: both
    still disagree, two in six, inconsistent."""
    info = np.diag([1e4, 1e4, 1e5])
    cov = np.linalg.inv(info)

    def slam_with(rejected: list[np.ndarray]):
        slam, truth = _straight_chain(info)
        for k in range(4):
            slam.add_loop_edge(k, 30 + k, relative(truth[k], truth[30 + k]), info)
        slam.graph.optimize()
        for rel in rejected:  # keyframe 36 matched in the submap beginning at keyframe 0
            slam._rejected_matches.append((36, 0, rel, cov))
        slam.loop_rejected = len(rejected)
        return slam

    _, truth = _straight_chain(info)
    right = relative(truth[0], truth[36])
    off = right + [0.6, 0.0, 0.0]
    one = slam_with([right, off])
    st = one.consistency_statistics()
    assert st["closures_rejected"] == 2 and st["closures_rejected_standing"] == 1
    assert st["disagreeing_rejected"] == [[0, 36]]
    consistent, message = one.consistency()
    assert consistent and "1 of them still disagreeing with the final graph" in message
    assert message.startswith("1 of 6 loop closures disagree with the final graph: 0 -> 36 (rejected)")
    both = slam_with([off, off + [0.0, 0.05, 0.0]])
    assert both.consistency_statistics()["closures_rejected_standing"] == 2
    assert not both.consistency()[0]
