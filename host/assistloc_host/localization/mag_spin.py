"""The magnetometer calibration procedure: spin in place slowly through more than one full turn, measured by
the wheel odometry, collecting raw MAG samples; then fit the ellipse. Messages in, wheel commands out."""

from __future__ import annotations

import math

from assistloc_host.localization.mag_calibration import MagCalibration, MagCalibrationError
from assistloc_host.localization.odometry import OdometryConfig, WheelOdometry

SPINNING, FINISHED, FAILED = "spinning", "finished", "failed"


class MagSpinCalibration:
    """Feed `on_hello()`, `add_odometry(...)`, `add_mag(...)`; send `command(t)` as CMD_WHEELS targets (rad/s)
    until `state` leaves SPINNING; then `result()` is the fitted calibration."""

    def __init__(
        self,
        odometry: OdometryConfig,
        turn_rate: float = 0.5,
        turns: float = 1.25,
        timeout_s: float = 60.0,
        **fit_params,
    ):
        if not turn_rate > 0.0 or not turns >= 1.0 or not timeout_s > 0.0:
            raise ValueError("turn_rate must be > 0 rad/s, turns >= 1 and timeout_s > 0")
        self.odometry_config = odometry
        self.turn_rate = float(turn_rate)
        self.turns = float(turns)
        self.timeout_s = float(timeout_s)
        self.fit_params = fit_params
        self.samples: list[tuple[int, int, int]] = []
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
            self.rotation += abs(math.atan2(math.sin(yaw - self._last_yaw), math.cos(yaw - self._last_yaw)))
        self._last_yaw = yaw

    def add_mag(self, t: float, x: int, y: int, z: int, overflow: bool = False) -> None:
        if self.state == SPINNING and not overflow:
            self.samples.append((int(x), int(y), int(z)))

    def command(self, t: float) -> tuple[float, float]:
        """Wheel speed targets (left, right) in rad/s; zero once finished or failed."""
        if self._started is None:
            self._started = t
        if self.state == SPINNING:
            if self.rotation >= self.turns * 2.0 * math.pi:
                self._finish()
            elif t - self._started > self.timeout_s:
                self.state = FAILED
                self.failure = (f"turned only {math.degrees(self.rotation):.0f} deg in {self.timeout_s:.0f} s: "
                                "wheels blocked, encoders not counting, or no ODOM")
        if self.state != SPINNING:
            return 0.0, 0.0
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
