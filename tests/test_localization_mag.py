"""Magnetometer ellipse-fit calibration against simulated hard/soft-iron distortion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.localization import MagCalibration, MagCalibrationError
from assistloc_host.localization.ekf import wrap_angle

LSB = 1090.0
H, Z = 0.17, 0.47  # gauss, horizontal and vertical (Denmark)
SOFT = np.array([[1.18, 0.09], [0.09, 0.86]])
HARD = np.array([0.08, -0.11])
DECLINATION = 0.0587  # AAU, thesis
NORTH_YAW = math.pi / 2


def raw_at(yaw, rng, mounting_yaw=0.0, noise_lsb=2.0, scale=1.0):
    """Register values (x, y, z) for a level robot at yaw; `scale` multiplies the field (a disturbance)."""
    a = NORTH_YAW - DECLINATION - yaw - mounting_yaw
    field = scale * H * np.array([math.cos(a), math.sin(a)])
    xy = (SOFT @ field + HARD) * LSB + rng.normal(0.0, noise_lsb, 2)
    return int(round(xy[0])), int(round(xy[1])), int(round(-Z * LSB))


def spin(rng, turns=1.1, n=200, **kw):
    return [raw_at(a, rng, **kw) for a in np.linspace(0.0, turns * 2 * math.pi, n)]


def heading_rmse_deg(estimate, rng, **kw):
    yaws = rng.uniform(-math.pi, math.pi, 2000)
    err = [wrap_angle(estimate(raw_at(y, rng, **kw)) - y) for y in yaws]
    return math.degrees(math.sqrt(np.mean(np.square(err))))


def test_heading_rmse_after_calibration_is_below_one_degree():
    rng = np.random.default_rng(1)
    cal = MagCalibration.fit(spin(rng), declination=DECLINATION, north_yaw=NORTH_YAW)
    after = heading_rmse_deg(cal.heading, rng)
    naive = lambda raw: wrap_angle(NORTH_YAW - DECLINATION - math.atan2(raw[1], raw[0]))  # noqa: E731
    before = heading_rmse_deg(naive, rng)
    assert after <= 1.0, f"heading RMSE after calibration {after:.2f} deg"
    assert before > 20.0, f"the distortion should matter: {before:.1f} deg before calibration"
    assert cal.quality.sectors_covered == 12 and cal.quality.radius_rms < 0.02
    assert cal.radius_gauss == pytest.approx(H * math.sqrt(np.linalg.det(SOFT)), rel=0.02)
    assert cal.center == pytest.approx(tuple(HARD), abs=0.002)


def test_mounting_offset_is_applied():
    rng = np.random.default_rng(2)
    mount = math.radians(90.0)
    cal = MagCalibration.fit(spin(rng, mounting_yaw=mount), declination=DECLINATION, mounting_yaw=mount)
    assert heading_rmse_deg(cal.heading, rng, mounting_yaw=mount) <= 1.0


def test_disturbed_samples_are_dropped_from_the_fit_and_rejected_in_use():
    rng = np.random.default_rng(3)
    samples = spin(rng)
    for k in range(40, 50):  # passing a steel cabinet during the spin
        samples[k] = raw_at(k / 200 * 1.1 * 2 * math.pi, rng, scale=1.6)
    cal = MagCalibration.fit(samples, declination=DECLINATION)
    assert cal.quality.samples_rejected >= 10
    assert heading_rmse_deg(cal.heading, rng) <= 1.0
    assert cal.heading(raw_at(0.3, rng, scale=1.4)) is None
    assert cal.heading((-4096, 10, 10)) is None
    assert cal.rejected == {"overflow": 1, "magnitude": 1}
    assert cal.heading(raw_at(0.3, rng)) == pytest.approx(0.3, abs=math.radians(3.0))


def test_half_turn_is_not_enough():
    rng = np.random.default_rng(4)
    with pytest.raises(MagCalibrationError, match="of 12 heading sectors"):
        MagCalibration.fit(spin(rng, turns=0.5))
    with pytest.raises(MagCalibrationError, match="need at least"):
        MagCalibration.fit(spin(rng, n=10))
    with pytest.raises(MagCalibrationError, match="not turning"):
        MagCalibration.fit([(100, 200, 0)] * 50)


def test_stored_calibration_round_trips():
    rng = np.random.default_rng(5)
    cal = MagCalibration.fit(spin(rng), declination=DECLINATION)
    again = MagCalibration.from_dict(cal.to_dict())
    raw = raw_at(1.0, rng)
    assert again.heading(raw) == cal.heading(raw)
    with pytest.raises(MagCalibrationError, match="malformed"):
        MagCalibration.from_dict({"center_gauss": [0, 0]})
