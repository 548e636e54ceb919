"""Place recognition's search, on graphs laid out by hand: which submaps an attempt tries, how wide it searches each,
and when two closures of one attempt contradict each other (the long-loop logs of docs/slam.md)."""

from __future__ import annotations

import numpy as np
import pytest

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig


def slam_on(nodes: np.ndarray, chain_sigma: float = 0.01) -> Slam:
    """A Slam whose graph is `nodes` joined by chain edges of sigma chain_sigma (m and rad), the robot on the last."""
    slam = Slam(SlamConfig())
    cov = np.diag([chain_sigma ** 2] * 3)
    for k, p in enumerate(nodes):
        slam.graph.add_node(p)
        slam.keyframes.append(Keyframe(0.0, np.ones((20, 2), np.float32), np.zeros(2)))
        if k:
            slam.graph.add_edge(k - 1, k, relative(nodes[k - 1], p), np.linalg.inv(cov))
            slam._chain_cov.append(cov.copy())
    slam.pose = np.array(nodes[-1], float)
    return slam


def test_a_submap_is_a_candidate_by_its_nearest_keyframe_not_its_centre() -> None:
    """Keyframes 1.5 m apart (a fast robot or a slow laser): submap 0 spans 13.5 m. Next to its last keyframe the
    robot is 6.8 m from the submap's centre, farther than loop_radius (4 m), and the place must still be tried."""
    nodes = np.array([[1.5 * k, 0.0, 0.0] for k in range(60)])
    slam = Slam(SlamConfig())
    subs, anchors = slam._loop_candidates(59, nodes, np.array([13.5, 1.0, 0.0]))
    assert list(subs) == [0]
    np.testing.assert_array_equal(anchors[0], nodes[0])
    assert not len(slam._loop_candidates(59, nodes, np.array([13.5, 4.5, 0.0]))[0])  # 4.5 m from every keyframe


def _two_passes() -> np.ndarray:
    """Submap 0 and submap 6 both at the origin, everything else far away; keyframe 117 back at the origin."""
    nodes = []
    for k in range(118):
        if k < 10:
            nodes.append([0.1 * k, 0.0, 0.0])
        elif 60 <= k < 70:
            nodes.append([0.1 * (k - 60), 0.5, 0.0])
        else:
            nodes.append([100.0 + k, 0.0, 0.0])
    nodes[-1] = [0.3, 0.2, 0.0]
    return np.array(nodes)


def test_search_window_is_small_only_near_what_the_last_closure_corrected(monkeypatch) -> None:
    """Shortly after a closure tied to keyframe 62 the estimate is corrected relative to that pass (submap 6): a
    small window there. The older pass (submap 0) is as uncertain as before the closure: the full window."""
    slam = slam_on(_two_passes())
    slam._last_loop_kf, slam._last_loop_ties = 110, [62]
    windows = {}
    monkeypatch.setattr(slam, "_match_submap", lambda sub, anchor, pts, window: windows.update({sub: window}))
    assert not slam._try_loop_closure()
    cfg = slam.config
    assert windows == {0: cfg.loop_window_xy, 6: cfg.loop_recent_max_correction + 0.2}
    windows.clear()
    slam._last_loop_kf = 117 - cfg.loop_recent - 1  # no closure lately: the full window everywhere
    slam._try_loop_closure()
    assert windows == {0: cfg.loop_window_xy, 6: cfg.loop_window_xy}


@pytest.mark.parametrize("chain_sigma, kept", [(0.01, False), (0.03, True)])
def test_two_closures_disagree_only_beyond_what_the_chain_between_them_allows(monkeypatch, chain_sigma: float,
                                                                                kept: bool) -> None:
    """Submap 0 and submap 6 each say where keyframe 117 is; through their anchors the two places are 0.6 m apart.
    With the chain between the anchors (60 edges) good to about 8 cm that is a contradiction and both are dropped;
    with 23 cm it is the drift of the loop the closures close, and both go into the graph. (The fixed 0.2 m this
    replaced dropped both either way.) The chain after keyframe 60 is loose, so both pass the chain gate."""
    nodes = _two_passes()
    slam = slam_on(nodes, chain_sigma)
    truth = nodes[-1]
    match_cov = np.diag([0.01 ** 2, 0.01 ** 2, 0.002 ** 2])
    seen = {0: truth + [0.6, 0.0, 0.0], 6: truth}  # submap 0's pass drifted 0.6 m

    def match(sub, anchor, pts, window):
        return relative(anchor, seen[sub]), match_cov

    monkeypatch.setattr(slam, "_match_submap", match)
    monkeypatch.setattr(slam, "_tie_to_support", lambda k0, rel, cov: (k0, rel, cov))
    var = np.where(np.arange(len(nodes)) < 60, chain_sigma ** 2, 1.0)  # per chain edge (first order, no levers)
    monkeypatch.setattr(slam, "_chain_covariance", lambda a, b: np.eye(3) * var[a:b].sum())
    slam._last_loop_kf = -10 ** 9
    closed = slam._try_loop_closure()
    assert closed == kept
    assert len(slam._loop_edges) == (2 if kept else 0)
    assert slam.loop_rejected == (0 if kept else 2)
    if kept:
        implied = [compose(slam.graph.nodes[slam.graph.edges[e][0]], slam.graph.edges[e][2]) for e in slam._loop_edges]
        assert np.hypot(*(implied[0] - implied[1])[:2]) == pytest.approx(0.6)
