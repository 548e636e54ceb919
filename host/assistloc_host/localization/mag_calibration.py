"""Magnetometer hard/soft-iron calibration by a least-squares ellipse fit, and heading from the corrected field.

The robot stays level, so only the horizontal axes matter: samples from a full turn lie on an ellipse
(m - c)^T A (m - c) = 1 (c: hard iron, A: soft iron). The correction W = r0 * sqrt(A) maps it back onto a circle
of radius r0 (gauss). Heading: yaw = north_yaw - declination - atan2(m_y, m_x) - mounting_yaw.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

HMC5883L_OVERFLOW = -4096
HMC5883L_LSB_PER_GAUSS = 1090.0  # default gain (config B = 0x20)
SECTORS = 12  # a fit needs samples in every 30 degree sector of the corrected circle


class MagCalibrationError(ValueError):
    """The samples cannot give a calibration (too few, not a full turn, not an ellipse)."""


@dataclass(frozen=True, slots=True)
class MagFitQuality:
    samples_used: int
    samples_rejected: int
    radius_gauss: float  # horizontal field strength after correction
    radius_rms: float  # RMS of |corrected| / radius - 1 over the used samples
    sectors_covered: int  # of SECTORS


class MagCalibration:
    """Hard/soft-iron correction plus heading parameters. Build with `fit`, or `from_dict` from stored config."""

    def __init__(
        self,
        center: tuple[float, float] = (0.0, 0.0),
        soft_iron: np.ndarray | None = None,
        radius_gauss: float = 0.0,
        declination: float = 0.0,
        mounting_yaw: float = 0.0,
        north_yaw: float = math.pi / 2,
        lsb_per_gauss: float = HMC5883L_LSB_PER_GAUSS,
        magnitude_tolerance: float = 0.15,
        quality: MagFitQuality | None = None,
        motor_field: np.ndarray | None = None,
    ):
        self.center = (float(center[0]), float(center[1]))
        self.soft_iron = np.eye(2) if soft_iron is None else np.asarray(soft_iron, float).reshape(2, 2)
        self.radius_gauss = float(radius_gauss)
        self.declination = float(declination)
        self.mounting_yaw = float(mounting_yaw)
        self.north_yaw = float(north_yaw)  # yaw of geographic north in the map frame (ENU map: pi/2)
        self.lsb_per_gauss = float(lsb_per_gauss)
        self.magnitude_tolerance = float(magnitude_tolerance)
        self.quality = quality
        # (2, 2) gauss per stall current, left and right motor, raw x and y (localization.motor_field); None: not
        # identified, nothing subtracted
        self.motor_field = None if motor_field is None else np.asarray(motor_field, float).reshape(2, 2)
        self.rejected = {"overflow": 0, "magnitude": 0}
        (self._w11, self._w12), (self._w21, self._w22) = self.soft_iron.tolist()

    # -- fitting ------------------------------------------------------------------------------------------
    @classmethod
    def fit(cls, samples: Iterable, min_samples: int = 30, **heading_params) -> MagCalibration:
        """Fit hard and soft iron to raw register samples (x, y[, z]) from at least one full turn."""
        lsb = heading_params.get("lsb_per_gauss", HMC5883L_LSB_PER_GAUSS)
        raw = np.asarray(list(samples), dtype=float)
        if raw.ndim != 2 or raw.shape[1] < 2:
            raise MagCalibrationError("samples must be a sequence of (x, y[, z]) register values")
        raw = raw[np.all(raw[:, :2] != HMC5883L_OVERFLOW, axis=1) & np.all(np.isfinite(raw[:, :2]), axis=1)]
        m = raw[:, :2] / lsb
        if len(m) < min_samples:
            raise MagCalibrationError(f"{len(m)} valid samples, need at least {min_samples}")
        keep = np.ones(len(m), bool)
        for _ in range(2):  # fit, drop samples off the ellipse (local disturbances), refit
            center, shape = _fit_ellipse(m[keep])
            r = _normalised_radius(m, center, shape)
            dev = np.abs(r[keep] - 1.0)
            limit = max(0.02, 4.0 * 1.4826 * float(np.median(dev)))
            keep = np.abs(r - 1.0) <= limit
            if keep.sum() < min_samples:
                raise MagCalibrationError("too many samples far off the fitted ellipse: disturbed field")
        center, shape = _fit_ellipse(m[keep])
        evals, evecs = np.linalg.eigh(shape)
        radius = float(np.prod(evals) ** -0.25)  # geometric mean of the semi-axes
        soft = radius * (evecs * np.sqrt(evals)) @ evecs.T
        corrected = (m[keep] - center) @ soft.T
        angles = np.arctan2(corrected[:, 1], corrected[:, 0])
        sectors = int(np.unique(np.floor((angles + math.pi) / (2 * math.pi) * SECTORS).astype(int) % SECTORS).size)
        if sectors < SECTORS:
            raise MagCalibrationError(f"samples cover {sectors} of {SECTORS} heading sectors: turn a full circle")
        rr = np.hypot(corrected[:, 0], corrected[:, 1]) / radius
        quality = MagFitQuality(int(keep.sum()), int((~keep).sum()), radius,
                                float(np.sqrt(np.mean((rr - 1.0) ** 2))), sectors)
        return cls(tuple(center), soft, radius, quality=quality, **heading_params)

    # -- use ----------------------------------------------------------------------------------------------
    def corrected(self, raw_x: float, raw_y: float, currents: tuple[float, float] | None = None
                  ) -> tuple[float, float]:
        """Horizontal field in gauss, sensor axes, hard and soft iron removed, and with the motors' normalised
        currents (localization.motor_field) their field too when the coupling is identified."""
        mx = raw_x / self.lsb_per_gauss - self.center[0]
        my = raw_y / self.lsb_per_gauss - self.center[1]
        k = self.motor_field
        if k is not None and currents is not None:
            mx -= currents[0] * k[0, 0] + currents[1] * k[1, 0]
            my -= currents[0] * k[0, 1] + currents[1] * k[1, 1]
        return self._w11 * mx + self._w12 * my, self._w21 * mx + self._w22 * my

    def body_field(self, raw: tuple, currents: tuple[float, float] | None = None) -> tuple[float, float] | None:
        """Calibrated horizontal field in base_link (gauss): the corrected field rotated by the mounting yaw, so
        that heading = north_yaw - declination - atan2(b_y, b_x). None for overflow. No magnitude gate: a map of
        the field (localization.magnetic_map) knows the disturbed places."""
        if raw[0] == HMC5883L_OVERFLOW or raw[1] == HMC5883L_OVERFLOW:
            return None
        cx, cy = self.corrected(raw[0], raw[1], currents)
        c, s = math.cos(self.mounting_yaw), math.sin(self.mounting_yaw)
        return c * cx - s * cy, s * cx + c * cy

    def field_sigma(self, floor: float = 0.002) -> float:
        """Per-component noise of the calibrated field (gauss): the spin's scatter about its fitted circle
        (radius_rms x radius), at least `floor`, the HMC5883L's 2 mG noise floor (datasheet)."""
        q = self.quality
        return max(floor, q.radius_rms * q.radius_gauss) if q is not None else floor

    def heading(self, raw: tuple, currents: tuple[float, float] | None = None) -> float | None:
        """Map-frame yaw (rad, wrapped) from one raw sample (x, y[, z]); None for overflow or a disturbed
        field (horizontal magnitude off the calibrated radius by more than magnitude_tolerance)."""
        rx, ry = raw[0], raw[1]
        if rx == HMC5883L_OVERFLOW or ry == HMC5883L_OVERFLOW:
            self.rejected["overflow"] += 1
            return None
        cx, cy = self.corrected(rx, ry, currents)
        if self.radius_gauss > 0.0:
            ratio = math.hypot(cx, cy) / self.radius_gauss
            if not abs(ratio - 1.0) <= self.magnitude_tolerance:
                self.rejected["magnitude"] += 1
                return None
        yaw = self.north_yaw - self.declination - math.atan2(cy, cx) - self.mounting_yaw
        return math.atan2(math.sin(yaw), math.cos(yaw))

    # -- storage ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        extra = {} if self.motor_field is None else {"motor_field_gauss_per_stall": self.motor_field.tolist()}
        return {
            "center_gauss": list(self.center),
            "soft_iron": self.soft_iron.tolist(),
            "radius_gauss": self.radius_gauss,
            "declination": self.declination,
            "mounting_yaw": self.mounting_yaw,
            "north_yaw": self.north_yaw,
            "lsb_per_gauss": self.lsb_per_gauss,
            "magnitude_tolerance": self.magnitude_tolerance,
            **extra,
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> MagCalibration:
        try:
            return cls(
                center=tuple(data["center_gauss"]),
                soft_iron=np.asarray(data["soft_iron"], float),
                radius_gauss=float(data["radius_gauss"]),
                declination=float(data.get("declination", 0.0)),
                mounting_yaw=float(data.get("mounting_yaw", 0.0)),
                north_yaw=float(data.get("north_yaw", math.pi / 2)),
                lsb_per_gauss=float(data.get("lsb_per_gauss", HMC5883L_LSB_PER_GAUSS)),
                magnitude_tolerance=float(data.get("magnitude_tolerance", 0.15)),
                # absent from calibrations stored before it was identified: nothing subtracted
                motor_field=(None if data.get("motor_field_gauss_per_stall") is None
                             else np.asarray(data["motor_field_gauss_per_stall"], float).reshape(2, 2)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MagCalibrationError(f"stored magnetometer calibration is incomplete or malformed: {exc}") from None


def _fit_ellipse(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conic x^2 + b xy + c y^2 + d x + e y + f = 0 by linear least squares (centred, scaled coordinates);
    returns centre and the shape matrix A of (m - c)^T A (m - c) = 1."""
    mean = m.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((m - mean) ** 2, axis=1))))
    if not scale > 1e-3:  # gauss; about one LSB
        raise MagCalibrationError("the samples barely change: the sensor is not turning or not reading")
    x, y = ((m - mean) / scale).T
    design = np.column_stack([x * y, y * y, x, y, np.ones_like(x)])
    (b, c, d, e, f), *_ = np.linalg.lstsq(design, -x * x, rcond=None)
    conic = np.array([[1.0, b / 2], [b / 2, c]])
    if np.linalg.det(conic) <= 0.0:
        raise MagCalibrationError("samples do not lie on an ellipse")
    center = -0.5 * np.linalg.solve(conic, [d, e])
    k = center @ conic @ center - f
    if k <= 0.0:
        raise MagCalibrationError("samples do not lie on an ellipse")
    return mean + scale * center, conic / (k * scale * scale)


def _normalised_radius(m: np.ndarray, center: np.ndarray, shape: np.ndarray) -> np.ndarray:
    e = m - center
    return np.sqrt(np.einsum("ij,jk,ik->i", e, shape, e))
