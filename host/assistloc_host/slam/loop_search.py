"""Place recognition's correlative search by branch and bound over translations, for windows too large to search
exhaustively within a scan's budget.

The lattice and the score are those of `matcher.correlative_search` (translations on the field's cells, rotations at
the step that moves the farthest point by a cell, score = mean field value of the points). A node of 2^h x 2^h
translations at one rotation is bounded above by the sum, over the points, of each point's maximum over the block:
the field max-pooled over 2^h x 2^h cells (the multi-resolution search of Olson, ICRA 2009; the precomputed grids of
Hess et al., ICRA 2016). Nodes whose bound falls below the best pose's score minus `margin` are pruned, so the best
pose is exact, and so is whether any pose farther than `exclusion` from it scores within `margin` of it (the aliasing
test of place recognition): such a pose's ancestors all bound at least its score and are never pruned.
"""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.geometry import wrap
from assistloc_host.slam.grid import LikelihoodField


def window_lattice(cell: float, rmax: float, half_xy: float, half_yaw: float) -> tuple[float, int, int]:
    """(rotation step, rotations either side, translation cells either side) of a search window."""
    dth = math.atan2(cell, max(rmax, cell))
    return dth, int(math.ceil(half_yaw / dth)), int(math.ceil(half_xy / cell))


def window_poses(cell: float, rmax: float, half_xy: float, half_yaw: float) -> int:
    """How many poses the window holds."""
    _, n_th, k = window_lattice(cell, rmax, half_xy, half_yaw)
    return (2 * n_th + 1) * (2 * k + 1) ** 2


def _max_pooled(f: np.ndarray, levels: int) -> list[np.ndarray]:
    """f and, for h = 1..levels, M_h[i, j] = max of f[i:i + 2^h, j:j + 2^h] (zero beyond f)."""
    out = [f]
    for h in range(1, levels + 1):
        prev, d = out[-1], 1 << (h - 1)
        m = prev.copy()
        m[:-d, :] = np.maximum(m[:-d, :], prev[d:, :])
        m2 = m.copy()
        m2[:, :-d] = np.maximum(m2[:, :-d], m[:, d:])
        out.append(m2)
    return out


def branch_and_bound_search(field: LikelihoodField, pts: np.ndarray, center: np.ndarray, half_xy: float,
                            half_yaw: float, exclusion: float = 0.3, margin: float = 0.03
                            ) -> tuple[np.ndarray, float, float]:
    """The window's best pose and score, and a runner-up score: the best farther than `exclusion` (m) from it when
    that is within `margin` of the best (exact), else some score below best - margin."""
    center = np.asarray(center, float)
    if len(pts) == 0:
        return center.copy(), 0.0, 0.0
    cell = field.cell
    dth, n_th, k = window_lattice(cell, float(np.hypot(pts[:, 0], pts[:, 1]).max()), half_xy, half_yaw)
    depth = max(0, int(math.floor(math.log2((2 * k + 1) / 4.0)))) if k > 1 else 0
    stride = 1 << depth
    pad = 2 * (k + stride) + 1
    pooled = [m.ravel() for m in _max_pooled(np.pad(field.field, pad), depth)]
    rows, width = field.field.shape[0] + 2 * pad, field.field.shape[1] + 2 * pad
    thetas = center[2] + dth * np.arange(-n_th, n_th + 1)
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    wx = center[0] + c * pts[:, 0] - s * pts[:, 1]
    wy = center[1] + s * pts[:, 0] + c * pts[:, 1]
    j = np.floor((wx - field.origin[0]) / cell).astype(np.int64) + pad
    i = np.floor((wy - field.origin[1]) / cell).astype(np.int64) + pad
    # the points correlative_search keeps (at most a cell outside the field); the others read cell (k, k), whose
    # whole reach lies in the zero padding
    valid = (j >= pad - 1) & (i >= pad - 1) & (j <= width - pad) & (i <= rows - pad)
    base = np.where(valid, i * width + j, k * width + k)
    n_pts = len(pts)

    def bounds(h: int, th: np.ndarray, oy: np.ndarray, ox: np.ndarray) -> np.ndarray:
        out = np.empty(len(th))
        for a in range(0, len(th), 2048):  # bounded temporaries
            z = slice(a, a + 2048)
            out[z] = pooled[h][base[th[z]] + (oy[z] * width + ox[z])[:, None]].sum(axis=1)
        return out / n_pts

    def children(h: int, th, oy, ox):
        d = 1 << (h - 1)
        th, oy, ox = (np.repeat(a, 4) for a in (th, oy, ox))
        oy = oy + np.tile([0, 0, d, d], len(oy) // 4)
        ox = ox + np.tile([0, d, 0, d], len(ox) // 4)
        keep = (oy <= k) & (ox <= k)
        return th[keep], oy[keep], ox[keep]

    top = np.arange(-k, k + 1, stride)
    top_nodes = tuple(a.ravel() for a in np.meshgrid(np.arange(len(thetas)), top, top, indexing="ij"))
    top_bounds = bounds(depth, *top_nodes)

    def leaves(floor: float, strict: bool = False):
        """The window's poses whose score may reach `floor` (exceed it if strict), with their scores."""
        (th, oy, ox), b = top_nodes, top_bounds
        for h in range(depth, -1, -1):
            keep = b > floor if strict else b >= floor
            th, oy, ox, b = th[keep], oy[keep], ox[keep], b[keep]
            if h:
                th, oy, ox = children(h, th, oy, ox)
                b = bounds(h - 1, th, oy, ox)
        return th, oy, ox, b

    greedy, lower = None, -1.0  # a greedy descent from the best few top nodes: a pose, its score a lower bound
    for n in np.argsort(-top_bounds)[:16]:
        node = tuple(a[n:n + 1] for a in top_nodes)
        for h in range(depth, 0, -1):
            node = children(h, *node)
            m = int(np.argmax(bounds(h - 1, *node)))
            node = tuple(a[m:m + 1] for a in node)
        score = float(bounds(0, *node)[0])
        if score > lower:
            greedy, lower = (*node, np.array([score])), score
    if lower >= margin:
        th, oy, ox, b = leaves(lower - margin)
        low = False
    else:  # every far pose is within the margin of a best below it (scores are >= 0): only the best is needed
        th, oy, ox, b = (np.r_[g, f] for g, f in zip(greedy, leaves(lower, strict=True)))
        low = b.max() < margin
        if not low:
            th, oy, ox, b = leaves(float(b.max()) - margin)
    n = int(np.argmax(b))
    far = np.hypot(oy - oy[n], ox - ox[n]) * cell > exclusion
    runner_up = float(b[far].max()) if far.any() else (0.0 if low else float(b[n]) - margin - 1e-9)
    pose = np.array([center[0] + ox[n] * cell, center[1] + oy[n] * cell, wrap(thetas[th[n]])])
    return pose, float(b[n]), runner_up
