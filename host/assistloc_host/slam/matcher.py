"""Scan-to-map matching: multi-resolution Gauss-Newton on likelihood fields, correlative search as fallback."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.slam.geometry import transform_points, wrap
from assistloc_host.slam.grid import LikelihoodField


@dataclass
class MatchResult:
    pose: np.ndarray  # (x, y, yaw) in the map frame
    covariance: np.ndarray  # 3 x 3
    score: float  # mean field value of the points at the finest level, 0..1
    fallback: bool  # the correlative search was used


@dataclass
class MatcherConfig:
    iterations: tuple[int, ...] = (4, 4, 6)  # Gauss-Newton steps per level, coarsest first
    residual_sigma: float = 0.25  # spread of 1 - M per point, scales the scan information
    prior_sigma_xy: float = 0.05  # odometry prediction prior (m)
    prior_sigma_yaw: float = 0.05  # (rad)
    min_score: float = 0.45  # below this the match is poor and the correlative search runs
    search_xy: float = 0.5  # correlative window half-width (m)
    search_yaw: float = 0.35  # (rad)
    search_points: int = 180  # points used by the correlative search


def gauss_newton(fields: list[LikelihoodField], pts: np.ndarray, guess: np.ndarray, cfg: MatcherConfig,
                 prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Minimise Σ(1 - M(T(ξ)p))² + prior, coarse level to fine; returns pose and the information matrix H."""
    xi = np.array(guess, float)
    w_scan = 1.0 / cfg.residual_sigma ** 2
    p_info = np.diag([cfg.prior_sigma_xy ** -2, cfg.prior_sigma_xy ** -2, cfg.prior_sigma_yaw ** -2])
    iters = cfg.iterations[-len(fields):]
    h = np.eye(3)
    for level in range(len(fields) - 1, -1, -1):
        field = fields[level]
        for _ in range(iters[len(fields) - 1 - level]):
            c, s = math.cos(xi[2]), math.sin(xi[2])
            wx = xi[0] + c * pts[:, 0] - s * pts[:, 1]
            wy = xi[1] + s * pts[:, 0] + c * pts[:, 1]
            wxy = np.column_stack([wx, wy])
            m, gx, gy = field.sample(wxy)
            dth = gx * (-s * pts[:, 0] - c * pts[:, 1]) + gy * (c * pts[:, 0] - s * pts[:, 1])
            seen = field.observed(wxy)
            jac = np.column_stack([gx, gy, dth])[seen]
            r = (1.0 - m)[seen]
            h = w_scan * (jac.T @ jac)
            g = w_scan * (jac.T @ r)
            if prior is not None:
                d = prior - xi
                d[2] = wrap(d[2])
                h = h + p_info
                g = g + p_info @ d
            try:
                step = np.linalg.solve(h + 1e-9 * np.eye(3), g)
            except np.linalg.LinAlgError:
                break
            xi = xi + step
            xi[2] = wrap(xi[2])
            if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-4:
                break
    return xi, h


def scan_information(field: LikelihoodField, pts: np.ndarray, pose, cfg: MatcherConfig) -> np.ndarray:
    """Gauss-Newton information JᵀJ/σ² of the scan at pose on one field (no prior)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wxy = transform_points(pose, pts)
    _, gx, gy = field.sample(wxy)
    dth = gx * (-s * pts[:, 0] - c * pts[:, 1]) + gy * (c * pts[:, 0] - s * pts[:, 1])
    jac = np.column_stack([gx, gy, dth])[field.observed(wxy)]
    return (jac.T @ jac) / cfg.residual_sigma ** 2


def score(field: LikelihoodField, pts: np.ndarray, pose) -> float:
    """Mean field value of the scan points placed at pose."""
    if len(pts) == 0:
        return 0.0
    return float(field.sample(transform_points(pose, pts))[0].mean())


def correlative_search(field: LikelihoodField, pts: np.ndarray, center: np.ndarray, half_xy: float,
                       half_yaw: float, exclusion: float = 0.3) -> tuple[np.ndarray, float, float]:
    """Exhaustive search over a (x, y, yaw) window on one field: translations on the field's cell lattice,
    rotations at the step that moves the farthest point by one cell.

    Returns the best pose, its mean score, and the best score found farther than `exclusion` (m) from it (the
    runner-up: close to the best when the place is ambiguous, e.g. along a featureless corridor).
    """
    if len(pts) == 0:
        return np.array(center, float), 0.0, 0.0
    cell = field.cell
    rmax = max(float(np.hypot(pts[:, 0], pts[:, 1]).max()), cell)
    dth = math.atan2(cell, rmax)
    n_th = int(math.ceil(half_yaw / dth))
    k = int(math.ceil(half_xy / cell))
    f = np.pad(field.field, k + 1)
    offs = np.arange(-k, k + 1)
    thetas = center[2] + dth * np.arange(-n_th, n_th + 1)
    volume = np.zeros((len(thetas), 2 * k + 1, 2 * k + 1))
    for n, th in enumerate(thetas):
        c, s = math.cos(th), math.sin(th)
        wx = center[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = center[1] + s * pts[:, 0] + c * pts[:, 1]
        j = np.floor((wx - field.origin[0]) / cell).astype(np.int64) + k + 1
        i = np.floor((wy - field.origin[1]) / cell).astype(np.int64) + k + 1
        inside = (j - k >= 0) & (i - k >= 0) & (j + k < f.shape[1]) & (i + k < f.shape[0])
        j, i = j[inside], i[inside]
        if len(j):
            volume[n] = f[i[:, None, None] + offs[None, :, None], j[:, None, None] + offs[None, None, :]].sum(axis=0)
    volume /= len(pts)
    b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    best = float(volume[b])
    far = np.hypot(offs[:, None] - offs[b[1]], offs[None, :] - offs[b[2]]) * cell > exclusion
    runner_up = float(volume[:, far].max()) if far.any() else 0.0
    pose = np.array([center[0] + offs[b[2]] * cell, center[1] + offs[b[1]] * cell, wrap(thetas[b[0]])])
    return pose, best, runner_up


class ScanMatcher:
    """Matches a scan (points in the robot frame) against likelihood fields, seeded by a predicted pose."""

    def __init__(self, config: MatcherConfig | None = None) -> None:
        self.config = config or MatcherConfig()

    def match(self, fields: list[LikelihoodField], pts: np.ndarray, guess, use_prior: bool = True,
              force_search: bool = False) -> MatchResult:
        cfg = self.config
        guess = np.asarray(guess, float)
        prior = guess if use_prior else None
        pose, _ = gauss_newton(fields, pts, guess, cfg, prior)
        sc = score(fields[0], pts, pose)
        fallback = False
        if force_search or sc < cfg.min_score:
            stride = max(1, len(pts) // cfg.search_points)
            coarse = fields[min(1, len(fields) - 1)]
            seed, _, _ = correlative_search(coarse, pts[::stride], guess, cfg.search_xy, cfg.search_yaw)
            pose2, _ = gauss_newton(fields[:2], pts, seed, cfg, None)
            sc2 = score(fields[0], pts, pose2)
            if sc2 > sc:
                pose, sc, fallback = pose2, sc2, True
        # Covariance from the next coarser field: on the finest one the cell pattern of a wall fakes information
        # along it, which would make a bare corridor look as well constrained lengthwise as across.
        info = scan_information(fields[min(1, len(fields) - 1)], pts, pose, cfg)
        if use_prior:
            info = info + np.diag([cfg.prior_sigma_xy ** -2, cfg.prior_sigma_xy ** -2, cfg.prior_sigma_yaw ** -2])
        try:
            cov = np.linalg.inv(info + 1e-9 * np.eye(3))
        except np.linalg.LinAlgError:
            cov = np.diag([1e3, 1e3, 1e3])
        return MatchResult(pose, cov, sc, fallback)
