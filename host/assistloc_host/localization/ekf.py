"""Fusion EKF on filterpy: state (x, y, yaw, v, w) in the map frame, unicycle constant-velocity model.

Prediction integrates the arc exactly (x += v/w (sin(yaw + w dt) - sin yaw), ...) with F its Jacobian and
Q = diag(q) dt. Sensors are configured like robot_localization: which state components a message measures,
absolute or differential, fixed or per-message covariance, a Mahalanobis gate and a timeout. Every update keeps
a snapshot; a late measurement rewinds to the snapshot before it and replays the later ones, so the estimate
does not depend on arrival order.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

STATE = ("x", "y", "yaw", "v", "w")
YAW = 2

# Outcomes of `FusionEKF.process` (also the keys of `FusionEKF.stats[sensor]`).
APPLIED = "applied"
REJECTED_NOT_FINITE = "not_finite"
REJECTED_BAD_COVARIANCE = "bad_covariance"  # R not symmetric or a variance <= 0
REJECTED_TIMEOUT = "timed_out"
REJECTED_TOO_OLD = "older_than_history"
REJECTED_MAHALANOBIS = "mahalanobis"
REFERENCE_ONLY = "differential_reference"  # first message of a differential sensor, or after a gap
OUTCOMES = (APPLIED, REJECTED_NOT_FINITE, REJECTED_BAD_COVARIANCE, REJECTED_TIMEOUT, REJECTED_TOO_OLD,
            REJECTED_MAHALANOBIS, REFERENCE_ONLY)


def wrap_angle(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class SensorConfig:
    """One input. `components` names the state entries the message vector holds, in order. A differential
    sensor sends poses (a subset of x, y, yaw); consecutive poses become a (v and/or w) measurement."""

    components: tuple[str, ...]
    differential: bool = False
    covariance: tuple | None = None  # fixed R (k x k nested tuples or diagonal k-tuple); None: R per message
    mahalanobis: float = math.inf  # reject when sqrt(y^T S^-1 y) exceeds this
    timeout: float = 0.5  # s: later than this behind the newest measurement is rejected; silent this long is stale

    def __post_init__(self):
        if not self.components or any(c not in STATE for c in self.components):
            raise ValueError(f"sensor components {self.components!r} must be a non-empty subset of {STATE}")
        if len(set(self.components)) != len(self.components):
            raise ValueError(f"sensor components {self.components!r} repeat an entry")
        if self.differential and (not set(self.components) <= {"x", "y", "yaw"}
                                  or ("x" in self.components) != ("y" in self.components)):
            raise ValueError("a differential sensor measures a pose: x and y, and/or yaw")
        if not self.mahalanobis > 0.0 or not self.timeout > 0.0:
            raise ValueError("mahalanobis threshold and timeout must be > 0")

    def fixed_covariance(self) -> np.ndarray | None:
        if self.covariance is None:
            return None
        r = np.asarray(self.covariance, float)
        k = len(self.components)
        if r.shape == (k,):
            r = np.diag(r)
        if r.shape != (k, k):
            raise ValueError(f"sensor covariance must be {k}x{k} or a {k}-vector of variances")
        return r


def default_sensors() -> dict[str, SensorConfig]:
    """The five inputs of the issue; thesis-like choices (odometry twist, magnetometer yaw, GoT x y, SLAM pose)."""
    return {
        "odometry": SensorConfig(("v", "w"), timeout=0.5),
        "magnetometer": SensorConfig(("yaw",), covariance=(math.radians(2.0) ** 2,), mahalanobis=5.0),
        "got": SensorConfig(("x", "y"), mahalanobis=4.0, timeout=1.0),
        "got_patched": SensorConfig(("x", "y"), mahalanobis=4.0, timeout=1.0),
        "slam": SensorConfig(("x", "y", "yaw"), mahalanobis=6.0, timeout=1.0),
    }


@dataclass(frozen=True)
class FusionConfig:
    """Process noise q (per state, variance per second), initial state and covariance, rewind history."""

    sensors: Mapping[str, SensorConfig] = field(default_factory=default_sensors)
    # x, y, yaw: small unmodelled motion; v, w: random walks sized for ~1 m/s^2 and ~3 rad/s^2 manoeuvres
    # (q ~ accel^2 * ramp time).
    process_noise: tuple[float, float, float, float, float] = (1e-4, 1e-4, 1e-4, 0.5, 2.0)
    initial_state: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    initial_covariance: tuple[float, float, float, float, float] = (100.0, 100.0, math.pi**2, 1.0, 1.0)
    history_s: float = 1.0

    def __post_init__(self):
        for name in ("process_noise", "initial_state", "initial_covariance"):
            values = getattr(self, name)
            if len(values) != 5 or not all(math.isfinite(v) for v in values):
                raise ValueError(f"fusion config: {name} needs 5 finite numbers ({', '.join(STATE)})")
        if min(self.process_noise) < 0.0 or min(self.initial_covariance) <= 0.0:
            raise ValueError("fusion config: process noise must be >= 0 and initial covariance > 0")
        if not self.history_s > 0.0:
            raise ValueError("fusion config: history_s must be > 0")


def default_config(**changes) -> FusionConfig:
    return replace(FusionConfig(), **changes)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    t: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    cov: np.ndarray  # 5x5 over (x, y, yaw, v, w)

    @property
    def pose_cov(self) -> np.ndarray:
        return self.cov[:3, :3]


def unicycle_arc(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact constant-(v, w) motion over dt and its Jacobian F = d x' / d x."""
    px, py, yaw, v, w = x[0, 0], x[1, 0], x[2, 0], x[3, 0], x[4, 0]
    f = np.eye(5)
    s0, c0 = math.sin(yaw), math.cos(yaw)
    if abs(w) > 1e-9:
        yaw1 = yaw + w * dt
        s1, c1 = math.sin(yaw1), math.cos(yaw1)
        k = v / w
        nx, ny = px + k * (s1 - s0), py - k * (c1 - c0)
        f[0, 2], f[1, 2] = k * (c1 - c0), k * (s1 - s0)
        f[0, 3], f[1, 3] = (s1 - s0) / w, -(c1 - c0) / w
        f[0, 4] = k * dt * c1 - k * (s1 - s0) / w
        f[1, 4] = k * dt * s1 + k * (c1 - c0) / w
    else:
        yaw1 = yaw
        nx, ny = px + v * dt * c0, py + v * dt * s0
        f[0, 2], f[1, 2] = -v * dt * s0, v * dt * c0
        f[0, 3], f[1, 3] = dt * c0, dt * s0
        f[0, 4], f[1, 4] = -0.5 * v * dt * dt * s0, 0.5 * v * dt * dt * c0
    f[2, 4] = dt
    return np.array([[nx], [ny], [wrap_angle(yaw1)], [v], [w]]), f


class _UnicycleEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear motion model in predict_x (filterpy's predict is linear)."""

    def __init__(self):
        super().__init__(dim_x=5, dim_z=1)
        self._next_x = self.x

    def predict_x(self, u=0):
        self.x = self._next_x


class _Sensor:
    """Per-sensor runtime data: selection matrix, residual with yaw wrapped, fixed R."""

    def __init__(self, name: str, config: SensorConfig, order: int):
        self.name = name
        self.config = config
        self.order = order
        measured = config.components
        if config.differential:
            comps = set(config.components)
            measured = (("v",) if {"x", "y"} <= comps else ()) + (("w",) if "yaw" in comps else ())
        self.measured = measured
        self.H = np.zeros((len(measured), 5))
        self.H[range(len(measured)), [STATE.index(c) for c in measured]] = 1.0
        self.yaw_row = measured.index("yaw") if "yaw" in measured else None
        self.fixed_R = config.fixed_covariance()  # of the message itself (a pose, for a differential sensor)
        self.k = len(config.components)

    def hjacobian(self, x):
        return self.H

    def hx(self, x):
        return self.H @ x

    def residual(self, z, hx):
        y = z - hx
        if self.yaw_row is not None:
            y[self.yaw_row, 0] = wrap_angle(y[self.yaw_row, 0])
        return y


class _Record:
    """One message and the filter state right after it (its posterior, or its prior if it was rejected)."""

    __slots__ = ("t", "sensor", "z", "R", "x", "P", "outcome")

    def __init__(self, t, sensor, z, R):
        self.t, self.sensor, self.z, self.R = t, sensor, z, R
        self.x = self.P = None
        self.outcome = None


class FusionEKF:
    """`process(sensor, t, z, R)` in any order; `pose_at(t)` inside the history; `stats` per sensor."""

    def __init__(self, config: FusionConfig | None = None):
        self.config = config or FusionConfig()
        self._sensors = {n: _Sensor(n, c, i) for i, (n, c) in enumerate(sorted(self.config.sensors.items()))}
        self._q = np.diag(self.config.process_noise)
        self._kf = _UnicycleEKF()
        self._records: list[_Record] = []
        self._keys: list[tuple] = []
        self._seq = 0
        self._base: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, x, P) before the oldest record
        self._base_is_prior = True
        self._diff_ref: dict[str, _Record] = {}  # newest trimmed message of each differential sensor
        self._newest = -math.inf
        self._last_seen: dict[str, float] = {}
        self.stats = {n: dict.fromkeys(OUTCOMES, 0) for n in self._sensors}

    # -- input ----------------------------------------------------------------------------------------------
    def process(self, sensor: str, t: float, z: Sequence[float], R=None) -> str:
        """Apply one measurement taken at t; returns an outcome constant (APPLIED, REJECTED_...)."""
        s = self._sensors.get(sensor)
        if s is None:
            raise ValueError(f"unknown sensor {sensor!r}; configured: {sorted(self._sensors)}")
        zc = np.asarray(z, float).reshape(-1, 1)
        if zc.shape[0] != s.k:
            raise ValueError(f"sensor {sensor!r} measures {s.config.components}, got {zc.shape[0]} value(s)")
        if s.fixed_R is not None:
            Rm = s.fixed_R
        else:
            if R is None:
                raise ValueError(f"sensor {sensor!r} takes its covariance from the message: pass R")
            Rm = np.asarray(R, float)
            if Rm.shape == (s.k,):
                Rm = np.diag(Rm)
            if Rm.shape != (s.k, s.k):
                raise ValueError(f"sensor {sensor!r}: R must be {s.k}x{s.k}, got shape {Rm.shape}")
        stats = self.stats[sensor]
        if not (math.isfinite(t) and np.isfinite(zc).all() and np.isfinite(Rm).all()):
            stats[REJECTED_NOT_FINITE] += 1
            return REJECTED_NOT_FINITE
        if Rm is not s.fixed_R and (Rm.diagonal().min() <= 0.0 or abs(Rm - Rm.T).max() > 1e-9 * abs(Rm).max()):
            stats[REJECTED_BAD_COVARIANCE] += 1
            return REJECTED_BAD_COVARIANCE
        if t < self._newest - s.config.timeout:
            stats[REJECTED_TIMEOUT] += 1
            return REJECTED_TIMEOUT
        if self._base is not None and t < self._base[0] and not self._base_is_prior:
            stats[REJECTED_TOO_OLD] += 1
            return REJECTED_TOO_OLD
        if self._base is None or (self._base_is_prior and t < self._base[0]):
            # The prior holds at whichever time the oldest message has, so start-up order does not matter.
            c = self.config
            self._base = (t, np.asarray(c.initial_state, float).reshape(5, 1), np.diag(c.initial_covariance))

        key = (t, s.order, self._seq)
        self._seq += 1
        record = _Record(t, s, zc, Rm)
        i = bisect.bisect(self._keys, key)
        self._keys.insert(i, key)
        self._records.insert(i, record)
        for j in range(i, len(self._records)):
            self._apply(j)
        stats[record.outcome] += 1
        if t > self._newest:
            self._newest = t
            self._trim()
        self._last_seen[sensor] = max(t, self._last_seen.get(sensor, -math.inf))
        return record.outcome

    def stale_sensors(self, t: float) -> list[str]:
        """Sensors with no measurement within their timeout before t (never seen counts as stale)."""
        return [n for n, s in self._sensors.items() if t - self._last_seen.get(n, -math.inf) > s.config.timeout]

    # -- output ---------------------------------------------------------------------------------------------
    def pose_at(self, t: float) -> PoseEstimate:
        """State and covariance at t (predicted from the last update at or before t)."""
        if self._base is None:
            raise ValueError("the filter has no measurement yet")
        i = bisect.bisect(self._keys, (t, math.inf, 0))
        if i == 0:
            t0, x, P = self._base
            if t < t0:
                raise ValueError(f"t = {t:.6f} s is before the filter history (starts {t0:.6f} s)")
        else:
            r = self._records[i - 1]
            t0, x, P = r.t, r.x, r.P
        if t > t0:
            x, F = unicycle_arc(x, t - t0)
            P = F @ P @ F.T + self._q * (t - t0)
        v = x[:, 0].tolist()
        return PoseEstimate(t, v[0], v[1], v[2], v[3], v[4], P)

    @property
    def time(self) -> float:
        return self._newest

    @property
    def started(self) -> bool:
        """True once a measurement arrived; before that the estimate is the configured prior."""
        return self._base is not None

    # -- internals ------------------------------------------------------------------------------------------
    def _apply(self, j: int) -> None:
        """Predict from the state before record j to its time, update with it, store the posterior."""
        record = self._records[j]
        t0, x, P = self._base if j == 0 else (self._records[j - 1].t, self._records[j - 1].x,
                                               self._records[j - 1].P)
        kf = self._kf
        dt = record.t - t0
        if dt > 0.0:
            kf._next_x, kf.F = unicycle_arc(x, dt)
            kf.x, kf.P, kf.Q = x, P, self._q * dt
            kf.predict()
            x, P = kf.x, kf.P
        s = record.sensor
        z, R = record.z, record.R
        if s.config.differential:
            z, R = self._differentiate(j, x)
            if z is None:
                record.x, record.P, record.outcome = x, P, REFERENCE_ONLY
                return
        kf.x, kf.P = x, P
        kf.update(z, s.hjacobian, s.hx, R, residual=s.residual)
        if kf.mahalanobis > s.config.mahalanobis or not np.isfinite(kf.x).all():
            record.x, record.P, record.outcome = x, P, REJECTED_MAHALANOBIS
            return
        xn = kf.x
        xn[YAW, 0] = wrap_angle(xn[YAW, 0])
        record.x, record.P, record.outcome = xn, 0.5 * (kf.P + kf.P.T), APPLIED

    def _differentiate(self, j: int, x: np.ndarray):
        """(v, w) from this pose message and the previous one of the same sensor; None if there is none."""
        record = self._records[j]
        s = record.sensor
        prev = next((self._records[i] for i in range(j - 1, -1, -1) if self._records[i].sensor is s),
                    self._diff_ref.get(s.name))
        if prev is None:
            return None, None
        dt = record.t - prev.t
        if not 0.0 < dt <= s.config.timeout:
            return None, None
        comps = s.config.components
        cur = dict(zip(comps, record.z[:, 0]))
        old = dict(zip(comps, prev.z[:, 0]))
        var = np.diag(record.R) + np.diag(prev.R)
        zs, rs = [], []
        if "v" in s.measured:
            yaw = cur.get("yaw", x[YAW, 0])
            dx, dy = cur["x"] - old["x"], cur["y"] - old["y"]
            zs.append((dx * math.cos(yaw) + dy * math.sin(yaw)) / dt)
            rs.append(0.5 * (var[comps.index("x")] + var[comps.index("y")]) / (dt * dt))
        if "w" in s.measured:
            zs.append(wrap_angle(cur["yaw"] - old["yaw"]) / dt)
            rs.append(var[comps.index("yaw")] / (dt * dt))
        return np.array(zs).reshape(-1, 1), np.diag(rs)

    def _trim(self) -> None:
        horizon = self._newest - self.config.history_s
        n = bisect.bisect(self._keys, (horizon, -1, -1))
        if n == 0:
            return
        last = self._records[n - 1]
        for r in self._records[:n]:
            if r.sensor.config.differential:
                self._diff_ref[r.sensor.name] = r
        self._base = (last.t, last.x, last.P)
        self._base_is_prior = False
        del self._records[:n], self._keys[:n]
