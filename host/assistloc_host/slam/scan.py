"""Scans as SLAM sees them, the odometry history, and de-skewing a revolution to one instant."""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass

import numpy as np

from assistloc_host.slam.geometry import inverse, wrap


@dataclass
class Scan:
    """One revolution: angles rad CCW in the laser frame, ranges m (0 or non-finite = no return), point times s."""

    angles: np.ndarray
    ranges: np.ndarray
    times: np.ndarray | None = None

    @classmethod
    def of(cls, obj) -> "Scan":
        """Accept any object with angles, ranges and optional times (the driver's and simulator's revolutions)."""
        if isinstance(obj, Scan):
            scan = obj
        else:
            times = getattr(obj, "times", None)
            scan = cls(np.asarray(obj.angles, float), np.asarray(obj.ranges, float),
                       None if times is None else np.asarray(times, float))
        n = scan.angles.shape
        if scan.angles.ndim != 1 or scan.ranges.shape != n or (scan.times is not None and scan.times.shape != n):
            raise ValueError(f"scan arrays must be 1-D and equally long: angles {scan.angles.shape}, ranges "
                             f"{scan.ranges.shape}, times {None if scan.times is None else scan.times.shape}")
        return scan


def scan_time(t) -> float:
    """The time a scan is referred to, as a float; anything else (e.g. a scan passed first, the order before the
    API became time-first) is refused with an error naming the call."""
    if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
        raise TypeError(f"process(t, scan, odom_pose): t must be the scan's time in s, got {type(t).__name__}")
    return float(t)


class OdometryBuffer:
    """Recent odometry poses by time; interpolates (linear in x, y and shortest-way in yaw), extrapolates flat."""

    def __init__(self, horizon_s: float = 2.0) -> None:
        self.horizon_s = horizon_s
        self._t: list[float] = []
        self._p: list[np.ndarray] = []

    def add(self, t: float, pose) -> None:
        if self._t and t <= self._t[-1]:
            if t == self._t[-1]:
                self._p[-1] = np.asarray(pose, float)
            return  # out-of-order odometry is dropped; the buffer only moves forward
        self._t.append(float(t))
        self._p.append(np.asarray(pose, float))
        cut = bisect_left(self._t, t - self.horizon_s)
        if cut > 0 and len(self._t) - cut >= 2:
            del self._t[:cut], self._p[:cut]

    def __len__(self) -> int:
        return len(self._t)

    def at(self, times: np.ndarray) -> np.ndarray:
        """Poses (N, 3) at the given times."""
        t = np.asarray(self._t)
        p = np.asarray(self._p)
        if len(t) == 1:
            return np.repeat(p, len(times), axis=0)
        yaw = np.unwrap(p[:, 2])
        tt = np.clip(times, t[0], t[-1])
        return np.column_stack([np.interp(tt, t, p[:, 0]), np.interp(tt, t, p[:, 1]), np.interp(tt, t, yaw)])


def scan_points(scan: Scan, min_range: float, max_range: float, laser_pose=(0.0, 0.0, 0.0),
                odometry: OdometryBuffer | None = None, t_ref: float | None = None) -> np.ndarray:
    """Valid returns as points (N, 2) in the base frame at t_ref, each moved by the odometry motion between its own
    time and t_ref (de-skew). Without times or odometry the points are taken as simultaneous."""
    r = scan.ranges
    ok = np.isfinite(r) & (r >= min_range) & (r <= max_range)
    a = scan.angles[ok] + laser_pose[2]
    rr = r[ok]
    pts = np.column_stack([laser_pose[0] + rr * np.cos(a), laser_pose[1] + rr * np.sin(a)])
    if scan.times is None or odometry is None or len(odometry) < 2 or t_ref is None:
        return pts
    poses = odometry.at(scan.times[ok])
    ref = inverse(odometry.at(np.array([t_ref]))[0])
    # Pose of the robot at each point's time, seen from the robot at t_ref.
    rel = _compose_many(ref, poses)
    c, s = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    return np.column_stack([rel[:, 0] + c * pts[:, 0] - s * pts[:, 1], rel[:, 1] + s * pts[:, 0] + c * pts[:, 1]])


def _compose_many(a: np.ndarray, bs: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.column_stack([a[0] + c * bs[:, 0] - s * bs[:, 1], a[1] + s * bs[:, 0] + c * bs[:, 1],
                            wrap(a[2] + bs[:, 2])])


def surface_normals(pts: np.ndarray, max_gap: float, tolerance: np.ndarray) -> np.ndarray:
    """Unit normals of the surface each point lies on, from a total-least-squares line through it and its two
    neighbours either side in beam order (the smaller principal axis of the five); rows of zeros where there is no
    line: a step between them over max_gap (a depth jump), or their rms distance from the line over the point's
    `tolerance` (a corner, clutter), or fewer than five points."""
    out = np.zeros_like(pts, dtype=float)
    if len(pts) < 5:
        return out
    win = np.stack([pts[k:len(pts) - 4 + k] for k in range(5)])  # (5, N-4, 2): point i+2 and its neighbours
    d = win - win.mean(axis=0)
    sxx, syy = np.mean(d[..., 0] ** 2, axis=0), np.mean(d[..., 1] ** 2, axis=0)
    sxy = np.mean(d[..., 0] * d[..., 1], axis=0)
    half, mid = 0.5 * (sxx - syy), 0.5 * (sxx + syy)
    lam_min = mid - np.hypot(half, sxy)
    step = np.hypot(*np.diff(win, axis=0).transpose(2, 0, 1)).max(axis=0)
    ok = (step <= max_gap) & (mid > 0.0) & (np.sqrt(np.maximum(lam_min, 0.0)) <= tolerance[2:-2])
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the line's direction (the larger principal axis)
    out[2:-2][ok] = np.column_stack([-np.sin(phi[ok]), np.cos(phi[ok])])
    return out
