"""A pass that came back sooner than the loop search looks (SlamConfig.verify_returns; slam/verification.py:
return_pairs, held_disagreement, disagreeing_passes): a corridor walked out and back within loop_min_gap keyframes
is never tried by the loop search, so a return that lost its heading leaves a wrong map that no closure disagrees
with (aces seed 11). The verdict re-matches the return's scans in the outbound pass's submaps at the end."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam import mapper
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.verification import CHI2_2_99, RETURN_OFFSET, disagreeing_passes, return_pairs
from test_slam_core import ring_scan
from test_slam_loop_search import DOORS, _chain_slam

# Out along the door corridor (1 m a keyframe, heading +x), turned round at its east end, back along it 0.3 m to the
# side: 43 keyframes, the return within loop_min_gap (40) of the outbound pass on the chain, 40 m of path after it.
OUT = [np.array([-9.5 + k, 0.0, 0.0]) for k in range(20)]
TURN = [np.array([10.5, 0.0, a]) for a in (math.pi / 3, 2 * math.pi / 3, math.pi)]
BACK = [np.array([10.0 - k, 0.3, math.pi]) for k in range(20)]
TRUTH = OUT + TURN + BACK
# A chain that is sure of itself: 1.5 mrad of yaw an edge (the return's yaw 0.4 degrees from the outbound's at 1
# sigma); and one twice as loose.
SURE = np.diag([0.01 ** 2, 0.01 ** 2, 0.0015 ** 2])
LOOSER = np.diag([0.01 ** 2, 0.01 ** 2, 0.003 ** 2])


def _disagreements(slam) -> list[tuple[int, int, float, float]]:
    """slam's verdict with the returns, recording each re-matched keyframe's (keyframe, anchor, chi2, offset)."""
    seen = []
    orig = mapper.disagreeing_passes
    mapper.disagreeing_passes = lambda units: (seen.extend(units), orig(units))[1]
    try:
        slam.verification()
    finally:
        mapper.disagreeing_passes = orig
    return seen


def _out_and_back(lost_yaw: float, cfg: SlamConfig | None = None, chain: np.ndarray = LOOSER):
    """The corridor's keyframes (scans at TRUTH), their estimate the truth but for the return, which is rotated by
    lost_yaw about the true pose of its keyframe 32 (x 1 m): a heading lost on the way back, the return's chain
    then as sure as the rest (chained by the estimate's own increments, no closure)."""
    pivot = TRUTH[32]
    est = [p if k < 23 else compose(compose(pivot, [0.0, 0.0, lost_yaw]), relative(pivot, p))
           for k, p in enumerate(TRUTH)]
    scans = [ring_scan(DOORS, p, seed=k) for k, p in enumerate(TRUTH)]
    slam = _chain_slam(cfg or dataclasses.replace(SlamConfig(), verify_returns=True), est, scans, chain)
    slam.graph.optimize()
    return slam


def test_a_return_that_lost_its_heading_is_flagged() -> None:
    """The return rotated by 6 degrees (5 sigma of the chain's yaw; a point 5 m ahead 0.6-1.5 m off): consistent,
    every pair's verdict verified, but the return's scans matched in the outbound submaps disagree across and in
    yaw at consecutive keyframes: unverified, naming the pass. The option off: main's verdict."""
    slam = _out_and_back(math.radians(6.0))
    assert slam.consistency()[0]
    v = slam.verification()
    assert v.unverified_pairs == 0 and not v.unvouched  # the verdict without the returns would vouch for it
    assert v.returns_tested >= 8 and len(v.returns_disagreeing) >= 1
    first, last, anchor, chi2 = v.returns_disagreeing[0]
    assert 23 <= first and last <= 42 and last - first >= 2 and anchor in (0, 10) and chi2 > CHI2_2_99
    assert not v.verified and "lost its heading" in v.message() and f"keyframes {first}-{last}" in v.message()
    assert v.as_dict()["returns_disagreeing"][0][:3] == [first, last, anchor]
    off = _out_and_back(math.radians(6.0), dataclasses.replace(SlamConfig(), verify_returns=False))
    assert off.verification().verified and off.verification().returns_tested == 0


def test_a_disagreement_below_a_wrong_maps_offset_is_not_flagged() -> None:
    """The return rotated by 3 degrees on the sure chain: every re-matched keyframe disagrees beyond both
    covariances (chi2 over the bound), but a point 5 m ahead is under 1.0 m off (0.3-0.8 m), which the truth label
    calls a right map (orebro seed 7: 0.4 m): verified."""
    slam = _out_and_back(math.radians(3.0), chain=SURE)
    units = _disagreements(slam)
    assert len(units) >= 8 and all(x > CHI2_2_99 and o < RETURN_OFFSET for _, _, x, o in units)
    assert slam.verification().verified and slam.verification().returns_disagreeing == []


def test_a_right_return_stays_verified() -> None:
    """The same corridor with the return where it is: the same keyframes re-matched, none disagreeing."""
    slam = _out_and_back(0.0)
    v = slam.verification()
    assert v.returns_tested >= 8 and v.returns_disagreeing == [] and v.verified
    assert "no pass disagreeing" in v.message()


def test_the_verdict_changes_no_state() -> None:
    """Only the verdict: the graph's nodes and edges, the keyframes and the submap caches are as before it."""
    assert_verdict_changes_no_state(_out_and_back(math.radians(6.0)))


def assert_verdict_changes_no_state(slam: Slam) -> None:
    """An unverified verdict leaves the graph's nodes and edges, the keyframes and the submap caches as they were."""
    nodes, edges = np.array(slam.graph.nodes), len(slam.graph.edges)
    cache, solved = dict(slam._submap_cache), dict(slam._solved_submaps)
    pts = [kf.points.copy() for kf in slam.keyframes]
    assert not slam.verification().verified
    np.testing.assert_array_equal(np.array(slam.graph.nodes), nodes)
    assert len(slam.graph.edges) == edges and slam._submap_cache == cache and slam._solved_submaps == solved
    assert all(np.array_equal(kf.points, p) for kf, p in zip(slam.keyframes, pts))


def test_return_pairs_are_the_returns_only() -> None:
    """A straight pass never comes back: nothing is tested. Out and back: the return's keyframes, each with the
    nearest outbound submap it may see, never one the loop search could try."""
    line = np.array([[float(k), 0.0, 0.0] for k in range(60)])
    assert return_pairs(line, np.full(60, 4.0), 10, 40, 8.0) == []
    nodes = np.array(TRUTH)
    pairs = return_pairs(nodes, np.full(len(nodes), 4.0), 10, 40, 8.0)
    assert pairs and all(b >= 23 and (s + 1) * 10 > b - 40 and s <= 1 for b, s in pairs)
    for b, s in pairs:  # the nearest: the submap whose keyframes' mean is nearer the keyframe
        centres = [nodes[10 * j:10 * j + 10, :2].mean(axis=0) for j in (0, 1)]
        assert s == int(np.argmin([math.hypot(*(c - nodes[b, :2])) for c in centres]))


def test_one_keyframe_alone_is_no_pass() -> None:
    """A single scan matched into a wrong optimum disagrees too (csail seed 11's keyframe 42, 10.6 degrees off): a
    pass takes three consecutive keyframes, each over the chi-square bound and the offset."""
    over, under, far, near = CHI2_2_99 + 1.0, CHI2_2_99 - 1.0, RETURN_OFFSET, RETURN_OFFSET - 0.1
    assert disagreeing_passes([(5, 0, 250.0, 3.0), (6, 0, under, far), (8, 0, over, far), (9, 0, over, far)]) == []
    assert disagreeing_passes([(5, 0, over, far), (6, 10, 30.0, far), (7, 10, over, far), (9, 10, over, far)]) \
        == [(5, 7, 10, 30.0)]
    assert disagreeing_passes([(5, 0, over, far), (6, 10, 30.0, near), (7, 10, over, far)]) == []
