"""SLAM building blocks: grid updates and growth, fading, field gradients, matching, de-skew, pose graph, map files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import Box, World
from assistloc_host.slam.evaluation import trajectory_errors
from assistloc_host.slam.geometry import compose, relative, transform_points as transform, wrap
from assistloc_host.slam.grid import MAX_CELLS, LikelihoodField, MapTooLargeError, OccupancyGrid, _pool
from assistloc_host.slam.map_io import MapFormatError, load_map, save_map
from assistloc_host.slam.matcher import MatcherConfig, ScanMatcher, gauss_newton, mahalanobis2, score_overlap
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig, supporting_keyframe
from assistloc_host.slam.pose_graph import PoseGraph, edge_covariance
from assistloc_host.slam.scan import OdometryBuffer, Scan, scan_points

# A 6 x 4 m room with an L-shaped block and a post, so every direction is constrained. It is placed off the cell
# lattice (walls not on cell borders), as real walls are.
_O = (0.013, 0.021)
ROOM = World(boxes=[Box(_O[0] + b.cx, _O[1] + b.cy, b.sx, b.sy, b.yaw) for b in (
    Box(0, 2.05, 6.1, 0.1), Box(0, -2.05, 6.1, 0.1), Box(3.05, 0, 0.1, 4.1), Box(-3.05, 0, 0.1, 4.1),
    Box(1.5, 1.0, 1.0, 0.4), Box(1.2, 0.6, 0.4, 0.8), Box(-1.8, -1.2, 0.3, 0.3, 0.4))])


def ring_scan(world: World, pose, n: int = 360, max_range: float = 12.0, sigma: float = 0.005,
              seed: int = 0) -> np.ndarray:
    """Hits with Gaussian range noise as points in the robot frame, in scan order."""
    a = np.linspace(-math.pi, math.pi, n, endpoint=False)
    r = world.raycast(pose[0], pose[1], pose[2] + a, max_range)
    r = r + sigma * np.random.default_rng(seed).standard_normal(n)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def mapped_room(poses=((0.0, 0.0, 0.0), (-1.0, 0.5, 0.3))) -> OccupancyGrid:
    g = OccupancyGrid(0.05, size_m=4.0)
    for k, p in enumerate(poses):
        pts = ring_scan(ROOM, p, seed=k + 1)
        c, s = math.cos(p[2]), math.sin(p[2])
        g.integrate(p[:2], np.column_stack([p[0] + c * pts[:, 0] - s * pts[:, 1], p[1] + s * pts[:, 0] + c * pts[:, 1]]))
    return g


def test_grid_marks_hits_occupied_and_rays_free_and_grows() -> None:
    g = OccupancyGrid(0.05, size_m=2.0)
    g.integrate((0.0, 0.0), np.array([[3.0, 0.0], [0.0, -2.5]]))
    assert g.shape[0] * 0.05 > 5.0  # grew to hold the hits
    occ = g.occupied()
    col, row = g.cell_of(np.array([[3.0, 0.0]]))[0]
    assert occ[row, col]
    c2, r2 = g.cell_of(np.array([[1.5, 0.0]]))[0]
    assert g.logodds[r2, c2] < 0  # passed through: free
    c3, r3 = g.cell_of(np.array([[-0.5, 0.5]]))[0]
    assert g.logodds[r3, c3] == 0  # never seen: unknown
    assert occ.sum() == 2


def test_dynamic_obstacle_fades() -> None:
    """A box seen for a while, then gone: rays through its cells clear it within a bounded number of updates."""
    g = OccupancyGrid(0.05)
    box = np.array([[2.0, 0.0]])
    wall = np.array([[4.0, 0.0]])
    for _ in range(10):
        g.integrate((0.0, 0.0), box)
    c, r = g.cell_of(box)[0]
    assert g.occupied()[r, c]
    for k in range(30):
        g.integrate((0.0, 0.0), wall)
        if not g.occupied()[r, c]:
            break
    assert k < 15  # clamped log-odds: about clamp / |l_free| passes


def test_field_gradient_matches_finite_differences() -> None:
    g = mapped_room()
    fld = g.likelihood_fields(3)[1]
    rng = np.random.default_rng(0)
    pts = rng.uniform([-2.5, -1.5], [2.5, 1.5], (200, 2))
    v, gx, gy = fld.sample(pts)
    h = 1e-5
    vx = (fld.sample(pts + [h, 0])[0] - fld.sample(pts - [h, 0])[0]) / (2 * h)
    vy = (fld.sample(pts + [0, h])[0] - fld.sample(pts - [0, h])[0]) / (2 * h)
    np.testing.assert_allclose(gx, vx, atol=1e-3)
    np.testing.assert_allclose(gy, vy, atol=1e-3)
    assert v.max() > 0.5 and v.min() >= 0.0


def test_incremental_fields_equal_full_recompute() -> None:
    g = mapped_room()
    g.likelihood_fields(3)
    pts = ring_scan(ROOM, (1.0, -1.0, 0.0))
    g.integrate((1.0, -1.0), pts + [1.0, -1.0])
    inc = g.likelihood_fields(3)
    for k, f in enumerate(inc):
        full = LikelihoodField.from_occupied(g.occupied(), 0.05 * (1 << k), g.origin, 1 << k)
        np.testing.assert_array_equal(f.field, full.field)


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_pooled_cell_is_occupied_iff_any_of_its_block_is(factor) -> None:
    """Max-pooling, against the definition cell by cell, on a raster whose sides are not multiples of the factor
    (the ragged last row and column of blocks are partial, padded free)."""
    occ = np.random.default_rng(factor).random((23, 17)) < 0.05
    pooled = _pool(occ, factor)
    assert pooled.shape == (-(-23 // factor), -(-17 // factor)) and pooled.dtype == bool
    for i in range(pooled.shape[0]):
        for j in range(pooled.shape[1]):
            assert pooled[i, j] == occ[i * factor:(i + 1) * factor, j * factor:(j + 1) * factor].any()


def test_field_equals_the_distance_transform_formula() -> None:
    """exp(-d²/2) of the distance to the nearest occupied cell, 0 beyond 3 cells, to the bit, on sparse and dense
    rasters and at their edges (the fields stamp each occupied cell's disk instead of a distance transform)."""
    from scipy.ndimage import distance_transform_edt

    rng = np.random.default_rng(3)
    rasters = [mapped_room().occupied()] + [rng.random((97, 131)) < p for p in (0.002, 0.05, 0.4)]
    rasters[1][0, :4] = rasters[1][-1, -1] = rasters[1][50, 0] = True
    for occ in rasters + [np.zeros((20, 30), bool)]:
        d = distance_transform_edt(~occ) if occ.any() else np.full(occ.shape, np.inf)
        expected = np.where(d <= 3, np.exp(-0.5 * d ** 2), 0.0)
        np.testing.assert_array_equal(LikelihoodField.from_occupied(occ, 0.05, (0.0, 0.0)).field, expected)


def test_fields_follow_cleared_cells_and_free_passes_only_extend_the_known_mask() -> None:
    """The fields are refreshed only where occupancy flipped; passes through free space update the known mask."""
    g = mapped_room()
    g.likelihood_fields(3)
    before = g.occupied().copy()
    empty = World(boxes=ROOM.boxes[:4])  # the block and the post taken away: their cells are cleared
    for _ in range(12):
        g.integrate((0.5, -0.5), ring_scan(empty, (0.5, -0.5, 0.0)) + [0.5, -0.5])
        inc = g.likelihood_fields(3)
    assert np.count_nonzero(before & ~g.occupied()) > 20  # the block's faces faded
    for k, f in enumerate(inc):
        full = LikelihoodField.from_occupied(g.occupied(), 0.05 * (1 << k), g.origin, 1 << k)
        np.testing.assert_array_equal(f.field, full.field)
    np.testing.assert_array_equal(inc[0].known, g.known())


def test_fields_of_a_rebuilt_grid_cover_what_it_got_and_equal_a_full_recompute() -> None:
    """A fresh grid over the same cells (a map rebuild) computes its fields only around what was integrated."""
    g = mapped_room()
    g.ensure_contains(-20.0, -20.0, 20.0, 20.0)  # a building much larger than what the rebuild holds
    fresh = g.empty_like()
    pts = ring_scan(ROOM, (1.0, -1.0, 0.0))
    fresh.integrate((1.0, -1.0), pts + [1.0, -1.0])
    inc = fresh.likelihood_fields(3)
    for k, f in enumerate(inc):
        full = LikelihoodField.from_occupied(fresh.occupied(), 0.05 * (1 << k), fresh.origin, 1 << k)
        np.testing.assert_array_equal(f.field, full.field)
        assert f.field.any()
    np.testing.assert_array_equal(inc[0].known, fresh.known())


@pytest.mark.parametrize("offset", [(0.12, -0.08, 0.06), (-0.2, 0.15, -0.1)])
def test_gauss_newton_recovers_pose(offset) -> None:
    g = mapped_room()
    truth = np.array([0.4, -0.3, 0.2])
    pts = ring_scan(ROOM, truth)
    res = ScanMatcher().match(g.likelihood_fields(3), pts, truth + offset, use_prior=False)
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.02  # the map itself is only good to about 1 cm
    assert abs(res.pose[2] - truth[2]) < math.radians(0.5)
    assert not res.fallback
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_correlative_fallback_rescues_a_bad_guess() -> None:
    """0.9 m and 34 deg off: Gauss-Newton alone ends in a wrong minimum, the correlative search finds the pose."""
    g = mapped_room()
    fields = g.likelihood_fields(3)
    cfg = MatcherConfig(search_xy=0.8, search_yaw=0.8)
    truth = np.array([0.4, -0.3, 0.2])
    pts = ring_scan(ROOM, truth)
    guess = truth + np.array([0.7, -0.6, 0.6])
    alone, _ = gauss_newton(fields, pts, guess, cfg)
    assert np.hypot(*(alone[:2] - truth[:2])) > 0.3
    res = ScanMatcher(cfg).match(fields, pts, guess, use_prior=False)
    assert res.fallback
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.02 and abs(res.pose[2] - truth[2]) < math.radians(0.5)


def test_deskew_undoes_motion_during_the_revolution() -> None:
    """Spinning at 1 rad/s and driving at 0.5 m/s: the raw scan is bent, the de-skewed one matches the map."""
    g = mapped_room()
    model = RPLidarA1Model(ROOM, np.random.default_rng(3), dropout=0.0)

    def pose_at(t):
        return 0.5 * t - 0.5, -0.2 + 0 * t, 1.0 * t

    rev = model.revolution(0.0, pose_at)
    t_ref = float(rev.times[-1])
    odo = OdometryBuffer()
    for t in np.linspace(-0.05, t_ref + 0.05, 30):
        odo.add(float(t), np.array(pose_at(np.array(t)), float))
    truth = np.array(pose_at(np.array(t_ref)), float)
    fields = g.likelihood_fields(3)
    errs = []
    for buf in (None, odo):
        pts = scan_points(Scan.of(rev), 0.15, 12.0, odometry=buf, t_ref=t_ref)
        res = ScanMatcher().match(fields, pts, truth, use_prior=False)
        errs.append((np.hypot(*(res.pose[:2] - truth[:2])), abs(res.pose[2] - truth[2]), res.score))
    raw, fixed = errs
    assert fixed[0] < 0.02 and fixed[1] < math.radians(0.3)
    assert raw[1] > math.radians(3.0)  # the bent scan pulls the yaw off by degrees
    assert fixed[2] > raw[2] + 0.1  # the de-skewed scan fits the map clearly better


def test_pose_graph_closes_a_loop() -> None:
    rng = np.random.default_rng(0)
    n = 60
    truth = [np.array([5 * math.cos(a), 5 * math.sin(a), a + math.pi / 2])
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    g = PoseGraph()
    g.add_node(truth[0])
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])
    est = truth[0]
    for k in range(1, n):
        z = relative(truth[k - 1], truth[k]) + rng.normal(0, [0.02, 0.02, 0.01])
        est = compose(est, z)
        g.add_node(est)
        g.add_edge(k - 1, k, z, info)
    before = np.hypot(*(g.nodes[-1][:2] - truth[-1][:2]))
    g.add_edge(0, n - 1, relative(truth[0], truth[-1]), info * 10)
    chi_before = g.chi2()
    chi_after = g.optimize()
    after = np.hypot(*(g.nodes[-1][:2] - truth[-1][:2]))
    assert before > 0.3 and after < 0.02 and chi_after < chi_before / 100
    np.testing.assert_allclose(g.nodes[0], truth[0], atol=1e-6)  # the first node is the anchor
    with pytest.raises(ValueError, match="distinct existing nodes"):
        g.add_edge(0, 99, np.zeros(3), info)


def test_edge_covariance_is_in_the_frame_of_the_edge_error() -> None:
    """Two measurements of node 1 from node 0, facing +y: one sure of the parent-frame x and loose along y (a
    corridor along y), one isotropic and 0.3 m off in y. Expressed in the edge's error frame, each measurement
    wins where it is sure: x from the first, y from the second (information-weighted means). Left in the parent
    frame, the first edge's sure axis would land on y and pin it near 0."""
    z1, z2 = np.array([1.0, 0.0, math.pi / 2]), np.array([1.3, 0.3, math.pi / 2])
    loose_y = np.diag([0.01 ** 2, 1.0 ** 2, 0.01 ** 2])
    iso = np.diag([0.1 ** 2, 0.1 ** 2, 0.01 ** 2])
    g = PoseGraph()
    g.add_node(np.zeros(3))
    g.add_node(z1)
    g.add_edge(0, 1, z1, np.linalg.inv(edge_covariance(loose_y, z1[2])))
    g.add_edge(0, 1, z2, np.linalg.inv(edge_covariance(iso, z2[2])))
    g.optimize()
    x_expected = (1.0 / 0.01 ** 2 + 1.3 / 0.1 ** 2) / (1 / 0.01 ** 2 + 1 / 0.1 ** 2)
    y_expected = (0.0 / 1.0 ** 2 + 0.3 / 0.1 ** 2) / (1 / 1.0 ** 2 + 1 / 0.1 ** 2)
    assert g.nodes[1][0] == pytest.approx(x_expected, abs=0.003)
    assert g.nodes[1][1] == pytest.approx(y_expected, abs=0.003)


def test_chain_edges_carry_the_match_covariance_in_the_new_keyframes_frame() -> None:
    """Turning on the spot and driving in the room: every chain edge's covariance is the new keyframe's match
    covariance (map frame) turned into that keyframe's own frame, where the graph measures the edge's error, plus
    the floor."""
    cfg = SlamConfig(loop_closure=False)
    slam = Slam(cfg)
    a = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    floor = np.diag([cfg.edge_sigma_xy ** 2, cfg.edge_sigma_xy ** 2, cfg.edge_sigma_yaw ** 2])
    covs = []
    for k in range(8):
        pose = np.array([-1.0 + 0.12 * k, 0.3 - 0.05 * k, 0.4 * k])
        r = ROOM.raycast(pose[0], pose[1], pose[2] + a, 12.0)
        res = slam.process(0.5 * k, Scan(a, np.where(np.isfinite(r), r, 0.0)), pose)
        assert res.map_updated
        covs.append(edge_covariance(res.covariance, res.pose[2]) + floor)
    chain = slam.graph.edges[0::2]  # each keyframe adds its chain edge, then its odometry edge
    assert [(i, j) for i, j, _, _ in chain] == [(k, k + 1) for k in range(7)]
    for (i, j, _, info), cov in zip(chain, covs[1:]):
        np.testing.assert_allclose(np.linalg.inv(info), cov, rtol=1e-6, atol=1e-12)
    assert any(abs(c[0, 1]) > 1e-9 for c in covs[1:]) or any(abs(c[0, 0] - c[1, 1]) > 1e-9 for c in covs[1:])


def test_odometry_edge_joins_each_chain_edge() -> None:
    """Each keyframe adds, beside its chain edge, an edge with the odometry since the last keyframe (here one
    increment, the heading bias estimate taken out) and that increment's covariance in the edge error's frame."""
    cfg = SlamConfig(loop_closure=False)
    slam = Slam(cfg)
    a = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    poses = [np.array([-1.0 + 0.12 * k, 0.3 - 0.05 * k, 0.4 * k]) for k in range(6)]
    biases = []
    for k, pose in enumerate(poses):
        biases.append(slam.odom_yaw_bias)
        r = ROOM.raycast(pose[0], pose[1], pose[2] + a, 12.0)
        assert slam.process(0.5 * k, Scan(a, np.where(np.isfinite(r), r, 0.0)), pose).map_updated
    odo = slam.graph.edges[1::2]
    assert [(i, j) for i, j, _, _ in odo] == [(k, k + 1) for k in range(5)]
    for k, (_, _, z, info) in enumerate(odo):
        inc = relative(poses[k], poses[k + 1])
        np.testing.assert_allclose(z, inc - [0.0, 0.0, biases[k + 1]], atol=1e-12)
        np.testing.assert_allclose(np.linalg.inv(info), edge_covariance(slam.odometry_covariance(inc), z[2]),
                                   rtol=1e-9, atol=1e-15)


def test_odometry_accumulated_between_keyframes_has_the_sampled_covariance() -> None:
    """Composing noisy increments (a turn, then straight on): the first-order propagation matches the covariance
    of many sampled compositions, the heading error's lever on the later steps included."""
    rng = np.random.default_rng(4)
    incs = [np.array([0.1, 0.0, 0.3])] * 3 + [np.array([0.3, 0.02, 0.0])] * 4
    q = np.diag([0.01 ** 2, 0.005 ** 2, 0.02 ** 2])
    slam = Slam(SlamConfig())
    for u in incs:
        slam._accumulate_odometry(u, q)
    samples = np.zeros((20000, 3))
    for u in incs:
        noisy = u + rng.multivariate_normal(np.zeros(3), q, len(samples))
        c, s = np.cos(samples[:, 2]), np.sin(samples[:, 2])
        samples = np.column_stack([samples[:, 0] + c * noisy[:, 0] - s * noisy[:, 1],
                                   samples[:, 1] + s * noisy[:, 0] + c * noisy[:, 1], samples[:, 2] + noisy[:, 2]])
    expected = incs[0]
    for u in incs[1:]:
        expected = compose(expected, u)
    np.testing.assert_allclose(slam._odom_acc, expected, atol=1e-12)
    np.testing.assert_allclose(slam._odom_acc_cov, np.cov(samples.T), rtol=0.08, atol=2e-6)


def test_closure_is_tied_to_the_submap_keyframe_the_scan_was_matched_against() -> None:
    """A submap of ten keyframes 0.7 m apart, each seeing its own short wall; the current scan sees keyframe 7's wall
    again. Its closure, found in keyframe 0's frame, is re-expressed on keyframe 7 (the keyframe whose hits it
    lands on), not on keyframe 0 nor the keyframe nearest in position: the pose it implies is the same, and so is
    its covariance in the edge error's frame (the scan's own)."""
    slam = Slam(SlamConfig())
    nodes = [np.array([0.7 * k, 0.02 * k, 0.05 * k]) for k in range(10)]
    wall = np.column_stack([np.linspace(-0.2, 0.6, 17), np.full(17, 1.2 + 0.0)])
    for k, node in enumerate(nodes):
        pts = wall + [0.0, 0.3 * (k % 3)]  # walls at different distances: no two keyframes' hits coincide
        kf = Keyframe(float(k), pts.astype(np.float32), np.zeros(2), 0.0, np.ones(len(pts), bool))
        slam.keyframes.append(kf)
        slam.graph.add_node(node)
    # The current scan: keyframe 7's wall seen from 0.45 m further on and turned, i.e. nearest in position to node 8.
    here = compose(nodes[7], [0.45, -0.05, 0.04])
    seen = transform(relative(here, nodes[7]), wall + [0.0, 0.3 * (7 % 3)])
    slam.keyframes.append(Keyframe(10.0, seen.astype(np.float32), np.zeros(2), 0.0, np.ones(len(seen), bool)))
    slam.graph.add_node(here)
    slam._submap_fields(0)
    rel = relative(nodes[0], here)
    cov = np.array([[4e-4, 1e-4, 2e-5], [1e-4, 9e-4, -1e-5], [2e-5, -1e-5, 1e-5]])
    k, z, cov_k = slam._tie_to_support(0, rel, cov)
    assert k == 7
    np.testing.assert_allclose(compose(nodes[7], z), here, atol=1e-9)
    np.testing.assert_allclose(edge_covariance(cov_k, z[2]), edge_covariance(cov, rel[2]), atol=1e-12)
    assert supporting_keyframe(seen, [seen + 1.0, seen, seen - 1.0], 0.1) == 1


def test_solve_spread_over_scans_matches_the_full_solve() -> None:
    """A solve advanced one Gauss-Newton step at a time ends where optimize() ends; nodes added while it runs stay
    out of it and are moved rigidly with the last node it knew when it is applied, so their chain edges still hold
    exactly."""
    rng = np.random.default_rng(3)
    n = 40
    truth = [np.array([5 * math.cos(a), 5 * math.sin(a), a + math.pi / 2])
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])
    zs = [relative(truth[(k - 1) % n], truth[k % n]) + rng.normal(0, [0.02, 0.02, 0.01]) for k in range(1, n + 5)]

    def ring() -> PoseGraph:
        g = PoseGraph()
        g.add_node(truth[0])
        for k in range(1, n):
            g.add_node(compose(g.nodes[-1], zs[k - 1]))
            g.add_edge(k - 1, k, zs[k - 1], info)
        g.add_edge(0, n - 1, relative(truth[0], truth[-1]), info * 10, robust=True)
        return g

    full = ring()
    full.optimize()
    spread = ring()
    spread.start_solve()
    steps = 0
    while not spread.solve_steps(1):
        steps += 1
        if steps == 2:  # the robot moves on meanwhile: new keyframes and chain edges
            for k in range(n, n + 5):
                spread.add_node(compose(spread.nodes[-1], zs[k - 1]))
                spread.add_edge(k - 1, k, zs[k - 1], info)
        assert steps < 40
    assert steps >= 2  # it really took several calls
    spread.apply_solution()
    np.testing.assert_allclose(np.array(spread.nodes[:n]), np.array(full.nodes), atol=1e-6)
    np.testing.assert_allclose(spread.scales[:n], full.scales, atol=1e-9)
    for k in range(n, n + 5):
        np.testing.assert_allclose(relative(spread.nodes[k - 1], spread.nodes[k]), zs[k - 1], atol=1e-9)
    # The tail moved with the corrected ring, not left where the drifted estimate had it.
    assert np.hypot(*(spread.nodes[n - 1][:2] - truth[-1][:2])) < 0.02


def test_robust_back_end_switches_off_a_wrong_closure() -> None:
    """A ring with three true closures and one aliased (1.5 m off): DCS keeps the true ones at full weight, the
    wrong one ends switched off, and the ring comes out as good as without it."""
    n = 60
    truth = [np.array([5 * math.cos(a), 5 * math.sin(a), a + math.pi / 2])
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])

    def build(with_alias: bool) -> tuple[PoseGraph, list[int]]:
        g = PoseGraph()
        g.add_node(truth[0])
        est = truth[0]
        r = np.random.default_rng(1)
        for k in range(1, n):
            z = relative(truth[k - 1], truth[k]) + r.normal(0, [0.02, 0.02, 0.01])
            est = compose(est, z)
            g.add_node(est)
            g.add_edge(k - 1, k, z, info)
        loops = [g.add_edge(i, j, relative(truth[i], truth[j]), info * 10, robust=True)
                 for i, j in ((0, 59), (5, 55), (10, 50))]
        if with_alias:
            wrong = relative(truth[20], truth[40]) + np.array([1.5, 0.0, 0.0])
            loops.append(g.add_edge(20, 40, wrong, info * 10, robust=True))
        g.optimize()
        return g, loops

    g, loops = build(True)
    clean, _ = build(False)
    assert np.all(g.scales[loops[:3]] > 0.9) and g.scales[loops[3]] < 0.1
    err = max(np.hypot(*(np.array(g.nodes)[:, :2] - np.array(truth)[:, :2]).T))
    err_clean = max(np.hypot(*(np.array(clean.nodes)[:, :2] - np.array(truth)[:, :2]).T))
    assert err < err_clean + 0.01
    # Without the robust weighting the alias bends the ring by decimetres.
    plain = PoseGraph()
    plain.nodes = [p.copy() for p in build(True)[0].nodes]
    for i, j, z, om in g.edges:
        plain.add_edge(i, j, z, om)
    plain.optimize()
    assert max(np.hypot(*(np.array(plain.nodes)[:, :2] - np.array(truth)[:, :2]).T)) > err_clean + 0.3


def _straight_chain(chain_info: np.ndarray, n: int = 40) -> tuple[Slam, list[np.ndarray]]:
    """A Slam whose graph is n keyframes 0.25 m apart on a line, chained by their true increments; and the truth."""
    truth = [np.array([0.25 * k, 0.0, 0.0]) for k in range(n)]
    slam = Slam(SlamConfig())
    for k in range(n):
        slam.graph.add_node(truth[k])
        if k:
            slam.graph.add_edge(k - 1, k, relative(truth[k - 1], truth[k]), chain_info)
    return slam, truth


def test_disagreeing_closures_make_the_graph_inconsistent() -> None:
    """Closures that contradict each other (a map that lost its heading) are reported, not silently kept."""
    info = np.diag([1e4, 1e4, 1e5])

    def slam_with(wrong: int) -> Slam:
        slam, truth = _straight_chain(info)
        for k in range(4):
            slam.add_loop_edge(k, 30 + k, relative(truth[k], truth[30 + k]), info)
        for k in range(wrong):  # rotated by 40 degrees
            slam.add_loop_edge(5 + k, 35 + k, relative(truth[5 + k], truth[35 + k]) + [0.0, 0.0, 0.7], info)
        slam.graph.optimize()
        return slam

    ok = slam_with(0)
    assert ok.consistency()[0] and ok.loop_closures_accepted == 4
    one = slam_with(1)  # one alias among five: switched off, the graph is still consistent
    assert one.consistency()[0] and one.loop_closures_accepted == 4 and one.loop_closures_rejected == 1
    bad = slam_with(3)
    consistent, message = bad.consistency()
    assert not consistent and "switched off by the robust back end" in message


def test_closures_within_their_chi_square_quantile_are_consistent() -> None:
    """Closures whose residual is within what their covariance allows (chi2 ~ 6 of 3 dof, below the 99.9 % quantile
    16.3) are consistent though the DCS scale (below one half from chi2 3) switches them off; residuals of chi2 ~ 36
    are not."""
    stiff, info = np.diag([1e8, 1e8, 1e9]), np.diag([1e4, 1e4, 1e5])

    def slam_with(offset: float) -> Slam:
        slam, truth = _straight_chain(stiff)
        for k in range(4):
            slam.add_loop_edge(k, 30 + k, relative(truth[k], truth[30 + k]) + [offset, 0.0, 0.0], info)
        slam.graph.optimize()
        return slam

    near = slam_with(0.025)
    st = near.consistency_statistics()
    assert st["closures_off"] == 4 and st["closure_chi2_over"] == 0  # the old check's 4 of 4 disagreeing
    assert near.consistency()[0]
    far = slam_with(0.06)
    assert far.consistency_statistics()["closure_chi2_over"] == 4
    assert not far.consistency()[0]


def _noisy_loop_graph(slam: Slam, seed: int, n: int = 80) -> None:
    """Keyframes around a 6 m circle, each joined to the last by a stiff match edge and a loose odometry edge, and
    a closure every 4 keyframes to the one half a turn back; every edge measured with noise drawn from its stated
    covariance (matches 1 cm / 5 mrad, odometry 4 cm / 20 mrad, closures 2 cm / 10 mrad)."""
    rng = np.random.default_rng(seed)
    truth = [np.array([3 * math.cos(a), 3 * math.sin(a), wrap(a + math.pi / 2)])
             for a in np.linspace(0.0, 2 * math.pi, n, endpoint=False)]
    covs = {"match": np.diag([0.01, 0.01, 0.005]) ** 2, "odom": np.diag([0.04, 0.04, 0.02]) ** 2,
            "loop": np.diag([0.02, 0.02, 0.01]) ** 2}

    def measured(i: int, j: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
        return (compose(relative(truth[i], truth[j]), rng.multivariate_normal(np.zeros(3), covs[kind])),
                np.linalg.inv(covs[kind]))

    for k, p in enumerate(truth):
        slam.graph.add_node(p + rng.normal(0.0, [0.05, 0.05, 0.02]) * (k > 0))
        if k:
            slam.graph.add_edge(k - 1, k, *measured(k - 1, k, "match"))
            slam.graph.add_edge(k - 1, k, *measured(k - 1, k, "odom"))
    for k in range(0, n // 2, 4):  # closures without DCS: the sampled noise is all inliers
        slam._loop_edges.append(slam.graph.add_edge(k, k + n // 2, *measured(k, k + n // 2, "loop")))


def test_residual_chi2_per_redundancy_matches_known_noise() -> None:
    """Edges measured with the noise their covariance states: after the solve each group's chi-square sum matches
    its redundancy (PoseGraph.redundancy: the dof the solve left to the residuals) within sampling error, over 12
    graphs; per 3 dof of an edge (chain_chi2_per_dof) the chain looks twice too loose instead, as the solve takes
    up most of the stiff match edges' error."""
    sums = {"match": [0.0, 0.0], "odom": [0.0, 0.0], "loop": [0.0, 0.0], "chain": [0.0, 0.0]}
    per_dof, per_red = [], []
    for seed in range(12):
        slam = Slam(SlamConfig())
        _noisy_loop_graph(slam, seed)
        g = slam.graph
        g.optimize(iterations=20)
        chi2 = g.edge_chi2()
        loop = np.zeros(len(chi2), bool)
        loop[slam._loop_edges] = True
        plain = np.flatnonzero(~loop)
        match = np.zeros(len(chi2), bool)
        match[plain[0::2]] = True
        odom = ~loop & ~match
        masks = {"match": match, "odom": odom, "loop": loop, "chain": ~loop}
        for (name, mask), r in zip(masks.items(), g.redundancy(list(masks.values()))):
            sums[name][0] += float(chi2[mask].sum())
            sums[name][1] += r
        st = slam.consistency_statistics()
        per_dof.append(st["chain_chi2_per_dof"])
        per_red.append(st["chain_chi2_per_redundancy"])
    for name, (chi, r) in sums.items():
        assert abs(chi / r - 1.0) < 4 * math.sqrt(2.0 / r), (name, chi / r, r)  # chi2(r): sd sqrt(2r)
    assert sums["match"][1] < 0.5 * 3 * 79 * 12  # a stiff match edge keeps under half of its 3 dof
    assert abs(np.mean(per_red) - 1.0) < 0.1 and np.mean(per_dof) < 0.7


def test_score_counts_known_space_only_and_overlap_is_separate() -> None:
    """Half the scan in never-observed space: the score is that of the other half, the overlap says half."""
    g = mapped_room()
    fields = g.likelihood_fields(3)
    truth = np.array([0.4, -0.3, 0.2])
    pts = ring_scan(ROOM, truth)
    sc, ov = score_overlap(fields[0], pts, truth)
    far = pts + np.array([100.0, 0.0])  # a copy of the scan far outside the map
    sc2, ov2 = score_overlap(fields[0], np.vstack([pts, far]), truth)
    assert sc > 0.6 and ov > 0.9
    assert sc2 == pytest.approx(sc) and ov2 == pytest.approx(ov / 2)


def degraded_odometry_chi2(slam: Slam, n: int = 3000) -> np.ndarray:
    """Chi-square of n odometry increments drifted as the bench degrades them (carmen_bench.py: x 1.02 and 1 % + 2 mm
    noise on the translation, x 1.02, +0.3 deg bias and 0.005 rad + 2 % noise on the turn) against
    `slam.odometry_covariance`."""
    rng = np.random.default_rng(0)
    chi2 = []
    for _ in range(n):
        d, dth, heading = rng.uniform(0.05, 1.2), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)
        true = np.array([d * math.cos(heading), d * math.sin(heading), dth])
        noise = rng.normal(0.0, [0.01 * d + 0.002, 0.01 * d + 0.002, 0.005 + 0.02 * abs(dth)])
        odom = np.array([1.02 * true[0], 1.02 * true[1], 1.02 * dth + math.radians(0.3)]) + noise
        chi2.append(mahalanobis2(odom - true, slam.odometry_covariance(odom)))
    return np.array(chi2)


def test_odometry_covariance_fits_the_odometrys_real_error() -> None:
    """The gate and the matcher's prior use the odometry increment's covariance. Against increments drifted as the
    bench degrades them (carmen_bench.py: x 1.02 and 1 % + 2 mm noise on the translation, x 1.02, +0.3 deg bias and
    0.005 rad + 2 % noise on the turn), every real error passes the gate, and the covariance is not so wide that a
    0.2 m slide looks like odometry error: the mean chi-square stays above 0.3 (3 would be exact; the 5 cm / 0.05 rad
    floor this replaced gave 0.08), and a 0.2 m error on a 0.67 m step (intel's) is beyond 3 sigma."""
    slam = Slam()
    chi2 = degraded_odometry_chi2(slam)
    assert np.all(chi2 <= MatcherConfig().gate_chi2)
    assert chi2.mean() > 0.3
    step = np.array([0.67, 0.0, 0.0])
    assert math.sqrt(slam.odometry_covariance(step)[0, 0]) < 0.2 / 3


def test_odometry_heading_bias_is_learnt_and_kept_out_of_the_estimate() -> None:
    """Odometry turning 0.3 deg too far on every moving step (as the bench's degraded odometry does), driven back and
    forth in the room: the bias estimate converges on it (a wrong sign would make it run away) and the estimate's
    heading stays on the truth."""
    bias = math.radians(0.3)
    a = np.linspace(-math.pi, math.pi, 360, endpoint=False)

    def drive(cfg: SlamConfig) -> tuple[Slam, float]:
        slam = Slam(cfg)
        prev = 0.0
        odom = np.array([-1.2, -0.5, 0.0])
        worst = 0.0
        for k in range(160):
            x = -1.2 + 0.8 * (1 - math.cos(k * 0.08))  # back and forth, 0 to 6 cm a step
            truth = np.array([x, -0.5, 0.0])
            if k:
                odom = compose(odom, np.array([x - prev, 0.0, bias]))
            prev = x
            r = ROOM.raycast(truth[0], truth[1], a, 12.0)
            res = slam.process(0.2 * k, Scan(a, np.where(np.isfinite(r), r, 0.0)), odom)
            worst = max(worst, abs(res.pose[2]))
        return slam, worst

    slam, worst = drive(SlamConfig(loop_closure=False))
    assert slam.odom_yaw_bias == pytest.approx(bias, abs=0.3 * bias)
    assert math.degrees(worst) < 0.15


def test_match_far_from_the_prediction_is_gated() -> None:
    """A prediction 0.4 m off with an odometry covariance of 5 cm: the scan alone would pull the pose there only
    against the gate; the result is rejected and the prediction kept, while a loose prior lets it through."""
    g = mapped_room()
    fields = g.likelihood_fields(3)
    truth = np.array([0.4, -0.3, 0.2])
    pts = ring_scan(ROOM, truth)
    guess = truth + np.array([0.4, 0.0, 0.0])
    m = ScanMatcher(MatcherConfig(search_xy=0.6))
    tight = m.match(fields, pts, guess, prior_cov=np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2]))
    assert tight.rejected and np.allclose(tight.pose, guess)
    assert tight.covariance[0, 0] == pytest.approx(0.05 ** 2)
    loose = m.match(fields, pts, guess, prior_cov=np.diag([0.3 ** 2, 0.3 ** 2, 0.1 ** 2]))
    assert not loose.rejected and np.hypot(*(loose.pose[:2] - truth[:2])) < 0.03


def test_grid_growth_is_bounded() -> None:
    """A pose 10,000 km away (a corrupt log line) must not allocate terabytes: a clear error instead."""
    g = OccupancyGrid(0.05, size_m=4.0)
    with pytest.raises(MapTooLargeError, match="more than 100,000,000 cells"):
        g.integrate((1e7, 0.0), np.array([[1e7 + 1.0, 0.0]]))
    assert g.shape[0] * g.shape[1] < MAX_CELLS  # the grid was not grown


def test_map_files_round_trip(tmp_path: Path) -> None:
    g = mapped_room()
    yaml = save_map(g, tmp_path / "room.yaml")
    text = yaml.read_text()
    assert "image: room.pgm" in text and "resolution: 0.05" in text and "negate: 0" in text
    assert (tmp_path / "room.pgm").read_bytes().startswith(b"P5\n")
    back = load_map(yaml)
    assert back.shape == g.shape
    np.testing.assert_allclose(back.origin, g.origin)
    np.testing.assert_array_equal(back.occupied(), g.probability() > 0.65)
    np.testing.assert_array_equal(back.known(), (g.probability() > 0.65) | (g.probability() < 0.196))


def test_map_file_errors_are_clear(tmp_path: Path) -> None:
    (tmp_path / "a.yaml").write_text("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="missing.pgm: cannot read map image"):
        load_map(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text("image: b.pgm\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match=r"missing keys \['resolution'\]"):
        load_map(tmp_path / "b.yaml")
    (tmp_path / "c.pgm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    (tmp_path / "c.yaml").write_text("image: c.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="not a PGM image"):
        load_map(tmp_path / "c.yaml")


def test_bad_scan_is_rejected_with_a_clear_error() -> None:
    from assistloc_host.slam.mapper import Slam

    with pytest.raises(ValueError, match="equally long: angles \\(3,\\), ranges \\(2,\\)"):
        Slam().process(0.0, Scan(np.zeros(3), np.ones(2)), np.zeros(3))


def test_process_takes_time_first() -> None:
    """A scan passed where the time goes (the order before the API became time-first) is refused by name."""
    from assistloc_host.slam.localizer import Localizer
    from assistloc_host.slam.mapper import Slam

    scan = Scan(np.linspace(-1.0, 1.0, 20), np.ones(20))
    for tracker in (Slam(), Localizer(mapped_room(), np.zeros(3))):
        with pytest.raises(TypeError, match="t must be the scan's time in s, got Scan"):
            tracker.process(scan, np.zeros(3), 0.0)
        assert tracker.process(0.0, scan, np.zeros(3)).t == 0.0


def test_moved_obstacle_fades_from_the_slam_map() -> None:
    """A box stands in the room while the robot drives the first lap and is gone for the second: the map forgets
    it, and tracking stays good throughout."""
    from assistloc_host.slam.evaluation import Run, drive, run_slam
    from assistloc_host.slam.mapper import Slam

    box = Box(_O[0] - 0.5, _O[1] - 1.0, 0.4, 0.4)
    with_box = World(boxes=list(ROOM.boxes) + [box])
    lap = [(1.5, -1.3), (2.2, 0.0), (1.5, 1.4), (-2.0, 1.4), (-2.3, -0.2), (-1.0, -1.5)]
    t, truth, odom = drive(lap * 2, start=(-1.0, -1.5, 0.0))
    model = RPLidarA1Model(with_box, np.random.default_rng(8))
    pose_at = lambda ts: tuple(np.column_stack([np.interp(ts, t, truth[:, k]) for k in range(3)]).T)  # noqa: E731
    revs, t0 = [], 0.0
    while t0 < t[-1] - 0.2:
        model.world = with_box if t0 < t[-1] / 2 else ROOM
        revs.append(model.revolution(t0, pose_at))
        t0 = revs[-1].end_time
    run = Run(t, truth, odom, revs)
    slam = Slam()
    half = [r for r in revs if r.end_time < t[-1] / 2]
    run_slam(slam, Run(t, truth, odom, half))
    faces = np.array([[box.cx, box.cy - box.sy / 2 - 0.02], [box.cx + box.sx / 2 + 0.02, box.cy]])  # just outside
    face_cells = slam.grid.cell_of(faces)
    assert slam.grid.occupied()[face_cells[:, 1], face_cells[:, 0]].any()  # the box's faces are in the map
    run_slam(slam, Run(t, truth, odom, revs[len(half):]))
    assert not slam.grid.occupied()[face_cells[:, 1], face_cells[:, 0]].any()  # and faded once it is gone
    pos, _ = trajectory_errors(slam.trajectory(corrected=False), run)
    assert np.sqrt(np.mean(pos ** 2)) < 0.03 and pos.max() < 0.08  # a blip while the map still shows the box
