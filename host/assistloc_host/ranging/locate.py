"""Offline localisation of a range log: the online `RangeLocalizer` forward, then the batch robust smoother."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.ranging.librsf_log import RangeLog
from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.ranging.smoother import (
    Correction,
    SmoothedTrajectory,
    SmootherConfig,
    integrate,
    node_times,
    odometry_per_interval,
    smooth,
)


@dataclass
class ForwardTrajectory:
    t: np.ndarray
    pose: np.ndarray  # (n, 3); NaN before the first fix
    bias: dict[str, float]
    ranges_used: int

    def position_at(self, t: np.ndarray) -> np.ndarray:
        ok = np.isfinite(self.pose[:, 0])
        return np.column_stack([np.interp(t, self.t[ok], self.pose[ok, 0]),
                                np.interp(t, self.t[ok], self.pose[ok, 1])])


def stated_sigma(log: RangeLog) -> float:
    return float(np.sqrt(np.median(log.range_var)))


def map_correction(log: RangeLog, emap: RangeErrorMap) -> Correction:
    """The smoother's view of a range-error map: mean and variance for each of the log's ranges."""
    names = [log.beacon_ids[i] for i in log.beacon_index]

    def correct(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mv = np.array([emap.lookup(b, x, y) for b, (x, y) in zip(names, pos.tolist())])
        return mv[:, 0], mv[:, 1]

    return correct


def run_filter(log: RangeLog, config: RangeFilterConfig | None = None,
               error_map: RangeErrorMap | None = None) -> ForwardTrajectory:
    """Feed the log through the online estimator in time order (odometry before ranges at equal stamps);
    the pose at every node time of the log. With `error_map`, each range is corrected by the map at the
    estimator's current position, its residual a state of the filter (range_filter)."""
    config = config or RangeFilterConfig(stated_sigma=stated_sigma(log))
    f = RangeLocalizer(config)
    t = node_times(log)
    pose = np.full((len(t), 3), np.nan)
    events = [(ot, 0, i) for i, ot in enumerate(log.odom_t)] + [(rt, 1, i) for i, rt in enumerate(log.range_t)]
    events.sort()
    node = 0
    ids = log.beacon_ids
    for te, kind, i in events:
        while node < len(t) and t[node] < te:
            p = f.pose()
            if p is not None:
                pose[node] = p[0]
            node += 1
        if kind == 0:
            f.odometry(te, log.odom[i], log.odom_var[i])
        else:
            beacon = ids[log.beacon_index[i]]
            corr, corr_var, length = 0.0, 0.0, math.inf
            p = f.pose() if error_map is not None else None
            if p is not None:
                corr, corr_var, length = error_map.correction(beacon, float(p[0][0]), float(p[0][1]))
            f.range(te, beacon, log.beacon_xy[i, 0], log.beacon_xy[i, 1], log.range_r[i], log.range_var[i],
                    correction=corr, correction_var=corr_var, correction_length=length)
    f.start()
    while node < len(t):
        p = f.pose()
        if p is not None:
            pose[node] = p[0]
        node += 1
    return ForwardTrajectory(t=t, pose=pose, bias=f.bias(), ranges_used=f.ranges_used)


def fill_start(fwd: ForwardTrajectory, log: RangeLog) -> np.ndarray:
    """Poses before the first fix: dead-reckoned backwards from the first estimated pose."""
    pose = fwd.pose.copy()
    ok = np.flatnonzero(np.isfinite(pose[:, 0]))
    if len(ok) == 0:
        raise ValueError("the ranges never gave a first fix (fewer than 3 beacons heard together)")
    first = ok[0]
    vel, _ = odometry_per_interval(log, fwd.t)
    for k in range(first - 1, -1, -1):
        dt = fwd.t[k + 1] - fwd.t[k]
        x, y, yaw = pose[k + 1]
        yaw0 = yaw - vel[k, 2] * dt
        c, s = np.cos(yaw0), np.sin(yaw0)
        pose[k] = (x - (c * vel[k, 0] - s * vel[k, 1]) * dt, y - (s * vel[k, 0] + c * vel[k, 1]) * dt, yaw0)
    return pose


def locate(log: RangeLog, robust: bool = True, per_beacon_bias: bool | None = None,
           error_map: RangeErrorMap | None = None) -> SmoothedTrajectory:
    """Forward filter for the start, then the batch smoother. `per_beacon_bias=None` lets the data choose: the
    bias states are kept only if they pay for themselves in the Bayesian information criterion (far beacons make
    a common bias look like a translation; then the biases only add variance). `error_map`: the lead's
    range-error map, looked up per range at the estimate with its variance added to the range's."""
    fwd = run_filter(log, error_map=error_map)
    initial = fill_start(fwd, log)
    corr = map_correction(log, error_map) if error_map is not None else None
    if per_beacon_bias is not None:
        bias0 = np.array([fwd.bias.get(b, 0.0) for b in log.beacon_ids]) if per_beacon_bias else None
        return smooth(log, initial, SmootherConfig(robust=robust, per_beacon_bias=per_beacon_bias), bias0, corr)
    plain = smooth(log, initial, SmootherConfig(robust=robust, per_beacon_bias=False), correction=corr)
    if robust:
        # a second start: the Gaussian smoother's optimum has a wide basin and does not follow a forward filter
        # that NLOS led astray; the robust run from it is kept if it reaches a lower cost
        gauss = smooth(log, initial, SmootherConfig(robust=False, per_beacon_bias=True), correction=corr)
        other = smooth(log, gauss.pose, SmootherConfig(robust=True, per_beacon_bias=False), correction=corr)
        if other.cost < plain.cost:
            plain = other
    biased = smooth(log, plain.pose, SmootherConfig(robust=robust, per_beacon_bias=True), correction=corr)
    nb = len(log.beacon_ids)
    return biased if biased.bic(log.n_ranges, nb) < plain.bic(log.n_ranges, 0) else plain


def ate(position: np.ndarray, truth: np.ndarray) -> float:
    """Absolute trajectory error: RMS of the position error at every ground-truth pose (no alignment: the
    beacons fix the frame)."""
    d = position - truth[:, 1:3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def dead_reckoning_best_heading(log: RangeLog, truth: np.ndarray) -> float:
    """ATE of dead reckoning from the TRUE start with the best of 721 initial headings: a reference that uses
    ground truth (the issue's 0.065 m baseline), not an estimator."""
    t = node_times(log)
    vel, _ = odometry_per_interval(log, t)
    best = math.inf
    for yaw in np.linspace(-math.pi, math.pi, 721):
        pose = integrate(np.array([truth[0, 1], truth[0, 2], yaw]), vel, np.diff(t))
        p = np.column_stack([np.interp(truth[:, 0], t, pose[:, 0]), np.interp(truth[:, 0], t, pose[:, 1])])
        best = min(best, ate(p, truth))
    return best
