"""Global place recognition, the third loop-search stage: the descriptor's heading, a long loop whose revisit lies
beyond the second stage's reach closed, a corridor of repeated doors not closed wrong, and a run the stage adds
nothing to equal to the two-stage run; a first-stage match where the uncertainty exceeds every local window kept only
where it stands out in the largest window and that window likely holds the true pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.geometry import compose, relative, wrap
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig
from assistloc_host.slam.pose_graph import edge_covariance
from assistloc_host.slam.place_recognition import align, polar_descriptor, windows_cover

from test_slam_core import ring_scan
from test_slam_loop_search import DOORS, DRIFTING, HALL, LOOSE, START, _long_loop


def test_descriptor_alignment_gives_the_relative_heading() -> None:
    """A scan seen from a heading turned by dyaw aligns with the first at dyaw (to a sector), and a scan of another
    place aligns worse than the same place's."""
    here = np.array([0.5, -0.5, 0.2])
    ref = polar_descriptor(ring_scan(HALL, here, seed=1), 20, 60, 20.0)
    for dyaw in (0.0, 0.6, -1.3, 2.9):
        turned = polar_descriptor(ring_scan(HALL, here + [0.0, 0.0, dyaw], seed=2), 20, 60, 20.0)
        other = polar_descriptor(ring_scan(HALL, np.array([-5.0, 3.5, dyaw]), seed=3), 20, 60, 20.0)
        sim, shift = align(turned, np.stack([ref, other]))
        assert abs(wrap(shift[0] * 2 * math.pi / 60 - dyaw)) <= 2 * math.pi / 60
        assert sim[0] > sim[1] + 0.1


def test_windows_cover_is_the_second_stages_test() -> None:
    """The closed-form test equals Slam._window_covers on covariances either side of the largest window."""
    slam = Slam()
    rng = np.random.default_rng(4)
    covs = []
    for _ in range(200):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.05, 2.0)
        covs.append(a @ a.T)
    covs.append(np.full((3, 3), np.inf))
    covs = np.array(covs)
    cfg = slam.config
    got = windows_cover(covs, cfg.matcher.gate_chi2, cfg.loop_window_max_xy, cfg.loop_window_max_yaw)
    assert list(got) == [slam._window_covers(c) for c in covs]
    assert got.any() and not got.all()


VERY_LOOSE = np.diag([0.05 ** 2, 0.05 ** 2, 0.03 ** 2])  # round 41 keyframes: a yaw sigma of 0.19 rad, metres of drift


def _revisit(world, path: list[np.ndarray], again: list[np.ndarray], off, cfg: SlamConfig,
             max_range: float = 12.0) -> tuple[Slam, list[np.ndarray]]:
    """Keyframes along `path` (true poses in world), 41 round a loop of 6 m radius 20 m away (nothing in reach),
    then the keyframes of `again` (true poses) one by one, estimated through the rigid drift `off` (a map-frame
    transform the loop's chain, VERY_LOOSE per edge, allows), each followed by a loop-closure attempt. Returns the
    Slam and the estimated poses (all keyframes)."""
    loop = [np.array([6.0 * math.sin(a), 6.0 - 6.0 * math.cos(a), a]) + [0.0, 20.0, 0.0]
            for a in np.linspace(0.3, 2 * math.pi - 0.3, 41)]
    est = [*path, *loop]
    scans = [ring_scan(world, p, max_range=max_range, seed=k) for k, p in enumerate(path)]
    scans += [np.zeros((0, 2))] * len(loop)
    slam = Slam(cfg)

    def add(pose, pts) -> None:
        k = len(slam.keyframes)
        kf = Keyframe(float(k), pts.astype(np.float32), np.zeros(2), 0.0)
        kf.mapped = slam.mapped_hits(kf)
        slam.keyframes.append(kf)
        slam.graph.add_node(pose)
        if k:
            prev = slam.graph.nodes[k - 1]
            slam._chain_cov.append(VERY_LOOSE.copy())
            slam._chain_edges.append(slam.graph.add_edge(k - 1, k, relative(prev, pose), np.linalg.inv(VERY_LOOSE)))
        slam.pose = np.array(pose, float)

    for pose, pts in zip(est, scans):
        add(pose, pts)
    for r, true in enumerate(again):
        pose = compose(np.asarray(off, float), true)
        est.append(pose)
        add(pose, ring_scan(world, true, max_range=max_range, seed=100 + r))
        slam._try_loop_closure()
    return slam, est


def _closure_errors(slam: Slam, truth: list[np.ndarray]) -> list[tuple[float, float]]:
    """Each loop edge's error (m, rad) against the true relative pose of its keyframes."""
    out = []
    for e in slam._loop_edges:
        i, j, z, _ = slam.graph.edges[e]
        t = relative(truth[i], truth[j])
        out.append((math.hypot(*(z[:2] - t[:2])), abs(wrap(z[2] - t[2]))))
    return out


HALL_PATH = [np.array([0.4 * k - 6.0, -1.0 + 0.3 * math.sin(k / 5), 0.015 * k]) for k in range(30)]
HALL_AGAIN = [p + [0.1, 0.15, 0.4] for p in HALL_PATH]  # turned 0.4 rad from the first pass
DRIFT = [11.0, 2.8, 0.5]  # 0.5 rad about the loop (0, 23): 11-12 m and 29 degrees, beyond any local window


def test_long_loop_beyond_the_second_stages_reach_is_closed() -> None:
    """Back along the start's path after a long loop, the estimate 11-12 m and 29 deg off and the chain's uncertainty
    beyond the second stage's largest window: neither local stage finds the place; the third recognises it twice
    (two keyframes, two submaps) and closes it, every edge within 0.1 m and 0.02 rad of the truth. Without the third
    stage no closure is found."""
    cfg = SlamConfig()
    slam, _ = _revisit(HALL, HALL_PATH, HALL_AGAIN, DRIFT, cfg)
    truth = [*HALL_PATH, *([None] * 41), *HALL_AGAIN]
    assert slam.place.closures >= 1 and slam.loop_closures >= 1
    assert slam.loop_closures_wide == 0  # the third stage's closures are not counted as the second's
    assert len({slam.graph.edges[e][1] for e in slam._loop_edges}) >= 2  # two keyframes recognised
    assert all(dxy < 0.1 and dyaw < 0.02 for dxy, dyaw in _closure_errors(slam, truth))
    two = dataclasses.replace(cfg, place=dataclasses.replace(cfg.place, enabled=False))
    slam2, _ = _revisit(HALL, HALL_PATH, HALL_AGAIN, DRIFT, two)
    assert slam2.loop_closures == 0 and not slam2._loop_edges


DOOR_PATH = [np.array([0.8 * k - 16.0, 0.05 * math.sin(k), 0.0]) for k in range(40)]
DOOR_AGAIN = [p + [0.2, 0.1, 0.0] for p in DOOR_PATH]
DOOR_DRIFT = [14.8, 5.4, 0.7]  # 0.7 rad about the loop (0, 23): 15.8 m and 40 degrees


def test_repeated_doors_give_no_wrong_global_closure() -> None:
    """The corridor of doors every 3.5 m revisited with the estimate 16 m and 40 deg off: every door looks like the
    next, the descriptors retrieve places one or two doors off, and the full match in a window that holds the doors
    alike rejects them all: no closure at all, so none wrong. With the window at 3 m (less than a door period) places
    two doors off are verified in two submaps, agree, and close the loop 7 m wrong."""
    cfg = SlamConfig()
    truth = [*DOOR_PATH, *([None] * 41), *DOOR_AGAIN]
    slam, _ = _revisit(DOORS, DOOR_PATH, DOOR_AGAIN, DOOR_DRIFT, cfg)
    assert slam.place.candidates >= 6
    assert slam.loop_closures == 0 and not _closure_errors(slam, truth)
    narrow = dataclasses.replace(cfg, place=dataclasses.replace(cfg.place, window_xy=3.0))
    slam3, _ = _revisit(DOORS, DOOR_PATH, DOOR_AGAIN, DOOR_DRIFT, narrow)
    assert slam3.place.closures and max(dxy for dxy, _ in _closure_errors(slam3, truth)) > 3.0


def test_a_third_stage_that_finds_nothing_is_the_two_stage_run() -> None:
    """Where the third stage runs and accepts nothing (the door corridor), the graph is the two-stage run's edge
    for edge; on a certain chain it does not run at all (no submap's uncertainty exceeds the second stage's)."""
    cfg = SlamConfig()
    two = dataclasses.replace(cfg, place=dataclasses.replace(cfg.place, enabled=False))
    runs = [_revisit(DOORS, DOOR_PATH, DOOR_AGAIN, DOOR_DRIFT, c)[0] for c in (cfg, two)]
    assert runs[0].place.candidates > 0 and runs[1].place.candidates == 0
    for a, b in zip(runs[0].graph.edges, runs[1].graph.edges):
        assert a[:2] == b[:2]
        np.testing.assert_array_equal(a[2], b[2])
    assert len(runs[0].graph.edges) == len(runs[1].graph.edges)
    assert runs[0].loop_closures == runs[1].loop_closures == 0
    slam = Slam(cfg)
    pose = np.zeros(3)
    for k in range(70):  # a straight, certain chain past the start: nothing beyond the second stage
        kf = Keyframe(float(k), ring_scan(HALL, pose, seed=k).astype(np.float32), np.zeros(2), 0.0)
        kf.mapped = slam.mapped_hits(kf)
        slam.keyframes.append(kf)
        slam.graph.add_node(pose.copy())
        if k:
            tight = np.diag([1e-6, 1e-6, 1e-8])
            slam._chain_cov.append(tight)
            slam._chain_edges.append(slam.graph.add_edge(k - 1, k, relative(slam.graph.nodes[k - 1], pose),
                                                         np.linalg.inv(tight)))
        slam.pose = pose.copy()
        slam._try_loop_closure()
        pose = pose + [0.0, 0.0, 0.09]
    assert slam.place._attempts == 0 and not slam.place._descs



def test_fixed_window_match_where_the_largest_window_likely_misses_the_truth_must_stand_out_in_it() -> None:
    """Back in the door corridor with the estimate one door period (3.5 m) off lengthwise and the chain so loose
    that even the largest local window holds the true pose with probability under one half: the fixed window holds
    one door pattern, the wrong one, and verifies it (its aliasing test sees only its window), yet no closure is
    kept: in the largest window the doors alike fail the stricter margin, and the match is dropped. Where that
    window likely holds the truth the fixed search's closure one door off is kept, as before (a limit of the first
    stage, tests/test_slam_loop_search.py): with the chain's reach within the largest window (DRIFTING), and with
    it beyond but the probability above one half (LOOSE, 0.64)."""
    start = [np.array([0.8 * k - 1.0, 0.05 * math.sin(k), 0.0]) for k in range(10)]
    here, offset = np.array([1.5, 0.1, 0.0]), [3.5, 0.0, 0.0]
    cfg = SlamConfig()
    slam = _long_loop(DOORS, start, here, offset, cfg, 3.0 * LOOSE, 4.0)
    cur = len(slam.graph.nodes) - 1
    pts = slam._match_points(slam.keyframes[cur].points.astype(float))
    assert slam._window_probability(slam._marginal_covariances(cur, [0])[0]) < 0.5
    one_off = slam._verified_closures(cur, pts, [(0, np.array(slam.graph.nodes[0]), cfg.loop_window_xy,
                                                  cfg.loop_window_yaw, None)])
    assert len(one_off) == 1 and abs(one_off[0][3][0] - here[0]) > 3.0  # verified, one door off
    assert not slam._try_loop_closure() and slam.loop_closures == 0 and not slam._loop_edges
    assert slam.loop_unvouched == 1 and slam.loop_rejected == 0 and slam.place.held == 0
    for chain in (DRIFTING, LOOSE):
        likely = _long_loop(DOORS, start, here, offset, cfg, chain, 4.0)
        assert likely._window_probability(likely._marginal_covariances(cur, [0])[0]) > 0.6
        assert likely._try_loop_closure() and likely.loop_closures == 1 and likely.loop_unvouched == 0


def test_fixed_window_match_beyond_every_local_window_likely_within_the_largest_is_kept() -> None:
    """A long loop's return to a distinct place, the estimate 0.7 m off (within the fixed window) and the chain's
    uncertainty beyond the largest local window, which still holds the true pose more likely than not: the fixed
    search's match is kept at once; the robot is put where it is."""
    here = np.array([0.4, -0.3, 0.1])
    cfg = SlamConfig()
    slam = _long_loop(HALL, START, here, [0.6, -0.3, 0.05], cfg, LOOSE)
    cur = len(slam.graph.nodes) - 1
    marginal = slam._marginal_covariances(cur, [0])[0]
    assert not slam._window_covers(marginal) and slam._window_probability(marginal) > 0.5
    assert slam._try_loop_closure() and slam.loop_closures == 1 and slam.loop_unvouched == 0
    i, j, z, _ = slam.graph.edges[slam._loop_edges[0]]
    implied = compose(START[i], z)
    assert j == cur and math.hypot(*(implied[:2] - here[:2])) < 0.1 and abs(implied[2] - here[2]) < 0.02


# A corridor with the same pattern of recesses at x = 0 and x = 10 m: within 5 m each is unique, 10 m apart alike.
TWINS = World(boxes=[Box(5.0, 1.5, 60.0, 0.1), Box(5.0, -1.5, 60.0, 0.1)]
              + [b for x in (0.0, 10.0) for b in (Box(x, 1.5, 0.6, 0.8), Box(x + 1.2, -1.5, 0.4, 0.6, 0.5),
                                                   Box(x - 1.4, 1.3, 0.3, 0.3, 0.3))])


def test_look_alike_unique_in_the_largest_window_is_not_closed_where_the_truth_is_likely_outside() -> None:
    """Back at the second pattern (x = 10 m) with the estimate 10 m off, at the first one, and the chain's
    uncertainty (6 m sigma lengthwise) such that the largest window around the estimate holds the true pose with
    probability 0.29: the look-alike verifies in the fixed window and stands out, at the same pose, in the largest
    window too (the truth is outside both), yet no closure is kept: the match is held for a second recognition in
    another submap, as the third stage's, and none comes. The same revisit with the chain at 3.4 m sigma
    (probability 0.66) is closed at the look-alike: the window's probability, not the pattern, decides (a limit)."""
    start = [np.array([0.3 * k - 1.5, 0.05 * math.sin(k), 0.0]) for k in range(10)]
    here = np.array([10.2, 0.1, 0.02])
    cfg = SlamConfig()
    slam = _long_loop(TWINS, start, here, [-10.0, 0.0, 0.0], cfg, 3.0 * LOOSE, 4.0)
    cur = len(slam.graph.nodes) - 1
    pts = slam._match_points(slam.keyframes[cur].points.astype(float))
    cov = slam._path_covariances(cur)[0]
    assert not slam._window_covers(cov) and slam._window_probability(cov) < 0.5
    anchor = np.array(slam.graph.nodes[0])
    fixed = slam._verified_closures(cur, pts, [(0, anchor, cfg.loop_window_xy, cfg.loop_window_yaw, None)])
    assert len(fixed) == 1 and abs(fixed[0][3][0] - here[0]) > 9.0  # the look-alike, 10 m wrong
    largest = slam._match_submap(0, anchor, pts, cfg.loop_window_max_xy, cfg.loop_window_max_yaw)
    assert largest is not None and math.hypot(*(compose(anchor, largest[0])[:2] - fixed[0][3][:2])) < 0.05
    assert not slam._try_loop_closure() and slam.loop_closures == 0 and not slam._loop_edges
    assert slam.place.held == 1 and slam.loop_unvouched == 0  # waits for a second recognition; none comes
    likely = _long_loop(TWINS, start, here, [-10.0, 0.0, 0.0], cfg, LOOSE, 4.0)
    assert likely._window_probability(likely._path_covariances(cur)[0]) > 0.5
    assert likely._try_loop_closure() and likely.loop_closures == 1


def _hall_return(edge_scale: float, ring_closed: bool) -> Slam:
    """Back at the hall's start, the estimate 0.7 m off (within the fixed window), after the 80 m ring of _long_loop
    with its chain at edge_scale x LOOSE; ring_closed: the ring's two ends (keyframes 10 and 50, 3.5 m apart) also
    joined by a closure as uncertain as 1.2 times the ring's own chain between them (a loop closed elsewhere in the
    graph: a second path round the ring, which the path covariance, one path, leaves out)."""
    slam = _long_loop(HALL, START, np.array([0.4, -0.3, 0.1]), [0.6, -0.3, 0.05], SlamConfig(), edge_scale * LOOSE)
    if ring_closed:
        a, b = 10, 50
        ring = edge_covariance(slam.graph.path_covariances(b, slam._chain_edges)[a], slam.graph.nodes[b][2])
        slam.add_loop_edge(a, b, relative(slam.graph.nodes[a], slam.graph.nodes[b]), np.linalg.inv(1.2 * ring))
    return slam


def test_right_return_the_marginal_covariance_puts_likely_within_the_largest_window_is_kept_at_once() -> None:
    """A long loop's return to a distinct place, the ring also closed on itself: by the path covariance (one path,
    round the ring; sigma 5.0 m) the largest window holds the true pose with probability 0.39 only, by the
    marginal of the whole graph (both paths round the ring; sigma 3.7 m) with 0.60: the fixed search's match is
    kept at once, and the robot put where it is. Judged by the path covariance instead, the same match is held for
    a second recognition (no closure); with the ring open the marginal is the path's, and it is held too."""
    here = np.array([0.4, -0.3, 0.1])
    slam = _hall_return(2.0, True)
    cur = len(slam.graph.nodes) - 1
    path = slam._path_covariances(cur)[0]
    marginal = slam._marginal_covariances(cur, [0])[0]
    assert slam._window_probability(path) < 0.45 and slam._window_probability(marginal) > 0.55
    assert np.all(np.linalg.eigvalsh(path - marginal) > -1e-9)  # the path's the looser
    closures = slam.loop_closures
    assert slam._try_loop_closure() and slam.loop_closures == closures + 1 and slam.place.held == 0
    i, j, z, _ = slam.graph.edges[slam._loop_edges[-1]]
    implied = compose(slam.graph.nodes[i], z)
    assert j == cur and math.hypot(*(implied[:2] - here[:2])) < 0.1 and abs(implied[2] - here[2]) < 0.02
    by_path = _hall_return(2.0, True)
    by_path._marginal_covariances = lambda cur, anchors: by_path._path_covariances(cur)[anchors]
    assert not by_path._try_loop_closure() and by_path.place.held == 1 and by_path.loop_unvouched == 0
    open_ring = _hall_return(2.0, False)
    assert open_ring._window_probability(open_ring._marginal_covariances(cur, [0])[0]) < 0.45
    assert not open_ring._try_loop_closure() and open_ring.place.held == 1


def test_descriptors_built_together_equal_each_built_alone() -> None:
    """PlaceRecognition.descriptors (all the keyframes' points in one array pass) equals, bit for bit, each
    keyframe's descriptor made on its own by the definition: its context keyframes' points carried into its frame
    one keyframe at a time, then binned; over keyframes at the log's start (fewer context keyframes), headings
    either side of +-pi and a repeated keyframe."""
    from types import SimpleNamespace

    from assistloc_host.slam.geometry import transform_points
    from assistloc_host.slam.place_recognition import PlaceRecognition, PlaceRecognitionConfig

    rng = np.random.default_rng(11)
    n = 60
    nodes = np.c_[rng.uniform(-6.0, 6.0, (n, 2)), rng.uniform(-math.pi, math.pi, n)]
    nodes[5, 2], nodes[6, 2] = math.pi - 1e-9, -math.pi + 1e-9
    slam = SimpleNamespace(keyframes=[SimpleNamespace(points=ring_scan(HALL, nodes[i], seed=i).astype(np.float32))
                                      for i in range(n)])
    cfg = PlaceRecognitionConfig()

    def alone(k: int) -> np.ndarray:
        parts = [transform_points(relative(nodes[k], nodes[i]), slam.keyframes[i].points[::2].astype(float))
                 for i in range(max(0, k - cfg.context_keyframes + 1), k + 1)]
        return polar_descriptor(np.concatenate(parts), cfg.rings, cfg.sectors, cfg.reach)

    place = PlaceRecognition(cfg)
    ks = [0, 3, 6, 6, 59, *range(20, 40)]
    got = place.descriptors(slam, ks, nodes)
    assert got.shape == (len(ks), cfg.rings, cfg.sectors) and got.dtype == np.float32
    for k, d in zip(ks, got):
        assert np.array_equal(d, alone(k)), k
    assert np.array_equal(place.descriptor(slam, 45, nodes), alone(45))
    assert got.sum() > 0 and not np.array_equal(got[0], got[4])
