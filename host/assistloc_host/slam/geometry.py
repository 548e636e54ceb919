"""SE(2) helpers: poses are (x, y, yaw) arrays; compose, invert, relate, transform points."""

from __future__ import annotations

import numpy as np


def wrap(a):
    """Angle(s) wrapped to (-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


def compose(a, b) -> np.ndarray:
    """a ⊕ b: pose b expressed in frame a, returned in a's parent frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def inverse(a) -> np.ndarray:
    """a⁻¹ such that a ⊕ a⁻¹ = identity."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def relative(a, b) -> np.ndarray:
    """a⁻¹ ⊕ b: pose b seen from pose a."""
    return compose(inverse(a), b)


def transform_points(pose, pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) in the frame of pose -> parent frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty_like(pts, dtype=float)
    out[:, 0] = pose[0] + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = pose[1] + s * pts[:, 0] + c * pts[:, 1]
    return out
