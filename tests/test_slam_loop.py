"""Loop closure measurably helps: one long loop (a 30 x 20 m ring corridor, 90 m), with and without loop closure.

The corridors are bare except the stretch around the start, which has irregular pillars: along bare corridors scan
matching cannot see motion along the walls and the estimate drifts; back at the start, the drift is beyond the
matcher's reach and only place recognition against the old submaps pulls it back.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import Box, World
from assistloc_host.slam.evaluation import DriveConfig, map_iou, run_slam, simulate, trajectory_errors
from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import Slam, SlamConfig

X, Y, W = 15.0, 10.0, 2.0  # outer half sizes, corridor width
C = W / 2


def ring_world() -> World:
    boxes = [Box(0, Y, 2 * X, 0.1), Box(0, -Y, 2 * X, 0.1), Box(X, 0, 0.1, 2 * Y), Box(-X, 0, 0.1, 2 * Y),
             Box(0, 0, 2 * (X - W), 2 * (Y - W))]
    rng = np.random.default_rng(5)
    for y in (-Y + 0.15, -Y + W - 0.15):  # pillars on both walls of the start stretch, x in [-14, -1]
        x = -X + 1.0
        while x < -1.0:
            boxes.append(Box(x, y, 0.3, 0.3, float(rng.uniform(0.0, 1.0))))
            x += float(rng.uniform(2.0, 5.0))
    return World(boxes=boxes)


def _count_solve_steps(slam: Slam) -> None:
    """Record per processed scan: (pose-graph Gauss-Newton steps run, nodes + edges, loop closed)."""
    slam.step_log = []
    count = [0]
    step, process = slam.graph._step, slam.process

    def counted_step(*args, **kwargs):
        count[0] += 1
        return step(*args, **kwargs)

    def counted_process(*args, **kwargs):
        count[0] = 0
        res = process(*args, **kwargs)
        slam.step_log.append((count[0], len(slam.graph.nodes) + len(slam.graph.edges), res.loop_closed))
        return res

    slam.graph._step, slam.process = counted_step, counted_process


def _count_prefetched_uses(slam: Slam) -> None:
    """Record in slam.prefetched_used how many closure attempts found a submap's fields prefetched, and in
    slam.solved_used how many submap builds took the fields built on the scan a solve ended."""
    slam.prefetched_used = slam.solved_used = 0
    fields = slam._submap_fields

    def counted(s, nodes=None):
        cached = slam._submap_cache.get(s)
        if nodes is None and cached and cached[3] is not None and slam._submap_cached(s, slam.graph.nodes):
            slam.prefetched_used += 1
        n, k0 = slam.graph.nodes if nodes is None else nodes, s * slam.config.submap_keyframes
        solved = slam._solved_submaps.get(s)
        if (not slam._submap_cached(s, n) and solved is not None
                and np.array_equal(solved[0], np.array(n[k0:k0 + slam.config.submap_keyframes]))):
            slam.solved_used += 1
        return fields(s, nodes)

    slam._submap_fields = counted


def _record_rebuild_shares(slam: Slam) -> None:
    """Record in slam.rebuild_shares each map rebuild's keyframes' costs, the cost of those mapped since its solve
    began (integrated with the last share) and its shares, and in slam.share_log per scan the keyframes integrated
    into a rebuilt map."""
    slam.rebuild_shares, slam.share_log = [], []
    shares, integrate, process = slam._rebuild_shares, slam._integrate_many, slam.process
    count = [0]

    def recorded(near):
        out = shares(near)
        cost = np.array([slam.keyframes[k].ray_length for k in near]) + slam.config.rebuild_keyframe_cost_m
        later = sum(kf.ray_length + slam.config.rebuild_keyframe_cost_m
                    for kf in slam.keyframes[len(slam.graph.solution):])  # integrated with the last share
        slam.rebuild_shares.append((cost, later, list(out)))
        return out

    def counted_integrate(grid, poses, kfs):
        if slam._update and grid is slam._update[0]:
            count[0] += len(kfs)
        return integrate(grid, poses, kfs)

    def counted_process(*args, **kwargs):
        count[0] = 0
        res = process(*args, **kwargs)
        slam.share_log.append(count[0])
        return res

    slam._rebuild_shares, slam._integrate_many, slam.process = recorded, counted_integrate, counted_process


@pytest.fixture(scope="module")
def runs():
    world = ring_world()
    route = [(X - C, -Y + C), (X - C, Y - C), (-X + C, Y - C), (-X + C, -Y + C), (-5.0, -Y + C)]
    drive = DriveConfig(speed=0.5, turn_rate=0.6, left_scale_error=0.02, right_scale_error=0.015)
    run = simulate(world, route, RPLidarA1Model(world, np.random.default_rng(2)), start=(-8.0, -Y + C, 0.0),
                   cfg=drive, every=2)  # 2.75 Hz keeps the file fast
    out = {}
    for lc in (False, True):
        # every submap built ahead for the attempt after a rebuild, however cheap (exact either way)
        slam = Slam(SlamConfig(loop_closure=lc, solved_prefetch_min_m=0.0))
        _count_solve_steps(slam)
        _count_prefetched_uses(slam)
        run_slam(slam, run)
        pos, yaw = trajectory_errors(slam.trajectory(corrected=False), run)
        out[lc] = (slam, pos, yaw)
    return world, run, out


def test_loop_closure_reduces_final_error_threefold(runs) -> None:
    _, _, out = runs
    final_without = out[False][1][-1]
    final_with = out[True][1][-1]
    print(f"final error without loop closure {final_without:.3f} m, with {final_with:.3f} m")
    assert out[True][0].loop_closures >= 1 and out[False][0].loop_closures == 0
    assert final_with * 3.0 <= final_without
    assert final_with < 0.05


def test_loop_closure_corrects_the_map_too(runs) -> None:
    """After the correction the map is rebuilt from the optimised keyframes, so it matches the world better."""
    world, run, out = runs
    slam = out[True][0]
    assert slam.rebuilds >= 1
    iou_with = map_iou(slam.grid, world, run)
    iou_without = map_iou(out[False][0].grid, world, run)
    print(f"map IoU without loop closure {iou_without:.3f}, with {iou_with:.3f}")
    assert iou_with > iou_without
    assert abs(math.degrees(out[True][2][-1])) < 1.0


def test_graph_solve_is_spread_over_scans(runs) -> None:
    """No scan pays for a whole graph solve: a closure's scan only begins it, and every scan runs at most its
    share of Gauss-Newton steps (solve_work_per_scan over the nodes plus edges), however many the solve needs."""
    _, _, out = runs
    slam = out[True][0]
    budget = slam.config.solve_work_per_scan
    log = slam.step_log
    assert sum(c for c, _, _ in log) >= 2 and slam.loop_closures >= 1
    assert all(c == 0 for c, _, loop in log if loop)
    assert all(c <= max(1, budget // (n - 3)) for c, n, _ in log if n > 3)


def test_prefetched_submaps_leave_the_run_unchanged(runs) -> None:
    """Submaps prefetched on scans without closure work, and those built on the solved nodes on the scan a solve
    ends (for the first attempt after the map rebuild), are used by the attempts, and the run is the same to the
    last bit as one that builds every submap when an attempt needs it."""
    _, run, out = runs
    plain = Slam(SlamConfig(loop_closure=True))
    plain._prefetch_submap = plain._prefetch_solved = lambda: None
    run_slam(plain, run)
    slam = out[True][0]
    assert slam.prefetched_used >= 1 and slam.solved_used >= 1
    assert slam.loop_closures == plain.loop_closures >= 1
    np.testing.assert_array_equal(slam.trajectory(corrected=True), plain.trajectory(corrected=True))
    np.testing.assert_array_equal(slam.trajectory(corrected=False), plain.trajectory(corrected=False))


def test_rebuild_shares_are_even_in_cost_and_leave_the_run_unchanged(runs) -> None:
    """A map rebuild of N keyframes takes ceil(N / rebuild_keyframes_per_scan) scans, as with that many keyframes
    a scan, but its keyframes are split among them by cost (the least largest share, balanced_runs): the
    costliest share is never above, and in some rebuild well below, that of that many keyframes a scan and the
    rest in the last.
    The run equals that one to the last bit, rebuilds on the same scans. (10 keyframes a scan: this run's
    rebuilds have 20-30 keyframes.)"""
    _, run, _ = runs
    cfg = SlamConfig(loop_closure=True, rebuild_keyframes_per_scan=10)
    slam, fixed = Slam(cfg), Slam(cfg)
    fixed._rebuild_shares = lambda near: [10] * (len(near) // 10) + [len(near) % 10] * bool(len(near) % 10) or [0]
    for s in (slam, fixed):
        _record_rebuild_shares(s)
        run_slam(s, run)
    assert slam.rebuilds == fixed.rebuilds >= 1 and any(len(c) > 10 for c, _, _ in slam.rebuild_shares)
    for cost, _, shares in slam.rebuild_shares:
        assert len(shares) == -(-len(cost) // 10) and min(shares) >= 1 and sum(shares) == len(cost)

    def peaks(rebuilds):  # the costliest scan of each rebuild, the keyframes mapped meanwhile on the last
        out = []
        for cost, later, shares in rebuilds:
            run = np.diff(np.r_[0.0, np.cumsum(cost)[np.cumsum(shares) - 1]])
            run[-1] += later
            out.append(run.max())
        return np.array(out)

    lower, fixed_peak = peaks(slam.rebuild_shares), peaks(fixed.rebuild_shares)
    assert np.all(lower <= fixed_peak + 1e-9) and np.any(lower < 0.9 * fixed_peak)
    np.testing.assert_array_equal(np.flatnonzero(fixed.share_log), np.flatnonzero(slam.share_log))
    np.testing.assert_array_equal(slam.trajectory(corrected=True), fixed.trajectory(corrected=True))
    np.testing.assert_array_equal(slam.trajectory(corrected=False), fixed.trajectory(corrected=False))


def test_rebuild_share_budget_spreads_a_rebuild_over_more_scans(runs) -> None:
    """With rebuild_share_budget_m, a rebuild whose keyframes (and those mapped meanwhile) cost more than its scans
    allow takes at least cost / budget scans, each share within the budget but for one keyframe's cost (the split
    is balanced_runs', whole keyframes), its peak below the one-scan rebuild's; the map is still applied and the
    loop still closed (the run differs: its maps are applied later)."""
    _, run, out = runs
    plain = Slam(SlamConfig(loop_closure=True))
    _record_rebuild_shares(plain)
    run_slam(plain, run)
    totals = [c.sum() + later for c, later, _ in plain.rebuild_shares]
    budget = 0.4 * min(totals)
    slam = Slam(SlamConfig(loop_closure=True, rebuild_share_budget_m=budget))
    _record_rebuild_shares(slam)
    run_slam(slam, run)
    assert slam.rebuilds >= 1 and slam.loop_closures >= 1
    for cost, later, shares in slam.rebuild_shares:
        assert len(shares) >= min(len(cost), math.ceil((cost.sum() + later) / budget)) >= 3
        assert min(shares) >= 1 and sum(shares) == len(cost)
        ends = np.cumsum(cost)[np.cumsum(shares) - 1]
        share_cost = np.diff(np.r_[0.0, ends])
        share_cost[-1] += later
        assert share_cost.max() <= budget + cost.max() + 1e-9
        assert share_cost.max() < 0.8 * (cost.sum() + later)
    # the scans that integrate into a rebuilt map: more of them, each with fewer keyframes
    assert len(np.flatnonzero(slam.share_log)) > len(np.flatnonzero(plain.share_log))
    assert max(slam.share_log) < max(plain.share_log)
    pos, _ = trajectory_errors(slam.trajectory(corrected=False), run)
    assert pos[-1] < 0.05


def test_prefetched_submap_is_rebuilt_when_its_nodes_moved(runs) -> None:
    """A submap prefetched on node poses the graph no longer has is built again, not used."""
    _, _, out = runs
    slam = out[True][0]
    s, k0 = 1, slam.config.submap_keyframes
    nodes = np.array(slam.graph.nodes)
    slam._submap_cache.clear()  # one built on demand stays until the next map rebuild, as before prefetching
    slam._submap_fields(s, nodes)  # prefetch on the nodes as they are
    assert slam._submap_cached(s, nodes)
    saved = [p.copy() for p in slam.graph.nodes]
    try:
        slam.graph.nodes[k0 + 5] = slam.graph.nodes[k0 + 5] + np.array([0.3, 0.0, 0.05])
        moved = np.array(slam.graph.nodes)
        assert not slam._submap_cached(s, moved)
        got = slam._submap_fields(s)[0].field.copy()
        slam._submap_cache.clear()
        fresh = slam._submap_fields(s)[0].field
        np.testing.assert_array_equal(got, fresh)
        slam._submap_cache.clear()
        slam.graph.nodes = saved
        assert not np.array_equal(got, slam._submap_fields(s)[0].field)  # the move changed the submap
    finally:
        slam.graph.nodes = saved
        slam._submap_cache.clear()


def _rotated_half(slam: Slam, yaw: float) -> Slam:
    """A copy of the run whose second half of keyframes is turned by `yaw` about the middle keyframe (a map that lost
    its heading there), its map rebuilt at the turned poses; the back end's bookkeeping (DCS scales) left as it was."""
    bad = copy.deepcopy(slam)
    nodes = bad.graph.nodes
    h = len(nodes) // 2
    pivot = compose(nodes[h], np.array([0.0, 0.0, yaw]))
    bad.graph.nodes = nodes[:h] + [compose(pivot, relative(nodes[h], p)) for p in nodes[h:]]
    bad.rebuild_map()
    return bad


def test_map_that_lost_its_heading_is_inconsistent(runs) -> None:
    """The right map is consistent, its closures' residuals within their chi-square quantile; the same graph with
    half of it turned by 4.6 deg is flagged: its closures (which the DCS scales still count as kept) now end far
    beyond their covariance, and its scans land in space other passes saw through (double walls)."""
    _, _, out = runs
    good = out[True][0]
    ok, msg = good.consistency()
    st = good.consistency_statistics()
    assert ok, msg
    assert st["closures_added"] >= 1 and st["closure_chi2_over"] == 0
    bad = _rotated_half(good, 0.08)
    ok_bad, msg_bad = bad.consistency()
    st_bad = bad.consistency_statistics()
    print(msg, "|", msg_bad)
    assert not ok_bad, msg_bad
    assert st_bad["closures_kept"] == st["closures_kept"]  # the old check's input did not see it
    assert st_bad["closure_chi2_over"] == st_bad["closures_added"]
    assert st_bad["free_hits"] > 5 * st["free_hits"] + 0.002


def test_long_loop_is_verified_by_its_closure_and_not_without(runs) -> None:
    """The 90 m ring comes back to its start: with its closure the graph ties the return to the start (relative
    sigma within what the loop search reaches: verified); without the loop search nothing ties them but the chain
    round the ring, and the return is reported unverified, the start and the end named."""
    _, _, out = runs
    closed = out[True][0].verification()
    assert closed.verified and closed.pairs > 0, closed.message()
    assert closed.worst_sigma_xy < 0.5
    open_ = out[False][0].verification()
    n = len(out[False][0].keyframes)
    assert not open_.verified, open_.message()
    assert open_.regions[0][0] == 0 and open_.regions[-1][1] >= n - 1 - out[False][0].config.submap_keyframes
    print(closed.message(), "|", open_.message())
