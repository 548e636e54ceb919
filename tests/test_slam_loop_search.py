"""Loop-closure search sized by the graph's uncertainty: path covariances through the graph, the branch-and-bound
correlative search, and place recognition after a long loop (found beyond the fixed window; an aliased corridor still
rejected)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.loop_search import branch_and_bound_search
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig
from assistloc_host.slam.matcher import correlative_search

from test_slam_core import ROOM, mapped_room, ring_scan


def _chain_slam(cfg: SlamConfig, est: list[np.ndarray], scans: list[np.ndarray], edge_cov: np.ndarray) -> Slam:
    """A Slam whose keyframes are `scans` (robot frame) at the estimated poses `est`, chained by their estimated
    increments with covariance edge_cov (each chain edge's, in its node j's frame); the robot at the last one."""
    slam = Slam(cfg)
    for k, (pose, pts) in enumerate(zip(est, scans)):
        kf = Keyframe(float(k), pts.astype(np.float32), np.zeros(2), 0.0)
        kf.mapped = slam.mapped_hits(kf)
        slam.keyframes.append(kf)
        slam.graph.add_node(pose)
        if k:
            slam._chain_cov.append(edge_cov.copy())
            slam._chain_edges.append(slam.graph.add_edge(k - 1, k, relative(est[k - 1], pose),
                                                         np.linalg.inv(edge_cov)))
    slam.pose = np.array(est[-1], float)
    return slam


def test_path_covariance_is_the_chains_and_shrinks_through_a_closure() -> None:
    """Without closures the path covariance of the last keyframe given the first is the chain's first-order
    propagation (Slam._chain_covariance); a tight closure from keyframe 2 to 38 makes the path through it the least
    uncertain: the covariance is then that of keyframes 0..2, the closure and 38..39, far below the chain's."""
    rng = np.random.default_rng(1)
    est = [np.array([0.25 * k, 0.1 * math.sin(k / 5), 0.03 * k]) for k in range(40)]
    cov = np.diag([1e-4, 4e-4, 1e-5])
    slam = _chain_slam(SlamConfig(), est, [rng.normal(size=(5, 2))] * 40, cov)
    paths = slam.graph.path_covariances(39, slam._chain_edges)
    np.testing.assert_allclose(paths[0], slam._chain_covariance(0, 39), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(paths[39], 0.0)
    tight = np.diag([1e-6, 1e-6, 1e-8])
    e = slam.add_loop_edge(2, 38, relative(est[2], est[38]), np.linalg.inv(tight))
    closed = slam.graph.path_covariances(39, slam._chain_edges + [e])
    assert np.trace(closed[0][:2, :2]) < 0.2 * np.trace(paths[0][:2, :2])
    # the path 0 -> 1 -> 2 -> 38 -> 39 term by term: each edge's covariance at node j's yaw, its yaw levered to 39
    expected = np.zeros((3, 3))
    for (i, j, c) in ((0, 1, cov), (1, 2, cov), (2, 38, tight), (38, 39, cov)):
        th, lever = est[j][2], est[39][:2] - est[j][:2]
        jac = np.array([[math.cos(th), -math.sin(th), -lever[1]], [math.sin(th), math.cos(th), lever[0]],
                        [0.0, 0.0, 1.0]])
        expected += jac @ c @ jac.T
    np.testing.assert_allclose(closed[0], expected, rtol=1e-6, atol=1e-14)


@pytest.mark.parametrize("half_xy, half_yaw", [(1.5, 0.2), (3.0, 0.4), (5.0, 0.5)])
def test_branch_and_bound_finds_the_exhaustive_searchs_best_and_its_aliasing_verdict(half_xy, half_yaw) -> None:
    """Branch and bound returns the exhaustive search's best pose and score, and whether a pose farther than the
    exclusion radius scores within the margin of it, on a distinct room and on a bare corridor (aliased)."""
    room = mapped_room().likelihood_fields(3)[-1]
    corridor_world = World(boxes=[Box(0.0, 1.0, 30.0, 0.1), Box(0.0, -1.0, 30.0, 0.1)])
    g = OccupancyGrid(0.05, size_m=4.0)
    for x in np.arange(-6.0, 6.5, 1.0):
        pts = ring_scan(corridor_world, (x, 0.0, 0.0), seed=int(x * 10) % 97)
        g.integrate(np.array([x, 0.0]), pts + [x, 0.0])
    corridor = g.likelihood_fields(3)[-1]
    rng = np.random.default_rng(3)
    for field, world in ((room, ROOM), (corridor, corridor_world)):
        for trial in range(4):
            truth = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2)])
            pts = ring_scan(world, truth, seed=trial + 11)[::2]
            guess = truth + rng.normal(0.0, [half_xy / 3, half_xy / 3, half_yaw / 3])
            pose, best, runner = correlative_search(field, pts, guess, half_xy, half_yaw)
            pose_b, best_b, runner_b = branch_and_bound_search(field, pts, guess, half_xy, half_yaw, 0.3, 0.03)
            assert best_b == pytest.approx(best, abs=1e-9)
            np.testing.assert_allclose(pose_b, pose, atol=1e-9)
            assert (best_b - runner_b < 0.03) == (best - runner < 0.03)
            if best - runner < 0.03:
                assert runner_b == pytest.approx(runner, abs=1e-9)
    # a window off the map: every pose scores 0, and the place is not recognised
    pts = ring_scan(ROOM, (0.0, 0.0, 0.0), seed=5)
    _, best_b, runner_b = branch_and_bound_search(room, pts, np.array([40.0, 0.0, 0.0]), half_xy, half_yaw)
    assert best_b == 0.0 and best_b - runner_b < 0.03


# A hall with distinct furniture around the start (so the place is recognisable), walls far enough that a pose 3.5 m
# off still sees into it.
HALL = World(boxes=[Box(0.0, 6.0, 16.2, 0.2), Box(0.0, -6.0, 16.2, 0.2), Box(8.0, 0.0, 0.2, 12.2),
                    Box(-8.0, 0.0, 0.2, 12.2), Box(1.5, 1.0, 1.0, 0.4), Box(1.2, 0.6, 0.4, 0.8, 0.3),
                    Box(-1.8, -1.2, 0.3, 0.3, 0.4), Box(-4.0, 3.0, 1.2, 0.6, 0.7), Box(4.5, -3.5, 0.5, 1.5, 0.2),
                    Box(-5.5, -3.0, 0.8, 0.8, 0.5), Box(5.0, 3.8, 1.5, 0.3, -0.4)])


def _long_loop(world: World, start: list[np.ndarray], here: np.ndarray, offset, cfg: SlamConfig,
               edge_cov: np.ndarray, max_range: float = 12.0) -> Slam:
    """Submap 0 = keyframes at the poses `start` (true), then 41 keyframes round a loop of 6 m radius (80 m of
    chain, their scans beside the point), then the current keyframe at true pose `here`, estimated `offset` away:
    the drift of the loop, which the chain's covariance edge_cov per edge allows."""
    loop = [np.array([6.0 * math.sin(a), 6.0 - 6.0 * math.cos(a), a]) + [0.0, 20.0, 0.0]
            for a in np.linspace(0.3, 2 * math.pi - 0.3, 41)]
    est = [*start, *loop, here + np.asarray(offset)]
    scans = [ring_scan(world, p, max_range=max_range, seed=k) for k, p in enumerate(start)]
    scans += [scans[0]] * len(loop) + [ring_scan(world, here, max_range=max_range, seed=99)]
    return _chain_slam(cfg, est, scans, edge_cov)


START = [np.array([0.3 * k - 1.5, 0.1 * math.sin(k), 0.05 * k]) for k in range(10)]
LOOSE = np.diag([0.03 ** 2, 0.03 ** 2, 0.02 ** 2])  # a chain that drifts 1-2 m round 80 m
# looser than the fixed window, not than the largest: the gate's reach after the loop is 5.0 m (1.2 m sigma along x)
DRIFTING = 0.12 * LOOSE


def _windows(slam: Slam) -> list[tuple[float, float]]:
    """Record the windows (xy, yaw) slam's place recognition searches, in order."""
    seen = []
    match = slam._match_submap

    def spy(sub, anchor, pts, window, window_yaw):
        seen.append((window, window_yaw))
        return match(sub, anchor, pts, window, window_yaw)

    slam._match_submap = spy
    return seen


def test_long_loop_closes_beyond_the_fixed_window() -> None:
    """Back at the start after a long loop, the estimate is 3.6 m off (along the chain's least certain direction):
    beyond the fixed 1.5 m window, within what the chain's uncertainty allows. The fixed search finds nothing; the
    second stage's window, sized by the path covariance, finds the place and the closure puts the robot where it
    is; with the window capped at the fixed one no closure is found."""
    here = np.array([0.4, -0.3, 0.1])
    offset = [-3.6, -0.05, -0.13]
    cfg = SlamConfig()
    slam = _long_loop(HALL, START, here, offset, cfg, DRIFTING)
    cur = len(slam.graph.nodes) - 1
    assert cur % cfg.loop_every == 0
    subs, _, _, windows = slam._wide_loop_candidates(cur, np.array(slam.graph.nodes), slam.pose, cfg.loop_radius,
                                                     False)
    assert list(subs) == [0] and windows[0][0] > math.hypot(*offset[:2]) > cfg.loop_window_xy + 2.0
    seen = _windows(slam)
    assert slam._try_loop_closure() and slam.loop_closures == 1 and slam.loop_closures_wide == 1
    assert seen[-1] == tuple(windows[0]) and all(w == (cfg.loop_window_xy, cfg.loop_window_yaw) for w in seen[:-1])
    i, j, z, _ = slam.graph.edges[slam._loop_edges[0]]
    implied = compose(START[i], z)
    assert j == cur and math.hypot(*(implied[:2] - here[:2])) < 0.1 and abs(implied[2] - here[2]) < 0.02
    fixed = dataclasses.replace(cfg, loop_window_max_xy=cfg.loop_window_xy, loop_window_max_yaw=cfg.loop_window_yaw)
    capped = _long_loop(HALL, START, here, offset, fixed, DRIFTING)
    assert not capped._try_loop_closure() and capped.loop_closures == 0


def test_a_closure_the_fixed_search_finds_is_todays() -> None:
    """Where the fixed search finds a verified closure the second stage is not tried, however loose the chain: the
    windows searched are the fixed one only (the chain's uncertainty exceeds the largest window, but that window
    still likely holds the true pose, so the match need not stand out there: Slam._vouched), and the closure's edge
    is the fixed search's own."""
    here = np.array([0.4, -0.3, 0.1])
    offset = [0.6, -0.3, 0.05]
    cfg = SlamConfig()
    slam = _long_loop(HALL, START, here, offset, cfg, LOOSE)
    cur = len(slam.graph.nodes) - 1
    assert slam._loop_window(slam._path_covariances(cur)[0], False)[0] > 2 * cfg.loop_window_xy  # loose
    seen = _windows(slam)
    assert slam._try_loop_closure() and slam.loop_closures == 1 and slam.loop_closures_wide == 0
    assert seen and all(w == (cfg.loop_window_xy, cfg.loop_window_yaw) for w in seen)
    capped = _long_loop(HALL, START, here, offset, cfg, LOOSE)
    capped._vouched = lambda cur, pts, nodes, found: (found, [])  # the fixed search alone
    capped._wide_loop_candidates = None  # never called: the fixed search found the closure
    assert capped._try_loop_closure()
    assert [(i, j) for i, j, _, _ in slam.graph.edges] == [(i, j) for i, j, _, _ in capped.graph.edges]
    np.testing.assert_array_equal(slam.graph.edges[-1][2], capped.graph.edges[-1][2])
    np.testing.assert_array_equal(slam.graph.edges[-1][3], capped.graph.edges[-1][3])


def test_second_stage_leaves_a_correction_within_the_fixed_window_to_the_first() -> None:
    """A match the second stage's large window finds with a correction inside the fixed window is not its closure
    (the first stage's candidates and search decide there): the same submap and match searched as the first stage
    does is verified."""
    here = np.array([0.4, -0.3, 0.1])
    cfg = SlamConfig()
    slam = _long_loop(HALL, START, here, [0.6, -0.3, 0.05], cfg, LOOSE)
    cur = len(slam.graph.nodes) - 1
    pts = slam._match_points(slam.keyframes[cur].points.astype(float))
    nodes = np.array(slam.graph.nodes)
    anchor, cov = nodes[0], slam._path_covariances(cur)[0]
    window = slam._loop_window(cov, False)
    assert window[0] > cfg.loop_window_xy
    first = slam._verified_closures(cur, pts, [(0, anchor, cfg.loop_window_xy, cfg.loop_window_yaw, None)])
    assert len(first) == 1 and math.hypot(*(first[0][3][:2] - here[:2])) < 0.1
    assert slam._verified_closures(cur, pts, [(0, anchor, *window, cov)]) == []
    assert slam.loop_rejected == slam.loop_rejected_wide == 0


def test_certain_chain_has_no_second_stage() -> None:
    """Where the chain is certain the search is today's only: the fixed search's candidates are the centres within
    the radius, and the second stage has none (its window would be the fixed one), the start's centre 7 m off
    included; a loose chain makes that one a second-stage candidate."""
    cfg = SlamConfig()
    tight = np.diag([0.002 ** 2, 0.002 ** 2, 0.0002 ** 2])
    slam = _long_loop(HALL, START, np.array([0.4, -0.3, 0.1]), [0.0, 0.0, 0.0], cfg, tight)
    cur = len(slam.graph.nodes) - 1
    nodes = np.array(slam.graph.nodes)
    assert list(slam._loop_candidates(cur, nodes, slam.pose, cfg.loop_radius)[0]) == [0]
    assert not len(slam._wide_loop_candidates(cur, nodes, slam.pose, cfg.loop_radius, False)[0])
    far = _long_loop(HALL, START, np.array([7.0, 0.0, 0.1]), [0.0, 0.0, 0.0], cfg, tight)
    nodes = np.array(far.graph.nodes)
    assert not len(far._loop_candidates(cur, nodes, far.pose, cfg.loop_radius)[0])
    assert not len(far._wide_loop_candidates(cur, nodes, far.pose, cfg.loop_radius, False)[0])
    loose = _long_loop(HALL, START, np.array([7.0, 0.0, 0.1]), [0.0, 0.0, 0.0], cfg, DRIFTING)
    nodes = np.array(loose.graph.nodes)
    assert not len(loose._loop_candidates(cur, nodes, loose.pose, cfg.loop_radius)[0])
    assert list(loose._wide_loop_candidates(cur, nodes, loose.pose, cfg.loop_radius, False)[0]) == [0]


def test_no_second_stage_where_the_largest_window_cannot_hold_the_uncertainty() -> None:
    """A chain so loose that the gate's reach exceeds the largest window: the window could not hold the true pose,
    so there is no second stage (the long loop of test_long_loop_closes_beyond_the_fixed_window stays open)."""
    cfg = SlamConfig()
    slam = _long_loop(HALL, START, np.array([0.4, -0.3, 0.1]), [-3.6, -0.05, -0.13], cfg, LOOSE)
    cur = len(slam.graph.nodes) - 1
    nodes = np.array(slam.graph.nodes)
    assert not slam._window_covers(slam._path_covariances(cur)[0])
    assert not len(slam._wide_loop_candidates(cur, nodes, slam.pose, cfg.loop_radius, False)[0])
    assert not slam._try_loop_closure() and slam.loop_closures == 0


# A corridor with a door recess every 3.5 m: each door looks like the next (the aliasing of the original
# bug, a closure 3.5 m wrong along a corridor).
DOORS = World(boxes=[Box(0.0, 1.5, 40.0, 0.1), Box(0.0, -1.5, 40.0, 0.1)]
              + [Box(x, 1.5, 0.6, 0.8) for x in np.arange(-17.5, 18.0, 3.5)]
              + [Box(x + 1.2, -1.5, 0.4, 0.6, 0.5) for x in np.arange(-17.5, 18.0, 3.5)])


def test_aliased_corridor_is_rejected_by_the_second_stage() -> None:
    """Back in the door corridor with the estimate one door period (3.5 m) off lengthwise: the window the chain's
    uncertainty asks for holds several door patterns alike, and the second stage's aliasing test rejects them
    all. (The fixed 1.5 m window holds one, the wrong one, and the fixed search closes one door off, as it did
    before the second stage: a limit of the fixed search the second stage neither adds nor removes.)"""
    start = [np.array([0.8 * k - 1.0, 0.05 * math.sin(k), 0.0]) for k in range(10)]
    here = np.array([1.5, 0.1, 0.0])
    offset = [3.5, 0.0, 0.0]
    cfg = SlamConfig()
    slam = _long_loop(DOORS, start, here, offset, cfg, DRIFTING, 4.0)
    cur = len(slam.graph.nodes) - 1
    pts = slam._match_points(slam.keyframes[cur].points.astype(float))
    subs, anchors, covs, windows = slam._wide_loop_candidates(cur, np.array(slam.graph.nodes), slam.pose,
                                                              cfg.loop_radius, False)
    assert list(subs) == [0] and windows[0][0] > 3.5
    assert slam._verified_closures(cur, pts, [(subs[0], anchors[0], *windows[0], covs[0])]) == []
    assert slam._verified_closures(cur, pts, [(subs[0], anchors[0], cfg.loop_window_xy, cfg.loop_window_yaw,
                                               None)])  # the fixed window: a closure one door off
    assert slam._try_loop_closure() and slam.loop_closures_wide == 0
    i, _, z, _ = slam.graph.edges[slam._loop_edges[0]]
    assert abs(compose(start[i], z)[0] - here[0]) > 3.0


def _nodes(*submaps: list[tuple[float, float]], filler: int = 45) -> np.ndarray:
    """Node poses: each submap's keyframe positions (submap_keyframes of them, yaw 0), then `filler` nodes 100 m
    away (the keyframes since, beyond loop_min_gap)."""
    xy = [p for s in submaps for p in s] + [(100.0, 100.0 + k) for k in range(filler)]
    return np.array([(x, y, 0.0) for x, y in xy])


def test_first_stage_by_a_keyframe_within_reach_takes_a_long_submap_whose_centre_is_beyond_it() -> None:
    """A straight submap 9 m long (keyframes at x = 0..9 m), the robot 1.5 m before its first keyframe: its centre
    is 6 m off, beyond the 4 m radius, so the centre's rule never tries it; by a keyframe within reach (1.5 m off)
    it is the candidate, anchored at its first keyframe. Nothing within reach stays nothing, and off is the
    centre's."""
    cfg = SlamConfig()
    line = [(float(x), 0.0) for x in range(10)]
    nodes = _nodes(line)
    cur, pose = len(nodes) - 1, np.array([-1.5, 0.0, 0.0])
    off = Slam(cfg)._loop_candidates(cur, nodes, pose, cfg.loop_radius)
    assert len(off[0]) == 0
    on = Slam(dataclasses.replace(cfg, loop_candidate_nearest=True))
    subs, anchors = on._loop_candidates(cur, nodes, pose, cfg.loop_radius)
    assert list(subs) == [0] and np.allclose(anchors[0], nodes[0])
    assert len(on._loop_candidates(cur, nodes, np.array([-4.5, 0.0, 0.0]), cfg.loop_radius)[0]) == 0


def test_first_stage_by_a_keyframe_within_reach_ranks_by_centre_and_keeps_two() -> None:
    """Three submaps: a ring of keyframes 5 m around the robot (its centre on the robot, no keyframe within the 4 m
    radius), a compact one 3 m off, and a long one whose centre is 6 m off but whose first keyframe is 1.5 m off.
    The centre's rule takes the ring and the compact one; by a keyframe within reach the ring is out and the long
    one in, still ranked by centre (compact first), at most two: a near fourth keeps out the long one."""
    cfg = SlamConfig()
    ring = [(5.0 * math.cos(a), 5.0 * math.sin(a)) for a in np.linspace(0.0, 2 * math.pi, 10, endpoint=False)]
    compact = [(3.0 + 0.1 * (k - 4.5), 0.0) for k in range(10)]  # x 2.55..3.45, centre 3.0
    long = [(0.0, -1.5 - 1.0 * k) for k in range(10)]  # y -1.5..-10.5, centre -6.0
    pose = np.zeros(3)
    on = Slam(dataclasses.replace(cfg, loop_candidate_nearest=True))
    nodes = _nodes(ring, compact, long)
    cur = len(nodes) - 1
    assert list(Slam(cfg)._loop_candidates(cur, nodes, pose, cfg.loop_radius)[0]) == [0, 1]
    assert list(on._loop_candidates(cur, nodes, pose, cfg.loop_radius)[0]) == [1, 2]
    near = [(-1.0, 0.01 * k) for k in range(10)]
    nodes = _nodes(ring, compact, long, near)
    cur = len(nodes) - 1
    assert list(on._loop_candidates(cur, nodes, pose, cfg.loop_radius)[0]) == [3, 1]
