"""Scan-to-scan point-to-line ICP (Censi 2008's metric, Gauss-Newton, Huber-weighted) with its covariance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class IcpConfig:
    iterations: int = 8  # Gauss-Newton steps at most; from the odometry's guess it converges in 3-5
    max_gap: float = 0.25  # neighbours in beam order farther apart than this (m) span a depth jump: no line there
    pair_distance: float = 0.3  # a point pairs with its nearest neighbour within this (m) ...
    pair_distance_fine: float = 0.1  # ... and within this after the first steps (what does not overlap drops out)
    huber: float = 0.02  # residuals beyond this (m) are down-weighted (Huber): clutter, moved things, corners
    min_pairs: int = 60  # fewer paired points: no measurement
    min_share: float = 0.5  # and at least this share of the new scan's points paired
    tol: float = 5e-4  # a step below this (m, rad) ends the iterations
    # The weakest translation direction's information per unit weight (1 at a corner, 0 along a bare corridor) must
    # reach this: below, a few stray points hold that direction and the Hessian's covariance is not to be believed
    # (the pairwise judge's criterion, bench/slam_judge.py).
    min_constraint: float = 0.1


@dataclass
class IcpResult:
    pose: np.ndarray  # scan b's pose in scan a's frame
    covariance: np.ndarray  # of `pose`, additive errors in a's frame


def line_normals(pts: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals from each point's two neighbours in beam order, and which points have one (no depth jump)."""
    n = np.zeros_like(pts)
    ok = np.zeros(len(pts), bool)
    if len(pts) < 3:
        return n, ok
    t = pts[2:] - pts[:-2]
    length = np.hypot(t[:, 0], t[:, 1])
    good = (length > 1e-6) & (length < 2.0 * max_gap)
    ok[1:-1] = good
    n[1:-1][good] = np.column_stack([-t[good, 1], t[good, 0]]) / length[good, None]
    return n, ok


def point_to_line_icp(a: np.ndarray, b: np.ndarray, guess, config: IcpConfig | None = None) -> IcpResult | None:
    """Pose of scan b (points in beam order, own frame) in scan a's frame, minimising Σ ρ(nᵢᵀ(T(ξ) bⱼ - aᵢ))
    over nearest-neighbour pairs (Huber ρ), from `guess`. Covariance σ̂² H⁻¹: H = Σ wᵢ JᵢᵀJᵢ, the point-to-line
    Gauss-Newton information, σ̂² the measured weighted residual variance. None where too few points pair or the
    pairs leave a direction nearly unconstrained."""
    cfg = config or IcpConfig()
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    normals, ok = line_normals(a, cfg.max_gap)
    if ok.sum() < cfg.min_pairs or len(b) < cfg.min_pairs:
        return None
    a, normals = a[ok], normals[ok]
    tree = cKDTree(a)
    xi = np.array(guess, float)
    q = np.empty_like(b)
    need = max(cfg.min_pairs, cfg.min_share * len(b))
    for it in range(cfg.iterations):
        c, s = math.cos(xi[2]), math.sin(xi[2])
        q[:, 0] = xi[0] + c * b[:, 0] - s * b[:, 1]
        q[:, 1] = xi[1] + s * b[:, 0] + c * b[:, 1]
        d, idx = tree.query(q, distance_upper_bound=cfg.pair_distance if it < 2 else cfg.pair_distance_fine)
        m = d < math.inf
        if m.sum() < need:
            return None
        i = idx[m]
        nn = normals[i]
        r = np.einsum("ij,ij->i", nn, q[m] - a[i])
        # d(T(xi) b)/d(yaw) = (q - t) turned by 90 degrees
        jac = np.empty((len(i), 3))
        jac[:, :2] = nn
        jac[:, 2] = nn[:, 1] * (q[m, 0] - xi[0]) - nn[:, 0] * (q[m, 1] - xi[1])
        w = 1.0 / np.maximum(1.0, np.abs(r) / cfg.huber)
        jw = jac * w[:, None]
        h = jw.T @ jac
        try:
            step = -np.linalg.solve(h, jw.T @ r)
        except np.linalg.LinAlgError:
            return None
        xi += step
        if max(abs(step[0]), abs(step[1]), abs(step[2])) < cfg.tol:
            break
    if np.linalg.eigvalsh(h[:2, :2])[0] < cfg.min_constraint * float(w.sum()):
        return None
    r = r + jac @ step  # the residuals at the final pose, to first order
    sigma2 = float(np.sum(w * r * r) / max(float(w.sum()) - 3.0, 1.0))
    try:
        cov = sigma2 * np.linalg.inv(h)
    except np.linalg.LinAlgError:
        return None
    return IcpResult(xi, 0.5 * (cov + cov.T))
