"""The magnetometer calibration procedure: spin in place slowly through more than one full turn, measured by
the wheel odometry, collecting raw MAG samples; then fit the ellipse. Optionally then an excitation in place (the
wheels rocked forward and back and turning both ways, so that the left and right motor currents change together and
against each other) and the motors' field per current fitted on it (localization.motor_field). Messages in, wheel
commands out."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.localization.mag_calibration import MagCalibration, MagCalibrationError
from assistloc_host.localization.motor_field import MotorFieldError, fit_motor_field
from assistloc_host.localization.odometry import OdometryConfig, WheelOdometry

SPINNING, FINISHED, FAILED = "spinning", "finished", "failed"
# The excitation: wheel speed targets (sign left, sign right) held EXCITE_STEP_S each, in this order: turning both
# ways, then forward and back (each a reversal of both currents, together or against each other); net motion none.
# The currents follow the wheels' acceleration (the firmware's ramp limit), not their speed, so short steps at a low
# speed keep them while the turn stays within a few degrees (the odometry's turn, which the fit takes, stays true).
EXCITE_PATTERN = ((-1.0, 1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, -1.0))
EXCITE_STEP_S = 0.15


class MagSpinCalibration:
    """Feed `on_hello()`, `add_odometry(...)`, `add_mag(...)`; send `command(t)` as CMD_WHEELS targets (rad/s)
    until `state` leaves SPINNING; then `result()` is the fitted calibration."""

    def __init__(
        self,
        odometry: OdometryConfig,
        turn_rate: float = 0.5,
        turns: float = 1.25,
        timeout_s: float = 60.0,
        excite_s: float = 0.0,
        excite_speed: float = 2.0,
        **fit_params,
    ):
        """excite_s: seconds of excitation after the spin (0: none, no motor field identified); excite_speed: its
        wheel speed targets (rad/s)."""
        if not turn_rate > 0.0 or not turns >= 1.0 or not timeout_s > 0.0:
            raise ValueError("turn_rate must be > 0 rad/s, turns >= 1 and timeout_s > 0")
        if not excite_s >= 0.0 or not excite_speed > 0.0:
            raise ValueError("excite_s must be >= 0 s and excite_speed > 0 rad/s")
        self.odometry_config = odometry
        self.turn_rate = float(turn_rate)
        self.turns = float(turns)
        self.timeout_s = float(timeout_s)
        self.fit_params = fit_params
        self.excite_s = float(excite_s)
        self.excite_speed = float(excite_speed)
        self.samples: list[tuple[int, int, int]] = []
        # excitation samples: raw (x, y), the odometry's yaw at the sample, the normalised currents
        self.excited: list[tuple[float, float, float, float, float]] = []
        self.motor_field_fit = None  # MotorFieldFit once identified
        self._excite_t0: float | None = None
        self._odo_t: tuple[float, float] | None = None  # (t, yaw) of the last odometry step
        self._odo_rate = 0.0
        self.rotation = 0.0  # rad turned so far (odometry)
        self.state = SPINNING
        self.failure = ""
        self._odo = WheelOdometry(odometry)
        self._started: float | None = None
        self._last_yaw: float | None = None
        self._result: MagCalibration | None = None
        # Wheel speeds for turning on the spot at turn_rate: +-w b / (2 r).
        self._left = -self.turn_rate * odometry.wheel_base / (2.0 * odometry.wheel_radius_left)
        self._right = self.turn_rate * odometry.wheel_base / (2.0 * odometry.wheel_radius_right)

    def on_hello(self) -> None:
        """The board restarted: its counters start again."""
        self._odo.reset()

    def add_odometry(self, t: float, left_counts: int, right_counts: int) -> None:
        if self._odo.update(t, left_counts, right_counts) is None:
            return
        yaw = self._odo.yaw
        if self._last_yaw is not None:
            turn = math.atan2(math.sin(yaw - self._last_yaw), math.cos(yaw - self._last_yaw))
            self.rotation += abs(turn)
            if self._odo_t is not None and t > self._odo_t[0]:
                self._odo_rate = turn / (t - self._odo_t[0])
            # unwrapped, for the excitation's turn since its start
            yaw = self._odo_t[1] + turn if self._odo_t is not None else yaw
        self._last_yaw = self._odo.yaw
        self._odo_t = (t, yaw)

    def add_mag(self, t: float, x: int, y: int, z: int, overflow: bool = False,
                currents: tuple[float, float] | None = None) -> None:
        """One raw sample; currents: both motors' normalised currents at it (needed during the excitation)."""
        if self.state != SPINNING or overflow:
            return
        if self._excite_t0 is None:
            self.samples.append((int(x), int(y), int(z)))
        elif currents is not None and self._odo_t is not None:
            yaw = self._odo_t[1] + self._odo_rate * (t - self._odo_t[0])  # at the sample, not the last step
            self.excited.append((float(x), float(y), yaw, float(currents[0]), float(currents[1])))

    def command(self, t: float) -> tuple[float, float]:
        """Wheel speed targets (left, right) in rad/s; zero once finished or failed."""
        if self._started is None:
            self._started = t
        if self.state == SPINNING:
            if self._excite_t0 is not None:
                if t - self._excite_t0 >= self.excite_s:
                    self._finish()
            elif self.rotation >= self.turns * 2.0 * math.pi:
                if self.excite_s > 0.0:
                    self._excite_t0 = t
                else:
                    self._finish()
            elif t - self._started > self.timeout_s:
                self.state = FAILED
                self.failure = (f"turned only {math.degrees(self.rotation):.0f} deg in {self.timeout_s:.0f} s: "
                                "wheels blocked, encoders not counting, or no ODOM")
        if self.state != SPINNING:
            return 0.0, 0.0
        if self._excite_t0 is not None:
            sl, sr = EXCITE_PATTERN[int((t - self._excite_t0) / EXCITE_STEP_S) % len(EXCITE_PATTERN)]
            return sl * self.excite_speed, sr * self.excite_speed
        return self._left, self._right

    def result(self) -> MagCalibration:
        if self.state == FAILED:
            raise MagCalibrationError(self.failure)
        if self._result is None:
            raise MagCalibrationError("the spin is not finished")
        return self._result

    def _finish(self) -> None:
        try:
            self._result = MagCalibration.fit(self.samples, **self.fit_params)
            self.state = FINISHED
        except MagCalibrationError as exc:
            self.state = FAILED
            self.failure = str(exc)
            return
        if self.excite_s > 0.0:
            self._fit_motor_field(self._result)

    def _fit_motor_field(self, cal: MagCalibration) -> None:
        """The coupling on the excitation's samples; a failed fit leaves the calibration without one."""
        if not self.excited:
            return
        e = np.asarray(self.excited)
        corrected = np.array([cal.corrected(x, y) for x, y in e[:, :2]])
        try:
            self.motor_field_fit = fit_motor_field(corrected, e[:, 2], e[:, 3:5], cal.soft_iron)
        except MotorFieldError as exc:
            self.failure = f"motor field not identified: {exc}"
            return
        cal.motor_field = self.motor_field_fit.coupling
