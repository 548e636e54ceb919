"""Batch robust smoother: every pose of a range log at once, per-beacon bias, self-tuning range mixture.

Maximum a posteriori trajectory by Gauss-Newton on a sparse factor graph: one pose (x, y, yaw) per time stamp of
the log, libRSF's odometry factor between consecutive poses, a range factor r = |p - b_j| + beta_j + e per range
and a weak zero prior on each beacon's bias beta_j. The range error e follows a `SelfTuningMixture` whose
parameters are re-estimated (EM) between Gauss-Newton steps, so NLOS and blunders are weighted down by what the
residuals of this log look like, not by a threshold chosen beforehand. A constant bias per beacon takes the
error that persists over the whole log (antenna delay, a detour seen from most of the floor); what remains,
heavy-tailed, skewed or in several modes, is the mixture's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from assistloc_host.ranging.librsf_log import RangeLog
from assistloc_host.ranging.mixture import SelfTuningMixture

NO_ODOMETRY_SIGMA = 1.0  # m/s, rad/s: a pose interval no odometry covers is held only loosely


@dataclass(frozen=True)
class SmootherConfig:
    bias_prior_sigmas: float = 10.0  # sigma of the bias prior, in units of the log's stated range sigma
    per_beacon_bias: bool = True
    robust: bool = True  # False: plain Gaussian ranges with the stated covariance (the baseline)
    max_iterations: int = 60
    tolerance: float = 1e-5  # m: largest state change that ends the iterations


@dataclass
class SmoothedTrajectory:
    t: np.ndarray
    pose: np.ndarray  # (n, 3): x, y, yaw
    bias: np.ndarray  # (n_beacons,)
    mixture: SelfTuningMixture | None
    iterations: int
    range_weights: np.ndarray  # final IRLS information weight per range (1/m^2)
    cost: float  # final negative log posterior (mixture, odometry, bias prior)

    def bic(self, n_ranges: int, bias_states: int) -> float:
        """Bayesian information criterion of the range model: 2 cost + k ln(n_ranges), k counting the mixture's
        parameters and the bias states (the poses are the same in every model compared)."""
        k = bias_states + (3 * len(self.mixture.pi) - 1 if self.mixture is not None else 0)
        return 2.0 * self.cost + k * float(np.log(n_ranges))

    def position_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        return np.column_stack([np.interp(t, self.t, self.pose[:, 0]), np.interp(t, self.t, self.pose[:, 1])])


def node_times(log: RangeLog) -> np.ndarray:
    return np.unique(np.concatenate([log.range_t, log.odom_t]))


def odometry_per_interval(log: RangeLog, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and its variance over each node interval (t[k-1], t[k]]: the odometry whose interval covers it."""
    n = len(t) - 1
    if len(log.odom_t) == 0:
        return np.zeros((n, 3)), np.full((n, 3), NO_ODOMETRY_SIGMA ** 2)
    k = np.searchsorted(log.odom_t, t[1:], side="left")
    covered = k < len(log.odom_t)
    kk = np.minimum(k, len(log.odom_t) - 1)
    vel = np.where(covered[:, None], log.odom[kk], 0.0)
    var = np.where(covered[:, None], log.odom_var[kk], NO_ODOMETRY_SIGMA ** 2)
    return vel, var


def integrate(start: np.ndarray, vel: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Dead reckoning with libRSF's model: displacement (v dt, vy dt) in the frame of the earlier pose."""
    pose = np.empty((len(dt) + 1, 3))
    pose[0] = start
    yaw = start[2] + np.concatenate([[0.0], np.cumsum(vel[:, 2] * dt)])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    dx = (c * vel[:, 0] - s * vel[:, 1]) * dt
    dy = (s * vel[:, 0] + c * vel[:, 1]) * dt
    pose[:, 0] = start[0] + np.concatenate([[0.0], np.cumsum(dx)])
    pose[:, 1] = start[1] + np.concatenate([[0.0], np.cumsum(dy)])
    pose[:, 2] = yaw
    return pose


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# positions of the log's ranges (m, 2) -> the range-error map's mean and variance for each range
Correction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class _Problem:
    """The fixed structure of the factor graph of one log."""

    def __init__(self, log: RangeLog, t: np.ndarray, config: SmootherConfig, correction: Correction | None = None):
        self.log, self.t, self.config = log, t, config
        self.correction = correction
        self.corr_mean = np.zeros(len(log.range_t))
        self.corr_var = np.zeros(len(log.range_t))
        self.n = len(t)
        self.nb = len(log.beacon_ids)
        self.node = np.searchsorted(t, log.range_t)
        self.dt = np.diff(t)
        self.vel, vel_var = odometry_per_interval(log, t)
        self.odom_sigma = np.sqrt(vel_var) * self.dt[:, None]  # displacement sigma over each interval
        stated = float(np.sqrt(np.median(log.range_var)))
        self.stated_sigma = stated
        self.bias_sigma = config.bias_prior_sigmas * stated
        m = len(log.range_t)
        nr = np.arange(m)
        self.range_rows = nr
        e = self.n - 1
        self.odom_rows = m + np.arange(3 * e).reshape(e, 3)
        self.bias_rows = m + 3 * e + np.arange(self.nb)
        self.rows = m + 3 * e + self.nb
        self.cols = 3 * self.n + self.nb

    def refresh_correction(self, pose: np.ndarray) -> None:
        """Look the map up at the current estimate (held fixed during one Gauss-Newton step)."""
        if self.correction is not None:
            self.corr_mean, self.corr_var = self.correction(pose[self.node, :2])

    def range_residual(self, pose: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = pose[self.node, :2] - self.log.beacon_xy
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        e = (self.log.range_r - dist - self.corr_mean
             - (bias[self.log.beacon_index] if self.config.per_beacon_bias else 0.0))
        return e, d / dist[:, None]

    def step(self, pose: np.ndarray, bias: np.ndarray, range_w: np.ndarray, range_off: np.ndarray) -> np.ndarray:
        """Gauss-Newton increment for the weighted problem (ranges: weight, target offset)."""
        log, n = self.log, self.n
        e, u = self.range_residual(pose, bias)
        ri, ci, vi = [], [], []
        # range rows: residual e - off, d e / d p = -u, d e / d beta_j = -1
        m = len(e)
        ri += [self.range_rows, self.range_rows]
        ci += [3 * self.node, 3 * self.node + 1]
        vi += [-u[:, 0], -u[:, 1]]
        if self.config.per_beacon_bias:
            ri.append(self.range_rows)
            ci.append(3 * n + log.beacon_index)
            vi.append(-np.ones(m))
        # odometry rows: residual z - rel(p1, p2)
        p1, p2 = pose[:-1], pose[1:]
        c, s = np.cos(p1[:, 2]), np.sin(p1[:, 2])
        dx, dy = p2[:, 0] - p1[:, 0], p2[:, 1] - p1[:, 1]
        rel = np.column_stack([c * dx + s * dy, -s * dx + c * dy, p2[:, 2] - p1[:, 2]])
        z = self.vel * self.dt[:, None]
        res_o = z - rel
        res_o[:, 2] = wrap(res_o[:, 2])
        k1 = 3 * np.arange(n - 1)
        k2 = k1 + 3
        orow = self.odom_rows
        # -d rel / d states
        for row, col, val in (
                (orow[:, 0], k1, c), (orow[:, 0], k1 + 1, s), (orow[:, 0], k1 + 2, -(-s * dx + c * dy)),
                (orow[:, 0], k2, -c), (orow[:, 0], k2 + 1, -s),
                (orow[:, 1], k1, -s), (orow[:, 1], k1 + 1, c), (orow[:, 1], k1 + 2, -(-c * dx - s * dy)),
                (orow[:, 1], k2, s), (orow[:, 1], k2 + 1, -c),
                (orow[:, 2], k1 + 2, np.ones(n - 1)), (orow[:, 2], k2 + 2, -np.ones(n - 1))):
            ri.append(row)
            ci.append(col)
            vi.append(val)
        # bias prior rows
        ri.append(self.bias_rows)
        ci.append(3 * n + np.arange(self.nb))
        vi.append(np.ones(self.nb))
        res = np.concatenate([e - range_off, res_o.ravel(), bias if self.config.per_beacon_bias
                              else np.zeros(self.nb)])
        bias_w = 1.0 / self.bias_sigma ** 2 if self.config.per_beacon_bias else 1e6
        w = np.concatenate([range_w, 1.0 / self.odom_sigma.ravel() ** 2, np.full(self.nb, bias_w)])
        jac = sp.csr_matrix((np.concatenate(vi), (np.concatenate(ri), np.concatenate(ci))),
                            shape=(self.rows, self.cols))
        jw = jac.T.multiply(w).tocsr()
        h = (jw @ jac).tocsc()
        g = jw @ res
        h = h + sp.identity(self.cols, format="csc") * 1e-9
        return spl.spsolve(h, -g)


def smooth(log: RangeLog, initial: np.ndarray, config: SmootherConfig = SmootherConfig(),
           initial_bias: np.ndarray | None = None, correction: Correction | None = None) -> SmoothedTrajectory:
    """Refine `initial` ((n, 3) poses at `node_times(log)`, e.g. from the forward filter) to the batch optimum.
    `correction`: a range-error map looked up at the estimate, its variance added to each range's."""
    t = node_times(log)
    prob = _Problem(log, t, config, correction)
    pose = np.array(initial, float).copy()
    if pose.shape != (prob.n, 3):
        raise ValueError(f"initial trajectory must be ({prob.n}, 3), got {pose.shape}")
    bias = np.zeros(prob.nb) if initial_bias is None or not config.per_beacon_bias else np.array(initial_bias, float)
    mixture = SelfTuningMixture(prob.stated_sigma) if config.robust else None
    prob.refresh_correction(pose)
    if mixture is not None:
        mixture.fit(prob.range_residual(pose, bias)[0], iterations=5)
    it = 0
    for it in range(1, config.max_iterations + 1):
        prob.refresh_correction(pose)
        e, _ = prob.range_residual(pose, bias)
        if mixture is None:
            w, off = 1.0 / (log.range_var + prob.corr_var), np.zeros_like(e)
        else:
            w, off = mixture.weights(e, prob.corr_var)
        dx = prob.step(pose, bias, w, off)
        # halve the step while it makes the robust cost worse (the mixture makes the problem non-convex)
        scale = 1.0
        base = _cost(prob, mixture, pose, bias)
        while scale > 1e-3:
            cand_pose = pose + scale * dx[:3 * prob.n].reshape(prob.n, 3)
            cand_bias = bias + scale * dx[3 * prob.n:]
            if _cost(prob, mixture, cand_pose, cand_bias) <= base + 1e-9:
                break
            scale *= 0.5
        pose, bias = cand_pose, cand_bias
        if mixture is not None:
            mixture.fit(prob.range_residual(pose, bias)[0])
        if np.max(np.abs(scale * dx)) < config.tolerance:
            break
    e, _ = prob.range_residual(pose, bias)
    w = mixture.weights(e, prob.corr_var)[0] if mixture is not None else 1.0 / (log.range_var + prob.corr_var)
    cost = _cost(prob, mixture, pose, bias)
    pose[:, 2] = wrap(pose[:, 2])
    return SmoothedTrajectory(t=t, pose=pose, bias=bias if config.per_beacon_bias else np.zeros(prob.nb),
                              mixture=mixture, iterations=it, range_weights=w, cost=cost)


def _cost(prob: _Problem, mixture: SelfTuningMixture | None, pose: np.ndarray, bias: np.ndarray) -> float:
    """Negative log posterior (up to a constant) with the mixture held fixed."""
    e, _ = prob.range_residual(pose, bias)
    if mixture is None:
        cost = 0.5 * float(np.sum(e ** 2 / (prob.log.range_var + prob.corr_var)))
    else:
        cost = -float(np.sum(mixture.log_likelihood(e, prob.corr_var)))
    p1, p2 = pose[:-1], pose[1:]
    c, s = np.cos(p1[:, 2]), np.sin(p1[:, 2])
    dx, dy = p2[:, 0] - p1[:, 0], p2[:, 1] - p1[:, 1]
    rel = np.column_stack([c * dx + s * dy, -s * dx + c * dy, p2[:, 2] - p1[:, 2]])
    r = prob.vel * prob.dt[:, None] - rel
    r[:, 2] = wrap(r[:, 2])
    cost += 0.5 * float(np.sum((r / prob.odom_sigma) ** 2))
    if prob.config.per_beacon_bias:
        cost += 0.5 * float(np.sum(bias ** 2)) / prob.bias_sigma ** 2
    return cost
