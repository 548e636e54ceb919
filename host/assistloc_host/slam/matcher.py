"""Scan-to-map matching: multi-resolution Gauss-Newton on likelihood fields, correlative search as fallback.

A match is judged on the points that land in known map space (its score) and on how many do (its overlap, a separate
confidence): unseen space is not evidence against a pose. A result far from the odometry prediction must be backed by
the scan's own information: the innovation is gated with a Mahalanobis test against the odometry increment's covariance
plus the scan-only covariance (chi-square, 3 degrees of freedom). Where the correlative search runs, the result also
says what its window shows (WindowEvidence): whether one pose stands out there from every other (an option, off,
keeps a poor match only where one does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from assistloc_host.slam.geometry import transform_points, wrap
from assistloc_host.slam.grid import LikelihoodField


@dataclass
class WindowEvidence:
    """What the correlative window shows about its best pose, in the window's own score (mean field value per point on
    the search's field and lattice, points in unseen space counting zero).

    gain: the best pose's score minus the prediction's (the window's centre). spread: the standard deviation of the
    scores over the window's poses. margin: the best score minus the best score of a pose *elsewhere*, one that moves
    the scan's points by more than the exclusion distance on average (its translation plus its rotation times the
    points' mean range): correlative_search's runner-up, with rotations counted too, the aliasing test of the loop
    closures. Where the window holds no pose elsewhere the margin is the best score (a runner-up of zero, as there).
    """
    gain: float
    spread: float
    margin: float


@dataclass
class MatchResult:
    pose: np.ndarray  # (x, y, yaw) in the map frame
    covariance: np.ndarray  # 3 x 3
    score: float  # mean field value of the points in known space at the finest level, 0..1
    fallback: bool  # the correlative search was used
    overlap: float = 1.0  # share of the points that land in known space
    # no candidate passed the gate against the prediction (or min_window_margin's test): the prediction is returned
    rejected: bool = False
    # the scan's own information at the pose (no prior); zero if rejected
    information: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    # Where the correlative search ran: the score (as `score`) of the prediction itself, and the window's evidence
    prediction_score: float | None = None
    evidence: WindowEvidence | None = None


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
    # chi-square quantile, 3 dof, p = 0.999: a consistent match fails the gate once in a thousand scans
    gate_chi2: float = 16.27
    # Optional (None: off, main's): a match whose final score stays under min_score, and whose correction the gate
    # passes only because the step's motion widened it (it fails the gate against match()'s floor_cov, the covariance
    # of a step without motion; Slam passes its odometry floor), is kept only where the scan shows it: the correlative
    # window's best pose stands out by at least this (mean field value per point) from every pose elsewhere in the
    # window (WindowEvidence.margin). Else the prediction is kept, as the gate's rejection keeps it. The gate asks
    # whether a correction fits the odometry, not whether the scan shows it: on an in-place turn the odometry's yaw
    # sigma (5 % of the turn) lets a poor local optimum through. Measured at 0.03 (the loop closures' aliasing margin,
    # SlamConfig.loop_min_margin, on the same field): fhw s7 with both normal_gradient and subcell_surfaces
    # 2.90 -> 0.21 m, but on main only worse (freiburg-campus s7 0.73 -> 1.85 m, flagged): mixed, off (docs/slam.md,
    # "Match evidence").
    min_window_margin: float | None = None
    # Optional (None: off, main's: every level): the Gauss-Newton from the prediction runs on only this many of the
    # finest levels (the correlative fallback and the covariance keep theirs). A coarse level is max-pooled
    # occupancy, its walls moved onto its own cell lattice (0.2 m at the third level). Started at the true pose in
    # the reference's map, the pyramid leaves it by 0.1-0.3 m along a corridor, and the finest level, whose basin is a
    # few cells, does not bring it back; the finest level alone stays. orebro s7, each scan matched in the reference's
    # map: mean error 30.3 -> 24.3 mm, scans over 80 mm off 15 -> 7 (Karto's correlative matcher 26.5 mm, 2).
    # Validation set s7: relative translation better on 10 of 13 logs, ATE worse on 9 (closures found differ): off
    # (docs/slam.md, "Why the Karto-style peer's relative translation beats ours on orebro and seattle").
    prediction_levels: int | None = None
    # With prediction_levels: the pyramid's Gauss-Newton from the prediction runs too, and the one with the better
    # (gate, finest-level score) is kept, so the pyramid's reach stays (a prediction 0.27 m off: the finest level
    # alone converges 0.17 m off at a score of 0.92). Validation set s7: relative translation better on 11 of 13,
    # ATE worse on 9; intel 0.0755 -> 0.0576 m: off.
    prediction_keep_pyramid: bool = False

    def __post_init__(self) -> None:
        if self.prediction_levels is not None and self.prediction_levels < 1:
            raise ValueError(f"MatcherConfig.prediction_levels must be None or at least 1, not {self.prediction_levels}")


_REGULARISE = 1e-9 * np.eye(3)  # keeps a degenerate H (a scan on one wall) solvable


def prior_information(cfg: MatcherConfig) -> np.ndarray:
    return np.diag([cfg.prior_sigma_xy ** -2, cfg.prior_sigma_xy ** -2, cfg.prior_sigma_yaw ** -2])


def _along_normals(jac: np.ndarray, normals: np.ndarray, c: float, s: float) -> None:
    """The field's gradient (jac's first two columns, in place) replaced by its part along each point's surface
    normal (n nᵀ∇M, n turned into the map frame by the pose's yaw c, s) where the point has one (a non-zero row)."""
    nx = c * normals[:, 0] - s * normals[:, 1]
    ny = s * normals[:, 0] + c * normals[:, 1]
    across = nx * jac[:, 0] + ny * jac[:, 1]
    has = normals[:, 0] != 0.0
    has |= normals[:, 1] != 0.0
    jac[has, 0] = across[has] * nx[has]
    jac[has, 1] = across[has] * ny[has]


def gauss_newton(fields: list[LikelihoodField], pts: np.ndarray, guess: np.ndarray, cfg: MatcherConfig,
                 prior: np.ndarray | None = None, prior_info: np.ndarray | None = None,
                 normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Minimise Σ(1 - M(T(ξ)p))² + (ξ - prior)ᵀΩ(ξ - prior), coarse level to fine; returns pose and the
    information matrix H. With `normals` (per point, its surface's unit normal in the scan frame, zeros where it has
    none) a point's gradient is taken across its surface only, as in point-to-line ICP: a wall mapped as a row of
    dots then pulls the scan onto its line, not along it to the dots."""
    xi = np.array(guess, float)
    w_scan = 1.0 / cfg.residual_sigma ** 2
    p_info = prior_information(cfg) if prior_info is None else prior_info
    iters = cfg.iterations[-len(fields):]
    h = np.eye(3)
    px, py = pts[:, 0], pts[:, 1]
    jac = np.empty((len(pts), 3))  # d/dx, d/dy, d/dθ per point, written in place each iteration
    for level in range(len(fields) - 1, -1, -1):
        field = fields[level]
        for _ in range(iters[len(fields) - 1 - level]):
            c, s = math.cos(xi[2]), math.sin(xi[2])
            wx = xi[0] + c * px - s * py
            wy = xi[1] + s * px + c * py
            m, seen = field.sample_observed(wx, wy, jac[:, 0], jac[:, 1])
            if normals is not None:
                _along_normals(jac, normals, c, s)
            np.add(jac[:, 0] * (-s * px - c * py), jac[:, 1] * (c * px - s * py), out=jac[:, 2])
            r = 1.0 - m
            used = jac
            if not seen.all():
                used, r = jac[seen], r[seen]
            h = w_scan * (used.T @ used)
            g = w_scan * (used.T @ r)
            if prior is not None:
                d = prior - xi
                d[2] = wrap(d[2])
                h = h + p_info
                g = g + p_info @ d
            try:
                step = np.linalg.solve(h + _REGULARISE, g)
            except np.linalg.LinAlgError:
                break
            xi = xi + step
            xi[2] = wrap(xi[2])
            if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-4:
                break
    return xi, h


def scan_information(field: LikelihoodField, pts: np.ndarray, pose, cfg: MatcherConfig,
                     normals: np.ndarray | None = None) -> np.ndarray:
    """Gauss-Newton information JᵀJ/σ² of the scan at pose on one field (no prior); `normals` as gauss_newton's."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wxy = transform_points(pose, pts)
    jac = np.empty((len(pts), 3))
    _, seen = field.sample_observed(wxy[:, 0], wxy[:, 1], jac[:, 0], jac[:, 1])
    if normals is not None:
        _along_normals(jac, normals, c, s)
    np.add(jac[:, 0] * (-s * pts[:, 0] - c * pts[:, 1]), jac[:, 1] * (c * pts[:, 0] - s * pts[:, 1]), out=jac[:, 2])
    jac = jac[seen]
    return (jac.T @ jac) / cfg.residual_sigma ** 2


def score_overlap(field: LikelihoodField, pts: np.ndarray, pose) -> tuple[float, float]:
    """(score, overlap): mean field value over the points in known space, and the share of points there."""
    if len(pts) == 0:
        return 0.0, 0.0
    xy = transform_points(pose, pts)
    seen = field.observed(xy)
    n = int(seen.sum())
    if n == 0:
        return 0.0, 0.0
    return float(field.sample(xy[seen])[0].mean()), n / len(pts)


def mahalanobis2(delta: np.ndarray, cov: np.ndarray) -> float:
    d = np.array(delta, float)
    d[2] = wrap(d[2])
    try:
        return float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return math.inf


def _inverse(info: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(info + _REGULARISE)
    except np.linalg.LinAlgError:
        return np.diag([1e3, 1e3, 1e3])


def _window_volume(field: LikelihoodField, pts: np.ndarray, center: np.ndarray, half_xy: float,
                   half_yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """correlative_search's scores: (volume[yaw, dy, dx] (mean per point), the cell offsets, the yaws)."""
    cell = field.cell
    rmax = max(float(np.hypot(pts[:, 0], pts[:, 1]).max()), cell)
    dth = math.atan2(cell, rmax)
    n_th = int(math.ceil(half_yaw / dth))
    k = int(math.ceil(half_xy / cell))
    rows, cols = field.field.shape
    offs = np.arange(-k, k + 1)
    thetas = center[2] + dth * np.arange(-n_th, n_th + 1)
    cells = []  # per rotation, the (row, col) of the points counted: those at most a cell outside the field
    for th in thetas:
        c, s = math.cos(th), math.sin(th)
        wx = center[0] + c * pts[:, 0] - s * pts[:, 1]
        wy = center[1] + s * pts[:, 0] + c * pts[:, 1]
        j = np.floor((wx - field.origin[0]) / cell).astype(np.int64)
        i = np.floor((wy - field.origin[1]) / cell).astype(np.int64)
        inside = (j >= -1) & (i >= -1) & (j <= cols) & (i <= rows)
        cells.append((i[inside], j[inside]))
    volume = np.zeros((len(thetas), 2 * k + 1, 2 * k + 1))
    used = [ij for ij in cells if len(ij[0])]
    if used:
        # Only the box the windows read is cut out (zeros beyond the field), not the whole field padded: on a
        # building-sized map the coarse field is millions of cells and the window a few hundred thousand.
        i_all, j_all = (np.concatenate(a) for a in zip(*used))
        r0, c0 = int(i_all.min()) - k, int(j_all.min()) - k
        f = _cut(field.field, r0, c0, int(i_all.max()) + k + 1, int(j_all.max()) + k + 1)
        flat, width = f.ravel(), f.shape[1]
        window = offs[:, None] * width + offs[None, :]  # the window's cells as flat offsets in f
        for n, (i, j) in enumerate(cells):
            if len(j):
                volume[n] = flat[((i - r0) * width + (j - c0))[:, None, None] + window[None]].sum(axis=0)
    volume /= len(pts)
    return volume, offs, thetas


def correlative_search(field: LikelihoodField, pts: np.ndarray, center: np.ndarray, half_xy: float,
                       half_yaw: float, exclusion: float = 0.3) -> tuple[np.ndarray, float, float]:
    """Exhaustive search over a (x, y, yaw) window on one field: translations on the field's cell lattice,
    rotations at the step that moves the farthest point by one cell.

    Returns the best pose, its mean score, and the best score found farther than `exclusion` (m) from it (the
    runner-up: close to the best when the place is ambiguous, e.g. along a featureless corridor).
    """
    if len(pts) == 0:
        return np.array(center, float), 0.0, 0.0
    volume, offs, thetas = _window_volume(field, pts, center, half_xy, half_yaw)
    return _peak(volume, offs, thetas, center, field.cell, exclusion)


def correlative_volume(field: LikelihoodField, pts: np.ndarray, center: np.ndarray, half_xy: float,
                       half_yaw: float) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """correlative_search's best pose and score with its score volume kept: (pose, best, volume[yaw, dy, dx],
    offsets in cells), for margin_across. At least one point."""
    volume, offs, thetas = _window_volume(field, pts, center, half_xy, half_yaw)
    pose, best, _ = _peak(volume, offs, thetas, center, field.cell, 0.0)
    return pose, best, volume, offs


def margin_across(volume: np.ndarray, offs: np.ndarray, cell: float, across: np.ndarray,
                  exclusion: float = 0.3) -> float:
    """A correlative window's best score minus its runner-up, the runner-up taken only among the translations more
    than `exclusion` (m) from the best across the unit direction `across` (x, y; every yaw): along a corridor the
    poses displaced along it are no rivals of a match that holds only across it. volume[yaw, dy, dx] and offs as
    correlative_volume's."""
    b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    moved = (offs[None, :] - offs[b[2]]) * across[0] + (offs[:, None] - offs[b[1]]) * across[1]
    far = np.abs(moved) * cell > exclusion
    return float(volume[b]) - (float(volume[:, far].max()) if far.any() else 0.0)


def _peak(volume: np.ndarray, offs: np.ndarray, thetas: np.ndarray, center: np.ndarray, cell: float,
          exclusion: float) -> tuple[np.ndarray, float, float]:
    b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    best = float(volume[b])
    far = np.hypot(offs[:, None] - offs[b[1]], offs[None, :] - offs[b[2]]) * cell > exclusion
    runner_up = float(volume[:, far].max()) if far.any() else 0.0
    pose = np.array([center[0] + offs[b[2]] * cell, center[1] + offs[b[1]] * cell, wrap(thetas[b[0]])])
    return pose, best, runner_up


def window_evidence(volume: np.ndarray, offs: np.ndarray, thetas: np.ndarray, pts: np.ndarray, cell: float,
                    exclusion: float = 0.3) -> WindowEvidence:
    """The evidence of a correlative window (`_window_volume`'s volume, offsets and yaws for the points `pts`)."""
    b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    best = float(volume[b])
    mean_range = float(np.hypot(pts[:, 0], pts[:, 1]).mean())
    moved = (np.hypot(offs[:, None] - offs[b[1]], offs[None, :] - offs[b[2]])[None] * cell
             + np.abs(thetas - thetas[b[0]])[:, None, None] * mean_range)
    far = moved > exclusion
    runner_up = float(volume[far].max()) if far.any() else 0.0
    centre = float(volume[len(thetas) // 2, len(offs) // 2, len(offs) // 2])
    return WindowEvidence(best - centre, float(volume.std()), best - runner_up)


def _cut(a: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> np.ndarray:
    """a[r0:r1, c0:c1] with the rows and columns beyond a's edges as zeros (the box may reach past them)."""
    out = np.zeros((r1 - r0, c1 - c0), a.dtype)
    rows, cols = a.shape
    a0, b0, a1, b1 = max(r0, 0), max(c0, 0), min(r1, rows), min(c1, cols)
    if a0 < a1 and b0 < b1:
        out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = a[a0:a1, b0:b1]
    return out


class ScanMatcher:
    """Matches a scan (points in the robot frame) against likelihood fields, seeded by a predicted pose.

    With a prior (the odometry prediction and its covariance) every candidate keeps the prior, and a candidate
    is accepted only if it passes the gate against the prediction; if none does, the prediction is returned and the
    result is marked rejected. With min_window_margin set, so is a match under min_score, beyond what a step without
    motion explains, whose search window shows no distinct pose.
    """

    def __init__(self, config: MatcherConfig | None = None) -> None:
        self.config = config or MatcherConfig()

    def match(self, fields: list[LikelihoodField], pts: np.ndarray, guess, use_prior: bool = True,
              force_search: bool = False, prior_cov: np.ndarray | None = None,
              normals: np.ndarray | None = None, floor_cov: np.ndarray | None = None) -> MatchResult:
        """`normals`: the points' surface normals (gauss_newton's), for the Gauss-Newton steps and the information;
        the correlative search takes the points alone. `floor_cov`: the covariance of an odometry step without motion
        (the floor of `prior_cov`); with min_window_margin set, a correction the gate would pass with the floor alone
        needs no evidence from the window (None: every poor match needs it)."""
        cfg = self.config
        guess = np.asarray(guess, float)
        p_info = None
        if use_prior:
            p_info = prior_information(cfg) if prior_cov is None else np.linalg.inv(prior_cov)
        prior_cov = None if p_info is None else np.linalg.inv(p_info)
        prior = guess if use_prior else None
        cov_field = fields[min(1, len(fields) - 1)]

        def candidate(seed: np.ndarray, levels: list[LikelihoodField]):
            pose, _ = gauss_newton(levels, pts, seed, cfg, prior, p_info, normals)
            sc, ov = score_overlap(fields[0], pts, pose)
            # Covariance from the next coarser field: on the finest one the cell pattern of a wall fakes
            # information along it, which would make a bare corridor look as well constrained lengthwise as across.
            info = scan_information(cov_field, pts, pose, cfg, normals)
            ok = prior_cov is None or mahalanobis2(pose - guess, prior_cov + _inverse(info)) <= cfg.gate_chi2
            return pose, sc, ov, info, ok

        if cfg.prediction_levels is None:
            best = candidate(guess, fields)
        else:
            best = candidate(guess, fields[:cfg.prediction_levels])
            if cfg.prediction_keep_pyramid:
                pyramid = candidate(guess, fields)
                if (pyramid[4], pyramid[1]) > (best[4], best[1]):  # as the fallback's candidates are ranked
                    best = pyramid
        fallback = False
        evidence, pred_score = None, None
        if force_search or best[1] < cfg.min_score or not best[4]:
            stride = max(1, len(pts) // cfg.search_points)
            coarse = fields[min(1, len(fields) - 1)]
            half_xy, half_yaw = cfg.search_xy, cfg.search_yaw
            if prior_cov is not None:  # the window need not reach beyond the gate
                half_xy = min(half_xy, math.sqrt(cfg.gate_chi2 * max(prior_cov[0, 0], prior_cov[1, 1])))
                half_yaw = min(half_yaw, math.sqrt(cfg.gate_chi2 * prior_cov[2, 2]))
            few = pts[::stride]
            seed = guess
            if len(few):
                volume, offs, thetas = _window_volume(coarse, few, guess, half_xy, half_yaw)
                seed, _, _ = _peak(volume, offs, thetas, guess, coarse.cell, 0.3)
                evidence = window_evidence(volume, offs, thetas, few, coarse.cell)
                pred_score = score_overlap(fields[0], pts, guess)[0]
            alt = candidate(seed, fields[:2])
            # A candidate that passes the gate beats one that does not; among equals the better score wins.
            if (alt[4], alt[1]) > (best[4], best[1]):
                best, fallback = alt, True
        pose, sc, ov, info, ok = best
        if ok and cfg.min_window_margin is not None and prior_cov is not None and evidence is not None \
                and sc < cfg.min_score and evidence.margin < cfg.min_window_margin \
                and (floor_cov is None or mahalanobis2(pose - guess, floor_cov + _inverse(info)) > cfg.gate_chi2):
            ok = False  # a poor match its window does not show, beyond what a step without motion explains
        if not ok:
            return MatchResult(guess.copy(), prior_cov.copy(), sc, fallback, ov, True, prediction_score=pred_score,
                               evidence=evidence)
        scan_info = info
        if p_info is not None:
            info = info + p_info
        return MatchResult(pose, _inverse(info), sc, fallback, ov, False, scan_info, pred_score, evidence)
