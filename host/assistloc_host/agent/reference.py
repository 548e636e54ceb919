"""Whether the lead's reference pose is fit to map with: its SLAM-fused pose checked against what it runs beside it.

Two tests, each against the stated covariances, so a reference that is as good as it says always passes:
- absolute: the reference position against independent estimates of the same position (the lead's range filters,
  which never see the SLAM), a chi-square test of d = p_ref - p_ind on S = P_ref + P_ind (2 degrees of freedom)
  against each; it fails only if it fails against every one of them (the smallest statistic is tested): each
  estimate's covariance is honest in some worlds and too small in others, and one that is too sure, or lost, must
  not refuse a reference another one agrees with. With `absolute_weak_axis` only d's component along the major axis
  of P_ref is tested (1 degree of freedom, at the same p): a lidar SLAM slides where its scans say little (along an
  aisle), and across that axis it is far surer than a range filter, whose NLOS bias is then all the test would see;
- relative: the reference's motion over the last `window_s` against the wheel odometry's over the same window, in
  the robot frame (d = translation of relative(ref(t - W), ref(t)) minus that of the odometry's), tested against the
  odometry's error over that distance (`odom_frac` of it, the SLAM's own odometry model, plus `odom_floor`) plus the
  reference's stated position covariance at both ends. A scan match that slides along an aisle or jumps to a wrong
  place moves the reference where the wheels did not go.

A failure of either refuses mapping for `hold_s` after it, so the samples taken while a jump settles are refused
too, not only those of the instant it shows.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from assistloc_host.slam.geometry import relative

ABSOLUTE, RELATIVE = "absolute", "relative"


@dataclass(frozen=True)
class ReferenceCheckConfig:
    # chi-square quantile, 2 dof, p = 0.999: a consistent reference fails once in a thousand checks
    gate_chi2: float = 13.82
    window_s: float = 2.0  # s: the relative test compares this much motion
    # odometry error as a share of the distance driven: the SLAM's own odometry model (SlamConfig.odom_trans_frac)
    odom_frac: float = 0.05
    odom_floor: float = 0.02  # m: odometry quantisation and the time alignment of the two tracks over a window
    hold_s: float = 2.0  # s: refuse mapping this long after a failed test
    # the absolute test on d's component along the reference's weak direction only (the major axis of P_ref), at
    # the 1-dof quantile of gate_chi2's p; off: all of d (2 dof)
    absolute_weak_axis: bool = False

    def __post_init__(self) -> None:
        if not (self.gate_chi2 > 0 and self.window_s > 0 and self.odom_frac >= 0 and self.odom_floor > 0
                and self.hold_s >= 0):
            raise ValueError("reference check: gate_chi2, window_s and odom_floor must be > 0, odom_frac and hold_s "
                             ">= 0")

    @property
    def absolute_gate(self) -> float:
        """The absolute test's gate: gate_chi2, or with absolute_weak_axis the 1-dof chi-square quantile at the same p
        (p = 1 - exp(-g/2) for 2 dof; the 1-dof quantile is the squared normal quantile of (1 + p)/2)."""
        if not self.absolute_weak_axis:
            return self.gate_chi2
        return NormalDist().inv_cdf(1.0 - 0.5 * math.exp(-0.5 * self.gate_chi2)) ** 2


class ReferenceCheck:
    """`update(t, ...)` at each reference update (the lead's scans), `trusted(t)` before each sample is mapped."""

    def __init__(self, config: ReferenceCheckConfig | None = None) -> None:
        self.config = config or ReferenceCheckConfig()
        self._history: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()  # t, ref, cov, odom
        self._failed_at = -math.inf
        self._checked = False
        self.checks = 0
        self.failures = {ABSOLUTE: 0, RELATIVE: 0}
        self.last: dict[str, float] = {}  # the last test statistics (for logs and tests)

    def update(self, t: float, ref_pose, ref_cov, independent, odom_pose) -> bool:
        """One reference pose (x, y, yaw) with its 2x2 position covariance, the independent position estimates as
        ((x, y), 2x2 covariance) pairs (at least one), and the dead-reckoned pose, all at t. Returns whether both
        tests pass now."""
        cfg = self.config
        ref = np.asarray(ref_pose, float)
        p_ref = np.asarray(ref_cov, float)[:2, :2]
        odom = np.asarray(odom_pose, float)
        if not independent:
            raise ValueError("reference check: no independent estimate")
        axis = np.linalg.eigh(p_ref)[1][:, -1] if cfg.absolute_weak_axis else None
        tests = [(_absolute2(ref[:2] - np.asarray(xy, float), p_ref + np.asarray(cov, float)[:2, :2], axis),
                  ref[:2] - np.asarray(xy, float)) for xy, cov in independent]
        absolute, d = min(tests, key=lambda a: a[0])
        relative_m2 = 0.0
        self._history.append((t, ref, p_ref, odom))
        while len(self._history) > 1 and self._history[1][0] <= t - cfg.window_s:
            self._history.popleft()
        t0, ref0, p0, odom0 = self._history[0]
        if t - t0 >= 0.5 * cfg.window_s:
            moved_ref, moved_odom = relative(ref0, ref)[:2], relative(odom0, odom)[:2]
            sigma = cfg.odom_floor + cfg.odom_frac * math.hypot(*moved_odom)
            # both ends' stated position uncertainty, in the frame the displacement is expressed in
            c, s0 = math.cos(ref0[2]), math.sin(ref0[2])
            rot = np.array([[c, s0], [-s0, c]])
            s_rel = np.eye(2) * sigma ** 2 + rot @ (p0 + p_ref) @ rot.T
            relative_m2 = _mahalanobis2(moved_ref - moved_odom, s_rel)
        self.last = {"absolute_chi2": absolute, "relative_chi2": relative_m2, "distance_m": float(math.hypot(*d))}
        self.checks += 1
        self._checked = True
        ok = True
        for name, value, gate in ((ABSOLUTE, absolute, cfg.absolute_gate), (RELATIVE, relative_m2, cfg.gate_chi2)):
            if value > gate:
                self.failures[name] += 1
                ok = False
        if not ok:
            self._failed_at = t
        return ok

    def trusted(self, t: float) -> bool:
        """Whether a sample taken at t may be mapped: checked at least once, and no failed test within hold_s before
        t (nor after it: a ping stamped just before a failure was measured against the failing reference)."""
        return self._checked and t >= self._failed_at + self.config.hold_s

    def stats(self) -> dict:
        return {"checks": self.checks, "failures": dict(self.failures)}


def _absolute2(d: np.ndarray, s: np.ndarray, axis: np.ndarray | None) -> float:
    """Squared Mahalanobis distance of d on S, or of its component along the unit vector `axis` ((u.d)^2 / u'Su)."""
    if axis is None:
        return _mahalanobis2(d, s)
    var = float(axis @ s @ axis)
    return float(axis @ d) ** 2 / var if var > 0 else math.inf


def _mahalanobis2(d: np.ndarray, s: np.ndarray) -> float:
    try:
        return float(d @ np.linalg.solve(s, d))
    except np.linalg.LinAlgError:
        return math.inf
