"""The final refinement against map nodes of their own (SlamConfig.final_submap_nodes, Slam.refine_final_submaps)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig

from test_slam_core import ROOM, ring_scan

N = 50  # keyframes a lap of the room
SLID = N + 20  # the chain edge into this keyframe of the second lap slides
CHAIN_INFO = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])


def _truth() -> list[np.ndarray]:
    """Two laps of the 6 x 4 m room: an ellipse 2 x 1.2 m about its centre, facing along it."""
    a = np.linspace(0.0, 2 * math.pi * (N - 1) / N, N)
    return [np.array([2.0 * math.cos(t), 1.2 * math.sin(t), t + math.pi / 2]) for t in np.r_[a, a]]


def _two_laps(slide: float, keyframes: int = 2 * N) -> tuple[Slam, list[np.ndarray]]:
    """A Slam of two laps with true chain edges (2 cm / 0.01 rad) but the one into keyframe SLID, which slid
    `slide` m along the way (a scan-to-map match gone wrong), and one true closure of the second lap's last keyframe
    onto the first lap's; solved. Each keyframe sees the room with its own range noise. With fewer `keyframes`, the
    first of them only, no closure."""
    truth = _truth()[:keyframes]
    slam = Slam(SlamConfig(final_submap_nodes=True))
    nodes = [truth[0]]
    for k, p in enumerate(truth):
        pts = ring_scan(ROOM, p, seed=k + 1)
        kf = Keyframe(float(k), pts.astype(np.float32), np.zeros(2), 0.0)
        kf.mapped = slam.mapped_hits(kf)
        slam.keyframes.append(kf)
        z = relative(truth[k - 1], p) if k else None
        if k == SLID:
            z = compose(z, [slide, 0.0, 0.0])
        if k:
            nodes.append(compose(nodes[-1], z))
        slam.graph.add_node(nodes[-1])
        slam._scan_refs.append((float(k), k, np.zeros(3)))
        if k:
            slam._chain_edges.append(slam.graph.add_edge(k - 1, k, z, CHAIN_INFO))
            slam._chain_cov.append(np.linalg.inv(CHAIN_INFO))
    if keyframes == 2 * N:
        slam.add_loop_edge(N - 1, 2 * N - 1, relative(truth[N - 1], truth[-1]),
                           np.diag([1 / 0.01 ** 2, 1 / 0.01 ** 2, 1 / 0.005 ** 2]))
    slam.graph.optimize()
    return slam, truth


def _way_back_error(slam: Slam, truth: list[np.ndarray]) -> float:
    """Mean position error of the second lap's keyframes (the first lap is where the graph holds them)."""
    return float(np.mean([math.hypot(*(n[:2] - t[:2])) for n, t in zip(slam.graph.nodes[N:], truth[N:])]))


def test_a_slid_chain_edge_is_set_right_by_the_maps_of_the_other_pass() -> None:
    """The chain edge into keyframe 70 slid 12 cm: the closure at the end spreads the slide over the second lap.
    Each group of the second lap is matched in a map of the first lap's keyframes, a node of its own tied to all of
    them: the way back's mean error falls from over 3 cm to within the match's precision in this room (1.5 cm, as
    tests/test_slam_closure_refinement.py has it), and the map nodes stay out of the graph the trajectory and the
    map are drawn from."""
    slam, truth = _two_laps(0.12)
    bent = _way_back_error(slam, truth)
    assert bent > 0.03
    added = slam.refine_final_submaps()
    assert added > 0 and slam.final_map_edges_kept > 0.5 * added
    assert _way_back_error(slam, truth) < 0.015
    assert len(slam.graph.nodes) == 2 * N and len(slam.final_graph.nodes) > 2 * N  # map nodes: in its copy only
    traj = slam.trajectory()
    assert len(traj) == 2 * N
    np.testing.assert_allclose(traj[:, 1:3], np.array(slam.graph.nodes)[:, :2], atol=1e-9)
    grid = slam.grid  # drawn from the keyframes at their refined nodes, as a grid built from them alone
    alone = Slam(SlamConfig())._grid.empty_like()
    slam._integrate_many(alone, slam.graph.nodes, slam.keyframes)
    np.testing.assert_array_equal(grid.occupied(), alone.occupied())


def test_a_map_node_is_tied_to_every_keyframe_of_its_map_not_to_one() -> None:
    """Each map node has one edge to every keyframe its map is drawn from, each at that keyframe's drawn pose and
    with the graph's relative covariance for information: no keyframe of the map holds its frame alone (the largest
    tie's share of the node's tie information is well below one), and every group keyframe's edge leaves from it."""
    slam, _ = _two_laps(0.12)
    n = len(slam.graph.edges)
    slam.refine_final_submaps()
    g = slam.final_graph
    extra = g.edges[n:]
    maps = sorted({i for i, _, _, _ in extra})
    assert maps and all(m >= 2 * N for m in maps)
    for m in maps:
        ties = [om for (i, _, _, om), rb in zip(extra, g.robust[n:]) if i == m and not rb]
        scans = [j for (i, j, _, _), rb in zip(extra, g.robust[n:]) if i == m and rb]
        assert len(ties) >= 10 and scans
        share = max(np.trace(om[:2, :2]) for om in ties) / sum(np.trace(om[:2, :2]) for om in ties)
        assert share < 0.5


def test_off_by_default_and_nothing_to_match_changes_nothing() -> None:
    """Off by default; a pass shorter than loop_min_gap (no keyframe that far from any group) adds no map node and
    leaves the graph as it was."""
    assert SlamConfig().final_submap_nodes is False
    slam, _ = _two_laps(0.0, keyframes=SlamConfig().loop_min_gap - 10)
    before = np.array(slam.graph.nodes)
    assert slam.refine_final_submaps() == 0
    np.testing.assert_array_equal(np.array(slam.graph.nodes), before)
    assert len(slam.final_graph.nodes) == len(before)
