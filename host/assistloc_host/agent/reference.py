"""Whether the lead's reference pose is fit to map with: its SLAM-fused pose checked against what it runs beside it.

Two tests, each against the stated covariances, so a reference that is as good as it says always passes:
- absolute: the reference position against an independent estimate of the same position (the lead's filter of
  odometry, magnetometer and GoT fixes, which never sees the SLAM), a chi-square test of d = p_ref - p_ind on
  S = P_ref + P_ind (2 degrees of freedom);
- relative: the reference's motion over the last `window_s` against the wheel odometry's over the same window, in
  the robot frame (d = translation of relative(ref(t - W), ref(t)) minus that of the odometry's), tested against the
  odometry's error over that distance (`odom_frac` of it, the SLAM's own odometry model, plus `odom_floor`) plus the
  reference's stated position covariance at both ends. A scan match that slides along an aisle or jumps to a wrong
  place moves the reference where the wheels did not go.

A failure of either refuses mapping for `hold_s` after it, so the samples taken while a jump settles are refused
too, not only those of the instant it shows.

The absolute test's gate is scaled by how inconsistent the pair is where the reference passes: the median of the
statistic over the last `scale_window` checks that passed both tests, over chi-square(2)'s median (2 ln 2), never
below 1. A consistent pair keeps the p = 0.999 gate; an independent estimate whose covariance is k times too small
(the lead's range filter in warehouse-long: NEES 30, its stated 0.036 m against 0.26 m RMS; the gate then refused
76 % of the checks of a 0.055 m SLAM reference, and the lead mapped a quarter of its pings) gets a k times wider
gate instead of a reference refused for its error. Only passed checks enter the window, so a reference that jumps
does not widen the gate it fails (the truncated median still grows to k: below k it exceeds the gate's share).
What the scaled test cannot see: a reference off by less than that wider gate, e.g. a slow slide the relative
test misses while the independent estimate is k times inconsistent.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from assistloc_host.slam.geometry import relative

ABSOLUTE, RELATIVE = "absolute", "relative"
CHI2_2DOF_MEDIAN = 2.0 * math.log(2.0)  # median of a chi-square with 2 degrees of freedom


@dataclass(frozen=True)
class ReferenceCheckConfig:
    # chi-square quantile, 2 dof, p = 0.999: a consistent reference fails once in a thousand checks
    gate_chi2: float = 13.82
    window_s: float = 2.0  # s: the relative test compares this much motion
    # odometry error as a share of the distance driven: the SLAM's own odometry model (SlamConfig.odom_trans_frac)
    odom_frac: float = 0.05
    odom_floor: float = 0.02  # m: odometry quantisation and the time alignment of the two tracks over a window
    hold_s: float = 2.0  # s: refuse mapping this long after a failed test
    # the absolute gate's scale from the median statistic of this many recent passed checks (about 18 s of the
    # lead's 5.5 scans/s: the range filter's inconsistency changes along the route); 0: the fixed gate
    scale_window: int = 100
    scale_min_checks: int = 20  # passed checks before the scale applies (1 until then)

    def __post_init__(self) -> None:
        if not (self.gate_chi2 > 0 and self.window_s > 0 and self.odom_frac >= 0 and self.odom_floor > 0
                and self.hold_s >= 0 and self.scale_window >= 0 and self.scale_min_checks >= 1):
            raise ValueError("reference check: gate_chi2, window_s, odom_floor and scale_min_checks must be > 0, "
                             "odom_frac, hold_s and scale_window >= 0")


class ReferenceCheck:
    """`update(t, ...)` at each reference update (the lead's scans), `trusted(t)` before each sample is mapped."""

    def __init__(self, config: ReferenceCheckConfig | None = None) -> None:
        self.config = config or ReferenceCheckConfig()
        self._history: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()  # t, ref, cov, odom
        self._failed_at = -math.inf
        self._passed: deque[float] = deque(maxlen=self.config.scale_window or None)  # absolute statistics
        self._checked = False
        self.checks = 0
        self.failures = {ABSOLUTE: 0, RELATIVE: 0}
        self.last: dict[str, float] = {}  # the last test statistics (for logs and tests)

    def update(self, t: float, ref_pose, ref_cov, independent_xy, independent_cov, odom_pose) -> bool:
        """One reference pose (x, y, yaw) with its 2x2 position covariance, the independent position estimate with
        its own, and the dead-reckoned pose, all at t. Returns whether both tests pass now."""
        cfg = self.config
        ref = np.asarray(ref_pose, float)
        p_ref = np.asarray(ref_cov, float)[:2, :2]
        odom = np.asarray(odom_pose, float)
        d = ref[:2] - np.asarray(independent_xy, float)
        s = p_ref + np.asarray(independent_cov, float)[:2, :2]
        absolute = _mahalanobis2(d, s)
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
        scale = self.scale()
        self.last = {"absolute_chi2": absolute, "relative_chi2": relative_m2, "distance_m": float(math.hypot(*d)),
                     "absolute_scale": scale}
        self.checks += 1
        self._checked = True
        ok = True
        for name, value, gate in ((ABSOLUTE, absolute, cfg.gate_chi2 * scale), (RELATIVE, relative_m2, cfg.gate_chi2)):
            if value > gate:
                self.failures[name] += 1
                ok = False
        if not ok:
            self._failed_at = t
        elif cfg.scale_window:
            self._passed.append(absolute)
        return ok

    def scale(self) -> float:
        """The absolute gate's factor: median passed statistic over chi-square(2)'s median, at least 1."""
        if not self.config.scale_window or len(self._passed) < self.config.scale_min_checks:
            return 1.0
        return max(1.0, float(np.median(self._passed)) / CHI2_2DOF_MEDIAN)

    def trusted(self, t: float) -> bool:
        """Whether a sample taken at t may be mapped: checked at least once, and no failed test within hold_s before
        t (nor after it: a ping stamped just before a failure was measured against the failing reference)."""
        return self._checked and t >= self._failed_at + self.config.hold_s

    def stats(self) -> dict:
        return {"checks": self.checks, "failures": dict(self.failures), "absolute_scale": round(self.scale(), 2)}


def _mahalanobis2(d: np.ndarray, s: np.ndarray) -> float:
    try:
        return float(d @ np.linalg.solve(s, d))
    except np.linalg.LinAlgError:
        return math.inf
