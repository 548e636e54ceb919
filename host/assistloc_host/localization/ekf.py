"""Unicycle EKF: state (x, y, yaw, v, w), exact constant-(v, w) arc prediction, linearised Kalman update.

predict(t): x += v/w (sin(yaw + w dt) - sin yaw), y -= v/w (cos(yaw + w dt) - cos yaw), yaw += w dt, with
P = F P F^T + Q dt, F the arc's Jacobian and Q = diag(q). update(z, R, H): K = P H^T (H P H^T + R)^-1,
x += K (z - h(x)), Joseph-form covariance (I - K H) P (I - K H)^T + K R K^T, symmetrised, yaw wrapped.

Written out rather than on filterpy's ExtendedKalmanFilter: its predict is linear (the motion model had to be
passed in through its internals) and its update is these few lines of matrix algebra, so it gave an indirection
and no help. S^-1 is still scipy.linalg.inv, the routine filterpy used, so the estimates are unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import scipy.linalg

STATE = ("x", "y", "yaw", "v", "w")
YAW = 2
_I5 = np.eye(5)
_I5.flags.writeable = False  # copied where a Jacobian starts from it (a copy is cheaper than np.eye)


def wrap_angle(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def unicycle_arc(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact constant-(v, w) motion of the 5x1 state over dt and its Jacobian F = d x' / d x."""
    px, py, yaw, v, w = x[:, 0].tolist()  # Python floats: the same IEEE arithmetic as numpy scalars, faster
    f = _I5.copy()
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
        # straight line; the w column is the limit of the arc's as w -> 0
        yaw1 = yaw
        nx, ny = px + v * dt * c0, py + v * dt * s0
        f[0, 2], f[1, 2] = -v * dt * s0, v * dt * c0
        f[0, 3], f[1, 3] = dt * c0, dt * s0
        f[0, 4], f[1, 4] = -0.5 * v * dt * dt * s0, 0.5 * v * dt * dt * c0
    f[2, 4] = dt
    return np.array([[nx], [ny], [wrap_angle(yaw1)], [v], [w]]), f


def unicycle_predict(x: np.ndarray, P: np.ndarray, Q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, P) after dt of unicycle motion with process noise Q per second: (f(x), F P F^T + Q dt)."""
    x1, F = unicycle_arc(x, dt)
    return x1, F @ P @ F.T + Q * dt


class Innovation(NamedTuple):
    """Result of one update: whether it changed the state, and sqrt(y^T S^-1 y) of its innovation y."""

    applied: bool
    mahalanobis: float


class UnicycleEKF:
    """The filter at time t: `predict(t)` moves it forward, `update(z, R, H)` corrects it at its time."""

    def __init__(self, t: float, x: Sequence[float] | np.ndarray, P: np.ndarray, q: Sequence[float] | np.ndarray):
        self.t = float(t)
        self.x = np.asarray(x, float).reshape(5, 1)
        self.P = np.asarray(P, float)
        q = np.asarray(q, float)
        self.Q = np.diag(q) if q.ndim == 1 else q  # variance per second
        if self.P.shape != (5, 5) or self.Q.shape != (5, 5):
            raise ValueError(f"UnicycleEKF needs a 5x5 P and Q (state {', '.join(STATE)})")

    def predict(self, t: float) -> None:
        """Unicycle motion from the filter's time to t (t earlier than the filter is an error)."""
        dt = t - self.t
        if dt < 0.0:
            raise ValueError(f"cannot predict back in time: filter at {self.t:.6f} s, asked for {t:.6f} s")
        if dt > 0.0:
            self.x, self.P = unicycle_predict(self.x, self.P, self.Q, dt)
        self.t = t

    def update(self, z: np.ndarray, R: np.ndarray, H: np.ndarray,
               h: Callable[[np.ndarray], np.ndarray] | None = None, angles: Sequence[int] = (),
               gate: float = math.inf) -> Innovation:
        """Measurement z (k x 1) = h(x) + N(0, R), H = dh/dx at the current state (h defaults to H x); residual
        rows in `angles` are wrapped. Left unapplied when the Mahalanobis distance exceeds gate or the posterior
        is not finite."""
        x, P = self.x, self.P
        PHT = P @ H.T
        S = H @ PHT + R
        SI = scipy.linalg.inv(S)
        K = PHT @ SI
        y = z - (H @ x if h is None else h(x))
        for row in angles:
            y[row, 0] = wrap_angle(y[row, 0])
        mahalanobis = math.sqrt((y.T @ SI @ y).item())
        x_new = x + K @ y
        if mahalanobis > gate or not np.isfinite(x_new).all():
            return Innovation(False, mahalanobis)
        x_new[YAW, 0] = wrap_angle(x_new[YAW, 0])
        I_KH = _I5 - K @ H
        P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
        self.x, self.P = x_new, 0.5 * (P_new + P_new.T)
        return Innovation(True, mahalanobis)
