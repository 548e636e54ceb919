"""The graph's own verdict on its map (slam/verification.py): where keyframes may be a revisit of one place but are
more uncertain relative to each other than the loop search reaches, the map is unverified; a closure that ties
them verifies it, and a chain that cannot come back to a place is not blamed for its uncertainty."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.geometry import relative
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.slam.pose_graph import PoseGraph
from assistloc_host.slam.verification import unverified_revisits

CFG = SlamConfig()
K2 = CFG.matcher.gate_chi2
BOUND = CFG.loop_window_max_xy / math.sqrt(K2)  # the largest window holds sqrt(K2) sigma of this (1.24 m)
# A match edge every 0.25 m: 1 cm and 6 mrad (1 sigma): intel's and infinite-corridor's chain edges are 0.5-2 cm /
# 2-10 mrad (their _chain_cov)
CHAIN = np.linalg.inv(np.diag([0.01, 0.01, 0.006]) ** 2)


def _chain(points: np.ndarray) -> tuple[PoseGraph, list[int]]:
    """Keyframes at `points` (x, y), heading along the path, chained by their true increments."""
    d = np.diff(points, axis=0)
    yaw = np.r_[np.arctan2(d[:, 1], d[:, 0]), math.atan2(d[-1, 1], d[-1, 0])]
    g = PoseGraph()
    edges = []
    for k, (p, th) in enumerate(zip(points, yaw)):
        g.add_node((p[0], p[1], th))
        if k:
            edges.append(g.add_edge(k - 1, k, relative(g.nodes[k - 1], g.nodes[k]), CHAIN))
    return g, edges


def _rectangle(w: float = 30.0, h: float = 20.0, step: float = 0.25) -> np.ndarray:
    """A loop round a w x h rectangle, back to its start (the last keyframe on the first)."""
    corners = np.array([(0, 0), (w, 0), (w, h), (0, h), (0, 0)], float)
    pts = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:]):
        n = int(round(np.hypot(*(b - a)) / step))
        pts += [a + (b - a) * (i / n) for i in range(1, n + 1)]
    return np.array(pts)


def verdict(g: PoseGraph, edges, window: float = CFG.loop_window_max_xy):
    reach = np.full(len(g.nodes), CFG.loop_radius)
    return unverified_revisits(g, reach, CFG.loop_min_gap, CFG.submap_keyframes, window,
                               CFG.loop_window_max_yaw, K2)


def test_long_loop_never_closed_is_unverified_and_closed_is_verified() -> None:
    """A 100 m loop back to its start with no closure: the end may be a revisit of the start, but relative to it
    its position sigma is beyond what the largest window holds: unverified, naming the start and the end; the
    same chain with one closure of the end onto the start: verified (the path through the closure is certain)."""
    pts = _rectangle()
    g, edges = _chain(pts)
    n = len(pts)
    v = verdict(g, edges)
    assert not v.verified and v.unverified_pairs > 0
    assert v.worst_sigma_xy > BOUND and v.worst_distance < CFG.loop_radius
    assert v.regions[0][0] == 0 and v.regions[-1][1] == n - 1  # the start and the end are the unverified parts
    assert "map unverified" in v.message() and f"{n - 1}" in v.message()
    tight = np.linalg.inv(np.diag([0.02, 0.02, 0.01]) ** 2)
    closure = g.add_edge(0, n - 1, relative(g.nodes[0], g.nodes[n - 1]), tight, robust=True)
    closed = verdict(g, edges + [closure])
    assert closed.verified and closed.pairs > 0 and closed.worst_sigma_xy < BOUND
    assert "map verified" in closed.message()


def test_chain_that_cannot_come_back_is_not_blamed_for_its_uncertainty() -> None:
    """The same 400 edges on a straight line: the far end is as uncertain relative to the start (metres, across the
    line), but no keyframe may be another's revisit, so nothing is unverified; the loop search off (a window of
    0), the loop's nearby pairs stay unverified even where they are certain to centimetres."""
    g, edges = _chain(np.c_[np.arange(401) * 0.25, np.zeros(401)])
    v = verdict(g, edges)
    far = g.relative_covariances(np.array([0, 400]))[0, 1]
    assert math.sqrt(np.linalg.eigvalsh(far[:2, :2]).max()) > BOUND  # as uncertain as the loop, across the line
    assert v.verified and v.pairs == 0 and v.worst_pair is None
    small = _rectangle(4.0, 4.0)  # 16 m round: the return is within a few cm
    g2, e2 = _chain(small)
    assert verdict(g2, e2).verified
    off = verdict(g2, e2, window=0.0)
    assert not off.verified and off.worst_sigma_xy < 0.5


def test_relative_covariance_is_the_path_covariance_on_a_chain_and_tighter_with_a_second_path() -> None:
    """On a chain of single edges the marginal's covariance of one keyframe given another is the path's (the
    Dijkstra projection the loop search uses, itself equal to the chain's propagation); a closure adds a second
    path, whose information the marginal adds and the single path ignores."""
    pts = _rectangle(6.0, 4.0)
    g, edges = _chain(pts)
    n = len(pts)
    sel = np.array([0, 13, 40, n - 1])
    rel = g.relative_covariances(sel)
    for i, a in enumerate(sel):
        path = g.path_covariances(int(a), np.array(edges))  # covariance of a given each node
        for j, b in enumerate(sel):
            np.testing.assert_allclose(rel[j, i], path[b], rtol=1e-6, atol=1e-12)
    closure = g.add_edge(0, n - 1, relative(g.nodes[0], g.nodes[n - 1]), CHAIN)
    closed = g.relative_covariances(sel)
    path = g.path_covariances(40, np.array(edges + [closure]))
    assert np.trace(closed[0, 2][:2, :2]) < 0.9 * np.trace(path[0][:2, :2])


def test_pair_the_search_never_reached_is_unverified_where_the_final_graph_is_loose() -> None:
    """The 100 m loop closed by one loose closure (0.5 m, 1 sigma) of its end onto its start: the keyframes either
    side of the closure's two submaps are then within the largest window of each other (verified as before), but
    beyond the first stage's fixed window. Where no loop attempt could search them (`reached` marks only the
    closure's own submaps) they are unverified and counted as unreached; where every attempt could, verified. The
    same loop closed tightly (2 cm) leaves them within the fixed window: the closure ties them, nothing is asked."""
    pts = _rectangle()
    n = len(pts)
    s = CFG.submap_keyframes
    subs = -(-n // s)
    only_closure = np.zeros((subs, subs), bool)
    only_closure[0, (n - 1) // s] = only_closure[(n - 1) // s, 0] = True
    fixed = (CFG.loop_window_xy, CFG.loop_window_yaw)

    def closed_by(sigma: float) -> PoseGraph:
        g, _ = _chain(pts)
        g.add_edge(0, n - 1, relative(g.nodes[0], g.nodes[n - 1]), np.linalg.inv(np.diag([sigma, sigma, 0.01]) ** 2))
        return g

    def check(g: PoseGraph, reached):
        return unverified_revisits(g, np.full(n, CFG.loop_radius), CFG.loop_min_gap, s, CFG.loop_window_max_xy,
                                   CFG.loop_window_max_yaw, K2, reached, fixed)

    loose = closed_by(0.5)
    assert check(loose, None).verified  # within the largest window: main's verdict vouches
    v = check(loose, only_closure)
    assert not v.verified and v.unreached_pairs > 0 and v.unverified_pairs == v.unreached_pairs
    assert v.regions[0][0] <= s and v.regions[-1][1] >= n - 1 - 2 * s  # next to the closure's ends
    assert "no loop attempt was likely to find them" in v.message()
    assert check(loose, np.ones((subs, subs), bool)).verified
    tight = check(closed_by(0.02), only_closure)
    assert tight.verified and tight.unreached_pairs == 0


def test_slam_records_the_submaps_each_attempt_could_search() -> None:
    """Slam._reachable_submaps: on a 100 m chain (the chain edges above), keyframe 400's uncertainty relative to the
    first keyframes leaves the largest window more likely to miss its true pose than to hold it
    (_window_probability under one half), relative to the last submaps not; _reached_pairs marks the submaps where
    it holds against the attempt's submap, both ways, and a closure's two submaps."""
    from assistloc_host.slam.mapper import Slam

    slam = Slam(SlamConfig(verify_reached=True))
    g, edges = _chain(np.c_[np.arange(401) * 0.25, np.zeros(401)])
    slam.graph, slam._chain_edges = g, edges
    subs = slam._reachable_submaps(400)
    far = g.path_covariances(400, np.array(edges))
    s = CFG.submap_keyframes
    for k in range(0, 400, s):
        assert (k // s in subs) == (slam._window_probability(far[k]) >= 0.5)
    assert 0 not in subs and 39 in subs
    slam._reached.append((400, subs))
    slam._loop_edges.append(g.add_edge(5, 120, relative(g.nodes[5], g.nodes[120]), CHAIN))
    reached = slam._reached_pairs()
    assert reached.shape == (41, 41) and (reached == reached.T).all()
    assert reached[0, 12] and reached[12, 0]  # the closure 5 -> 120
    assert all(reached[k, 40] == (k in subs) for k in range(40))
