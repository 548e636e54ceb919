"""Magnetic map: the horizontal field vector in the map frame over the floor, and the heading a magnetometer gives
against it.

The lead, whose SLAM-fused heading is the reference, rotates each calibrated body-frame field sample b into the map
frame, F = R(yaw) b, and adds its two components as the channels "x" and "y" of a cell GP (ranging.error_map):
the same pooled cells, Student-t blunder weights, type-II ML prior and variance that grows away from data as the
range-error map. `fit_prior` fits each component a constant mean: that constant pair is the earth field (with the
lead's calibration's constant rotation), the GP around it the building's anomaly. A client measuring b' at p has
yaw = angle(F(p)) - angle(b'), with variance var_angle(F(p)) + sigma_b^2 / |b'|^2; what the field map removes is
the building's anomaly, which a heading-error map cannot carry between magnetometers (each sees it through its
own calibration). A magnetometer's own constant offset (its mounting, the field at its calibration spot) stays a
constant, for the client filter's heading-bias state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from assistloc_host.ranging.error_map import CellGPMap, CellMapConfig

COMPONENTS = ("x", "y")  # map-frame field components, the map's channels
# A finer length-scale grid for `fit_prior` than the range map's (CellGPMap.prior_lengths: 1.0, 1.5, 2.5 m steps
# by 1.5-1.7 where the building anomaly's correlation length is, 1.9 m measured, docs/scenarios.md): the GP's
# extrapolation off the lead's path follows the length scale, and at a client's calibration spot 0.1-1.5 m off it the
# map's angle erred 6.9 deg RMS with the coarse grid, 4.5 deg with this one (14 replayed clients,
# docs/localization.md). Measured mixed on the clients' position, so not the default: `MagneticMap.prior_lengths`
FINE_PRIOR_LENGTHS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0)


@dataclass(frozen=True)
class MagneticMapConfig(CellMapConfig):
    """Field map settings, gauss. prior_sigma: the building anomaly's per-component spread before `fit_prior` (5.5
    uT measured indoors, docs/scenarios.md); max_error: the HMC5883L's +-1.3 G range at its default gain (no
    component beyond it is a field); within_cell_sigma: the anomaly's change across a 0.2 m cell (0.055 G over a
    1.9 m correlation length: 0.055 * 0.2 / 1.9)."""

    length_scale: float = 1.0
    prior_sigma: float = 0.055
    within_cell_sigma: float = 0.006
    max_error: float = 1.3


class MagneticMapError(ValueError):
    """A field sample the map cannot take (not finite, or out of the sensor's range)."""


class MagneticMap(CellGPMap):
    """F(p) = (F_x, F_y) in gauss, map frame. `add_field(...)` a lead sample, `heading(...)` a client's yaw."""

    config_class = MagneticMapConfig
    trend_slopes = False  # the mean is the earth field: a constant
    prior_sigmas = (0.003, 0.006, 0.012, 0.025, 0.05, 0.1, 0.2)

    def add_field(self, t: float, x: float, y: float, yaw: float, bx: float, by: float, field_var: float,
                  yaw_var: float = 0.0, pose_cov=None) -> bool:
        """One calibrated body-frame horizontal field sample (bx, by) (gauss, variance field_var per component)
        taken at (x, y) with heading yaw (variance yaw_var) and position covariance pose_cov (2x2): rotated into
        the map frame, the heading's uncertainty on the perpendicular component, the position's through the
        anomaly's expected gradient (`field_slope`). False (counted, `last_rejected`) for bad input."""
        if not all(math.isfinite(v) for v in (t, x, y, yaw, bx, by, field_var, yaw_var)) or field_var <= 0.0:
            self._reject(f"field sample not finite or without variance: t {t}, at ({x}, {y}), yaw {yaw}, "
                         f"field ({bx}, {by}), variance {field_var}, yaw variance {yaw_var}")
            return False
        c, s = math.cos(yaw), math.sin(yaw)
        fx, fy = c * bx - s * by, s * bx + c * by
        if max(abs(fx), abs(fy)) > self.config.max_error:  # both components or neither
            self._reject(f"field ({fx:.3g}, {fy:.3g}) G beyond max_error {self.config.max_error} G")
            return False
        # a position error dp moves each component by grad F_i . dp: E[(grad F_i . dp)^2] = slope^2 tr(P) for an
        # isotropic field whose gradient components have spread `slope` (the sample is not the field where it says)
        pos_var = 0.0
        if pose_cov is not None:
            pos_var = self.field_slope ** 2 * (float(pose_cov[0][0]) + float(pose_cov[1][1]))
        # d F / d yaw = (-F_y, F_x): a heading error of variance yaw_var moves F perpendicular to itself
        ok_x = self.add_error("x", t, x, y, fx, field_var + pos_var + yaw_var * fy * fy)
        ok_y = self.add_error("y", t, x, y, fy, field_var + pos_var + yaw_var * fx * fx)
        return ok_x and ok_y

    @property
    def field_slope(self) -> float:
        """Spread of a field component's gradient (G/m): the anomaly's change across one cell
        (`within_cell_sigma`, 0.055 G over a 1.9 m correlation length) per cell width."""
        return self.config.within_cell_sigma / self.config.cell

    @property
    def ready(self) -> bool:
        """Whether both components have a fitted prior (their earth-field mean): before it a heading is none."""
        return all(c in self.hyper for c in COMPONENTS)

    def earth_field(self) -> tuple[float, float] | None:
        """The fitted constant mean (F_x, F_y), gauss: the earth field as the lead's magnetometer sees it."""
        if not self.ready:
            return None
        return self.hyper["x"][0][0], self.hyper["y"][0][0]

    def field(self, x: float, y: float) -> tuple[float, float, float, float]:
        """(F_x, F_y, var F_x, var F_y) at (x, y)."""
        fx, vx = self.lookup("x", x, y)
        fy, vy = self.lookup("y", x, y)
        return fx, fy, vx, vy

    def angle(self, x: float, y: float) -> tuple[float, float] | None:
        """Direction of F at (x, y) and its variance (rad, rad^2), linearised; None before `fit_prior`."""
        if not self.ready:
            return None
        fx, fy, vx, vy = self.field(x, y)
        f2 = fx * fx + fy * fy
        if not f2 > 0.0:
            return None
        return math.atan2(fy, fx), (vx * fy * fy + vy * fx * fx) / (f2 * f2)

    def angle_gradient(self, x: float, y: float) -> tuple[float, float]:
        """Gradient of the mapped field's angle at (x, y) (rad/m), central differences one cell each way; (0, 0)
        before `fit_prior`."""
        h = self.config.cell
        a = [self.angle(x + dx, y + dy) for dx, dy in ((h, 0.0), (-h, 0.0), (0.0, h), (0.0, -h))]
        if any(v is None for v in a):
            return 0.0, 0.0
        return (math.remainder(a[0][0] - a[1][0], math.tau) / (2.0 * h),
                math.remainder(a[2][0] - a[3][0], math.tau) / (2.0 * h))

    def heading(self, x: float, y: float, bx: float, by: float, field_var: float) -> tuple[float, float] | None:
        """Yaw (rad, wrapped) and variance of a magnetometer at (x, y) measuring the calibrated body-frame field
        (bx, by) with per-component variance field_var: angle(F(p)) - angle(b). None before `fit_prior`; raises
        MagneticMapError for a non-finite or zero field."""
        parts = self.heading_parts(x, y, bx, by, field_var)
        return None if parts is None else (parts[0], parts[1] + parts[2])

    def heading_parts(self, x: float, y: float, bx: float, by: float,
                      field_var: float) -> tuple[float, float, float] | None:
        """`heading` with its variance in two: (yaw, the map's part, the sensor's part). The map's part is an
        error of the place (it repeats while the robot stays), the sensor's is white."""
        if not (math.isfinite(bx) and math.isfinite(by) and bx * bx + by * by > 0.0):
            raise MagneticMapError(f"body-frame field ({bx}, {by}) is not a finite non-zero vector")
        a = self.angle(x, y)
        if a is None:
            return None
        yaw = a[0] - math.atan2(by, bx)
        return math.atan2(math.sin(yaw), math.cos(yaw)), a[1], field_var / (bx * bx + by * by)

    def residual_length_heading(self) -> float:
        """Path length over which the map's heading error decorrelates: the longer of its components'."""
        return max(self.residual_length(c) for c in COMPONENTS)

    def covers(self, x: float, y: float, max_std: float) -> bool:
        """Whether the map's own heading uncertainty at (x, y) is below max_std (rad)."""
        a = self.angle(x, y)
        return a is not None and a[1] < max_std * max_std
