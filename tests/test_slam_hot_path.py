"""The SLAM hot path (grid update, field sampling and values, Gauss-Newton, correlative search) against references written from their
definitions, point by point: the vectorised versions must give the same numbers to the bit, or a SLAM run's
trajectory changes."""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.geometry import transform_points, wrap
from assistloc_host.slam.grid import LikelihoodField, OccupancyGrid, _field_of, incidence_sin
from assistloc_host.slam.mapper import balanced_runs, supporting_keyframe
from assistloc_host.slam.matcher import (MatcherConfig, correlative_search, gauss_newton, prior_information,
                                         scan_information)

# A room with a block and a post, off the cell lattice.
ROOM = World(boxes=[Box(0.013 + b.cx, 0.021 + b.cy, b.sx, b.sy, b.yaw) for b in (
    Box(0, 2.05, 6.1, 0.1), Box(0, -2.05, 6.1, 0.1), Box(3.05, 0, 0.1, 4.1), Box(-3.05, 0, 0.1, 4.1),
    Box(1.5, 1.0, 1.0, 0.4), Box(-1.8, -1.2, 0.3, 0.3, 0.4))])


def scan_hits(pose, n: int = 360, seed: int = 0) -> np.ndarray:
    """Map-frame hits of a noisy scan from pose, in scan order."""
    a = np.linspace(-math.pi, math.pi, n, endpoint=False)
    r = ROOM.raycast(pose[0], pose[1], pose[2] + a, 12.0) + 0.01 * np.random.default_rng(seed).standard_normal(n)
    ok = np.isfinite(r)
    return transform_points(pose, np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])]))


def ref_integrate(g: OccupancyGrid, sensor, hits: np.ndarray):
    """The inverse sensor model from its definition, one sample at a time: ray i is sampled at k·0.7·res
    (k < n_i = ⌊(L_i - margin_i) / step⌋) and those cells are free, the hits and the points filling gaps under 0.25 m
    between consecutive hits (at k / ⌈gap / (res/2)⌉ of the way) occupied; each cell gets one update per scan, a hit
    winning over a pass; log-odds clamped. margin_i = 1.5·res / sin(incidence) within [res, 20·res] (res in a scan of
    under three hits). Returns the box of the cells whose occupancy flipped and the window."""
    sx, sy = float(sensor[0]), float(sensor[1])
    lo, hi = hits.min(axis=0), hits.max(axis=0)
    g.ensure_contains(min(lo[0], sx) - 0.5, min(lo[1], sy) - 0.5, max(hi[0], sx) + 0.5, max(hi[1], sy) + 0.5)
    res, step = g.resolution, g.resolution * 0.7
    ox, oy = float(g.origin[0]), float(g.origin[1])
    d = hits - np.array([sx, sy])
    length = np.hypot(d[:, 0], d[:, 1])
    sin_inc = np.nan_to_num(incidence_sin(hits, d, length), nan=1.0)  # unknown surface: head-on
    margin = np.minimum(1.5 * res / np.maximum(sin_inc, 1e-3), 20 * res).clip(min=res) if len(hits) >= 3 else [res] * 2
    free = set()
    for i in range(len(hits)):
        n = max(int((float(length[i]) - float(margin[i])) / step), 0)
        for k in range(n):
            f = k * step / max(float(length[i]), 1e-9)
            free.add((math.floor((float(d[i, 1]) * f + sy - oy) / res), math.floor((float(d[i, 0]) * f + sx - ox) / res)))
    occupied = list(hits)
    gap = np.hypot(*(hits[1:] - hits[:-1]).T)
    for i in range(len(hits) - 1):
        if res * 0.5 < gap[i] < 0.25:
            n = math.ceil(float(gap[i]) / (res * 0.5))
            occupied += [(hits[i + 1] - hits[i]) * (k / n) + hits[i] for k in range(n)]
    hit = {(math.floor((float(p[1]) - oy) / res), math.floor((float(p[0]) - ox) / res)) for p in occupied}
    flipped = []
    for cell in free | hit:
        before = g.logodds[cell] > 0
        g.logodds[cell] = np.clip(g.logodds[cell] + np.float32(g.l_occ if cell in hit else g.l_free), -g.clamp, g.clamp)
        if (g.logodds[cell] > 0) != before:
            flipped.append(cell)
    rows, cols = zip(*(free | hit))
    window = (min(rows), min(cols), max(rows) + 1, max(cols) + 1)
    if not flipped:
        return None, window
    fr, fc = zip(*flipped)
    return (min(fr), min(fc), max(fr) + 1, max(fc) + 1), window


def test_integrate_equals_the_sample_by_sample_definition() -> None:
    """Several scans into one grid (it grows, cells flip both ways, the clamp is reached): the same log-odds to the
    bit, the same box of flipped cells (what the fields are recomputed around) and the same observed window."""
    g = OccupancyGrid(0.05, size_m=2.0)
    g.likelihood_fields()  # fields exist, so the flipped cells are tracked
    ref = copy.deepcopy(g)
    grew_at = []
    poses = [(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3), (0.4, -1.1, 2.0)] * 3 + [(2.2, 1.5, -1.0)]
    for k, pose in enumerate(poses):
        hits = scan_hits(pose, seed=k)
        g._dirty = g._seen = ref._dirty = ref._seen = None
        shape = g.shape
        g.integrate(pose[:2], hits)
        flipped, window = ref_integrate(ref, pose[:2], hits)
        assert g.shape == ref.shape and np.array_equal(g.origin, ref.origin)
        assert np.array_equal(g.logodds, ref.logodds), f"scan {k}: log-odds differ"
        grew = g.shape != shape  # the fields are carried over: the boxes move with the cells
        assert g._dirty == flipped and g._seen == window, f"scan {k}"
        grew_at += [k] * grew
    assert grew_at[0] == 0 and len(grew_at) < len(poses)  # grown at the first scan, flips tracked at others
    assert (g.logodds == g.clamp).any() and (g.logodds == -g.clamp).any()
    assert g.logodds.strides[1] == g.logodds.itemsize  # rows contiguous: updated through a flat view of them


def test_fields_carried_over_growth_equal_fields_made_anew() -> None:
    """Growth on every side, by pads aligned with the coarse levels' blocks (4 cells) and not, with changes pending
    (a scan integrated since the fields were made) and after scans that grow the grid themselves: the fields carried
    over (padded, their old border redone; a misaligned level recomputed) and the known mask are those made from
    scratch over the grown log-odds, to the bit, at every level."""
    def check(g: OccupancyGrid, what: str) -> None:
        fresh = OccupancyGrid.from_logodds(g.logodds, g.resolution, g.origin).likelihood_fields()
        for a, b in zip(g.likelihood_fields(), fresh, strict=True):
            assert np.array_equal(a.field, b.field) and np.array_equal(a.known, b.known), what
            assert np.array_equal(a.origin, b.origin) and a.cell == b.cell and a.known_cell == b.known_cell

    g = OccupancyGrid(0.05, size_m=2.0)
    res, pads = g.resolution, set()
    poses = [(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3), (0.4, -1.1, 2.0), (2.2, 1.5, -1.0), (-2.4, -1.6, 1.0),
             (1.0, -1.8, -2.5), (-2.2, 1.7, 0.7), (0.3, 0.2, 1.4)]
    for k, (pose, extra) in enumerate(zip(poses, [4, 1, 2, 3, 2, 8, 5, 6])):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
        origin = g.origin.copy()
        rows, cols = g.shape
        x1, y1 = origin + np.array([cols, rows]) * res
        # a wall as near the side about to grow as a scan can map (0.5 m), whose field reaches into the new margin
        side, along = k % 4, np.linspace(-0.3, 0.3, 13)
        at = [origin[0] + 0.52, origin[1] + 0.52, x1 - 0.52, y1 - 0.52][side]
        mid = (origin + np.array([x1, y1])) / 2
        wall = np.column_stack([np.full(13, at), mid[1] + along] if side % 2 == 0
                               else [mid[0] + along, np.full(13, at)])
        sensor = mid.copy()
        sensor[side % 2] = at + (1.0 if side < 2 else -1.0)
        g.integrate(sensor, wall)
        g.likelihood_fields()  # the wall is in the fields, not pending, when its side grows
        g.integrate(pose[:2], scan_hits(pose, seed=k + 20))  # pending then
        box = [origin[0] + 1.0, origin[1] + 1.0, x1 - 1.0, y1 - 1.0]
        box[k % 4] = [*origin, x1, y1][k % 4] + (extra - 0.5) * res * (1 if k % 4 > 1 else -1)  # `extra` cells out
        g.ensure_contains(*box)
        pads.update(int(p % 4 == 0) for p in np.rint((origin - g.origin) / res).astype(int) if p)
        check(g, f"grown {k}")
        g.integrate(pose[:2], scan_hits(pose, seed=k + 10))
        check(g, f"scan {k}")
    assert pads == {0, 1}  # aligned and misaligned pads on the left or below


def ref_sample(fld: LikelihoodField, x: float, y: float) -> tuple[float, float, float]:
    """Bilinear value and gradient at (x, y) from the four cell centres around it; 0 off the field."""
    u = (x - fld.origin[0]) / fld.cell - 0.5
    v = (y - fld.origin[1]) / fld.cell - 0.5
    j, i = math.floor(u), math.floor(v)
    rows, cols = fld.field.shape
    if not (0 <= j < cols - 1 and 0 <= i < rows - 1):
        return 0.0, 0.0, 0.0
    fu, fv = u - j, v - i
    m00, m01, m10, m11 = (float(fld.field[a, b]) for a, b in ((i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1)))
    val = (1 - fv) * ((1 - fu) * m00 + fu * m01) + fv * ((1 - fu) * m10 + fu * m11)
    gx = ((1 - fv) * (m01 - m00) + fv * (m11 - m10)) / fld.cell
    gy = ((1 - fu) * (m10 - m00) + fu * (m11 - m01)) / fld.cell
    return val, gx, gy


@pytest.mark.parametrize("factor", [1, 2])
def test_sample_and_observed_equal_their_definition(factor: int) -> None:
    """On a field given as a strided view (it is read by flat index) and points inside, on the last cells and off
    the map on every side: value, gradient and the known mask as the per-point definition has them, to the bit."""
    rng = np.random.default_rng(factor)
    field = rng.uniform(0, 1, (30, 50))[:, 5:45:1].T  # not C-contiguous
    known = rng.uniform(0, 1, (40 * factor, 30 * factor)) < 0.7
    fld = LikelihoodField(field, 0.1 * factor, (-1.3, 0.7), known, factor)
    span = np.array([field.shape[1], field.shape[0]]) * fld.cell
    for pts in (rng.uniform(0.2, span - 0.2, (200, 2)) + fld.origin,  # all inside: the unmasked path
                rng.uniform(-0.3, span + 0.3, (300, 2)) + fld.origin):  # some off the map
        val, gx, gy = fld.sample(pts)
        ref = np.array([ref_sample(fld, x, y) for x, y in pts])
        assert np.array_equal(np.column_stack([val, gx, gy]), ref)
        cells = np.floor((pts - fld.origin) / fld.known_cell).astype(int)
        inside = (cells >= 0).all(axis=1) & (cells[:, 0] < known.shape[1]) & (cells[:, 1] < known.shape[0])
        want = [bool(ok and known[c[1], c[0]]) for c, ok in zip(cells, inside)]
        assert fld.observed(pts).tolist() == want
    assert not inside.all() and inside.any()


def test_correlative_search_equals_scoring_every_pose() -> None:
    """The best pose of the window and its score are those of scoring each lattice pose directly (mean field value
    of the points' cells, 0 off the field), and the runner-up the best farther than the exclusion radius."""
    g = OccupancyGrid(0.05, size_m=8.0)
    for k, pose in enumerate([(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3)]):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
    fld = g.likelihood_fields()[1]
    true = np.array([0.3, -0.2, 0.1])
    pts = transform_points(np.array([-true[0], -true[1], 0.0]), scan_hits(true, 120, seed=5))
    pts = transform_points(np.array([0.0, 0.0, -true[2]]), pts)  # in the robot frame at `true`
    guess = true + np.array([0.12, -0.08, 0.03])
    pose, best, runner_up = correlative_search(fld, pts, guess, 0.3, 0.06, exclusion=0.15)
    cell = fld.cell
    dth = math.atan2(cell, max(float(np.hypot(pts[:, 0], pts[:, 1]).max()), cell))
    k = int(math.ceil(0.3 / cell))
    scores = {}
    for a in range(-int(math.ceil(0.06 / dth)), int(math.ceil(0.06 / dth)) + 1):
        th = guess[2] + dth * a
        c, s = math.cos(th), math.sin(th)
        wx = guess[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = guess[1] + s * pts[:, 0] + c * pts[:, 1]
        j0 = np.floor((wx - fld.origin[0]) / cell).astype(int)
        i0 = np.floor((wy - fld.origin[1]) / cell).astype(int)
        for di in range(-k, k + 1):
            for dj in range(-k, k + 1):
                i, j = i0 + di, j0 + dj
                ok = (i >= 0) & (j >= 0) & (i < fld.field.shape[0]) & (j < fld.field.shape[1])
                scores[(a, di, dj)] = fld.field[i[ok], j[ok]].sum() / len(pts)
    (a, di, dj), top = max(scores.items(), key=lambda kv: kv[1])
    assert best == pytest.approx(top, abs=1e-12)
    assert pose == pytest.approx([guess[0] + dj * cell, guess[1] + di * cell, guess[2] + dth * a], abs=1e-12)
    far = max(v for (_, i, j), v in scores.items() if math.hypot(i - di, j - dj) * cell > 0.15)
    assert runner_up == pytest.approx(far, abs=1e-12)
    assert math.hypot(pose[0] - true[0], pose[1] - true[1]) < 0.1  # and it found the place


def test_integrate_many_equals_one_scan_after_the_other() -> None:
    """Scans sampled together give the grid integrate() gives one by one: with growth in the middle of the batch
    (what follows is checked against the grown grid), scans of one, two and no hits, and float32 hits between
    float64 ones (never sampled together, their arithmetic differs)."""
    rng = np.random.default_rng(3)
    poses = [(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3), (0.4, -1.1, 2.0), (2.2, 1.5, -1.0), (0.1, 0.2, 0.5)]
    scans = [(pose[:2], scan_hits(pose, seed=k)) for k, pose in enumerate(poses)]
    scans[1] = (scans[1][0], scans[1][1][:1])
    scans[2] = (scans[2][0], scans[2][1][:2])
    scans.insert(3, ((0.0, 0.0), np.zeros((0, 2))))
    scans.insert(4, ((9.0, 9.0), np.array([[9.5, 9.2], [9.6, 9.3], [9.7, 9.3]])))  # outside: the grid grows
    scans.insert(5, (scans[0][0], scans[0][1].astype(np.float32)))
    scans.append(((0.3, 0.1), scans[0][1] + rng.normal(0, 0.01, scans[0][1].shape)))
    one, many = OccupancyGrid(0.05, size_m=8.0), OccupancyGrid(0.05, size_m=8.0)
    for g in (one, many):
        g.likelihood_fields()
    for sensor, hits in scans:
        one.integrate(sensor, hits)
    many.integrate_many(scans)
    assert many.shape == one.shape and one.shape != (160, 160) and np.array_equal(many.origin, one.origin)
    assert np.array_equal(many.logodds, one.logodds) and many.version == one.version
    assert many._dirty == one._dirty and many._seen == one._seen
    tail = OccupancyGrid(0.05, size_m=30.0)  # no growth: all in one batch
    tail.likelihood_fields()
    ref = copy.deepcopy(tail)
    tail.integrate_many(scans[6:] + scans[:1])
    for sensor, hits in scans[6:] + scans[:1]:
        ref.integrate(sensor, hits)
    assert np.array_equal(tail.logodds, ref.logodds) and tail._dirty == ref._dirty and tail._seen == ref._seen


def test_supporting_keyframe_counts_as_set_by_set() -> None:
    """The hit set sharing the most cells with the scan, against counting the scan's points in each set's cells one
    set at a time (np.isin): points in one cell each counted, empty sets, ties to the first, no hits at all."""
    rng = np.random.default_rng(5)

    def keys(xy: np.ndarray, cell: float) -> np.ndarray:
        c = np.floor(xy / cell).astype(np.int64)
        return c[:, 0] * (1 << 32) + c[:, 1]

    for trial in range(200):
        base = rng.uniform(-4, 4, (150, 2))
        hits = [base[rng.random(150) < rng.uniform(0.0, 0.9)] + rng.normal(0, rng.uniform(0, 0.2), 2)
                for _ in range(int(rng.integers(1, 11)))]
        if trial % 7 == 0:
            hits[int(rng.integers(len(hits)))] = np.zeros((0, 2))
        if trial % 5 == 0:
            hits.append(hits[0].copy())  # a tie with the first set
        scan = base[rng.random(150) < 0.6] + rng.normal(0, 0.02, 2)
        ref = int(np.argmax([np.isin(keys(scan, 0.1), keys(h, 0.1)).sum() for h in hits]))
        assert supporting_keyframe(scan, hits, 0.1) == ref
    assert supporting_keyframe(np.ones((3, 2)), [np.zeros((0, 2)), np.zeros((0, 2))], 0.1) == 0


def test_balanced_runs_split_in_order_into_the_least_largest_cost() -> None:
    """balanced_runs: `parts` consecutive non-empty runs covering every item once whose largest run cost (the
    last's with what it carries besides) is the least of all such splits (every split tried, up to 10 items), and
    on skewed costs (a few keyframes with long rays) lower than equal counts give."""
    rng = np.random.default_rng(4)
    for _ in range(150):
        n = int(rng.integers(1, 11))
        parts = int(rng.integers(1, n + 1))
        cost = rng.lognormal(0.0, 1.0, n)
        last = float(rng.choice([0.0, rng.uniform(0.0, 3.0)]))  # what the last run carries besides
        runs = balanced_runs(cost, parts, last)
        assert len(runs) == parts and min(runs) >= 1 and sum(runs) == n
        run_cost = np.diff(np.r_[0.0, np.cumsum(cost)[np.cumsum(runs) - 1]]) + np.r_[np.zeros(parts - 1), last]
        least = min(max(cost[a:b].sum() + last * (b == n) for a, b in zip((0, *cuts), (*cuts, n)))
                    for cuts in itertools.combinations(range(1, n), parts - 1))
        assert run_cost.max() <= least * (1 + 1e-6)
    cost = np.r_[np.full(30, 3.0), np.full(30, 1.0)]  # the first 30 cost thrice the rest
    assert balanced_runs(cost, 2) == [20, 40]  # 60 and 60, where 30 and 30 keyframes cost 90 and 30
    assert balanced_runs(np.array([1.0, 1.0, 100.0]), 3) == [1, 1, 1]


def ref_known(fld: LikelihoodField, x: float, y: float) -> bool:
    """The known mask at (x, y): the fine cell holding it observed; False off the mask."""
    j, i = math.floor((x - fld.origin[0]) / fld.known_cell), math.floor((y - fld.origin[1]) / fld.known_cell)
    rows, cols = fld.known.shape
    return bool(0 <= j < cols and 0 <= i < rows and fld.known[i, j])


def ref_gauss_newton(fields, pts, guess, cfg, prior=None, prior_info=None):
    """gauss_newton written out: per iteration the points at ξ, each one's field value, gradient and known flag from
    the per-point definitions, the Jacobian stacked from its columns, H and g over the known points."""
    xi = np.array(guess, float)
    w_scan = 1.0 / cfg.residual_sigma ** 2
    h = np.eye(3)
    for level, iters in zip(range(len(fields) - 1, -1, -1), cfg.iterations[-len(fields):]):
        fld = fields[level]
        for _ in range(iters):
            c, s = math.cos(xi[2]), math.sin(xi[2])
            wx = xi[0] + c * pts[:, 0] - s * pts[:, 1]
            wy = xi[1] + s * pts[:, 0] + c * pts[:, 1]
            m, gx, gy = np.array([ref_sample(fld, a, b) for a, b in zip(wx, wy)]).T
            seen = np.array([ref_known(fld, a, b) for a, b in zip(wx, wy)])
            dth = gx * (-s * pts[:, 0] - c * pts[:, 1]) + gy * (c * pts[:, 0] - s * pts[:, 1])
            jac, r = np.column_stack([gx, gy, dth])[seen], (1.0 - m)[seen]
            h = w_scan * (jac.T @ jac)
            g = w_scan * (jac.T @ r)
            if prior is not None:
                d = prior - xi
                d[2] = wrap(d[2])
                h = h + prior_info
                g = g + prior_info @ d
            step = np.linalg.solve(h + 1e-9 * np.eye(3), g)
            xi = xi + step
            xi[2] = wrap(xi[2])
            if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-4:
                break
    return xi, h


@pytest.mark.parametrize("offset", [(0.05, -0.04, 0.03), (1.2, 0.3, 0.2)])
def test_gauss_newton_and_scan_information_equal_their_definition(offset) -> None:
    """The matcher's Gauss-Newton (Jacobian written in place, value and known mask from one call) gives the pose and
    information of the written-out iteration to the bit, with and without the prior, on a scan that lies partly
    outside the known map (the second guess also partly off the grid); scan_information too."""
    g = OccupancyGrid(0.05, size_m=6.0)
    for k, pose in enumerate([(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3)]):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
    fields = g.likelihood_fields()
    true = np.array([0.3, -0.2, 0.1])
    pts = transform_points(np.array([0.0, 0.0, -true[2]]),
                           scan_hits(true, 180, seed=5) - true[:2])  # in the robot frame at `true`
    pts = np.vstack([pts, [[4.0, 3.5], [-3.9, 0.2]]])  # beyond the mapped room
    guess = true + np.array(offset)
    cfg = MatcherConfig()
    info = np.diag([400.0, 400.0, 400.0])
    for prior in (None, guess):
        got = gauss_newton(fields, pts, guess, cfg, prior, info if prior is not None else None)
        want = ref_gauss_newton(fields, pts, guess, cfg, prior, info if prior is not None else prior_information(cfg))
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    seen_all = [ref_known(fields[1], *p) for p in transform_points(guess, pts)]
    assert not all(seen_all) and any(seen_all)
    wxy = transform_points(guess, pts)
    c, s = math.cos(guess[2]), math.sin(guess[2])
    m, gx, gy = np.array([ref_sample(fields[1], a, b) for a, b in wxy]).T
    dth = gx * (-s * pts[:, 0] - c * pts[:, 1]) + gy * (c * pts[:, 0] - s * pts[:, 1])
    jac = np.column_stack([gx, gy, dth])[np.array(seen_all)]
    assert np.array_equal(scan_information(fields[1], pts, guess, cfg), (jac.T @ jac) / cfg.residual_sigma ** 2)


def test_field_equals_the_nearest_occupied_cell_definition() -> None:
    """_field_of: exp(-d²/2) of the distance (in cells) to the nearest occupied cell within the reach, 0 beyond,
    cell by cell to the bit, on rasters with occupied cells on the borders, clustered and none."""
    rng = np.random.default_rng(3)
    for shape, p in (((23, 31), 0.04), ((9, 7), 0.3), ((5, 6), 0.0), ((1, 12), 0.2)):
        occ = rng.uniform(size=shape) < p
        occ[0, 0] = occ[-1, -1] = p > 0
        got = _field_of(occ, 0.1)
        want = np.zeros(shape)
        oi, oj = np.nonzero(occ)
        for i in range(shape[0]):
            for j in range(shape[1]):
                n = (oi - i) ** 2 + (oj - j) ** 2
                n = n[n <= 9]
                if len(n):
                    want[i, j] = np.exp(-0.5 * np.sqrt(float(n.min())) ** 2)
        assert np.array_equal(got, want), shape
