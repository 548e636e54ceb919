"""The robot's own field at the magnetometer: each motor's armature current from what the board streams (applied
duty, encoder counts, battery voltage), and its coupling to the sensor identified by least squares on a
calibration's excitation (the ground-robot analogue of ArduPilot's compassmot: field per ampere, subtracted).

Current model: a DC motor with back-EMF proportional to speed, I = I_stall (duty V / V_nom - w / w_nl). I_stall is
only a scale, so the currents are kept normalised (units of the stall current) and the coupling is identified per
unit of it: gauss per stall current, per motor, in the sensor's raw axes (the field of the leads is fixed to the
body, like hard iron, and is not bent by the soft iron's correction)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.robot import DEFAULT as ROBOT

MIN_SAMPLES = 40  # of the excitation: 6 unknowns, two equations per sample


class MotorFieldError(ValueError):
    """The excitation cannot identify the coupling (too few samples, currents that barely change)."""


@dataclass(frozen=True)
class MotorCurrentModel:
    """Normalised armature current I / I_stall = duty V / V_nom - w / w_nl. Defaults: the XH-500-37D's 350 rpm no-load
    speed at 12 V (robot.toml `limits.max_wheel_speed`, FACTS 4)."""

    no_load_speed: float = ROBOT.limits.max_wheel_speed  # rad/s at the wheel, at nominal_voltage
    nominal_voltage: float = 12.0  # V

    def normalised(self, duty: float, voltage: float, speed: float) -> float:
        # duty 0 is coast or brake on the wire; taken as coast (no current), as the simulator's motor does
        if duty == 0.0:
            return 0.0
        return duty * voltage / self.nominal_voltage - speed / self.no_load_speed


class MotorCurrents:
    """Both motors' normalised currents from ODOM (cumulative counts, applied duty) and the battery voltage: the wheel
    speed from consecutive counts (one control period, no smoothing window's lag)."""

    def __init__(self, counts_per_rev: int, model: MotorCurrentModel | None = None) -> None:
        self.model = model or MotorCurrentModel()
        self._rad_per_count = 2.0 * math.pi / counts_per_rev
        self._last: tuple[float, int, int] | None = None
        self.currents = (0.0, 0.0)
        self.voltage = self.model.nominal_voltage  # until the first BATTERY

    def reset(self) -> None:
        """The board restarted: its counters start again."""
        self._last = None
        self.currents = (0.0, 0.0)

    def battery(self, voltage: float) -> None:
        if voltage > 0.0:
            self.voltage = float(voltage)

    def odometry(self, t: float, left_counts: int, right_counts: int, duty: tuple[float, float]) -> None:
        last = self._last
        self._last = (t, left_counts, right_counts)
        if last is None or not t > last[0]:
            return
        dt = t - last[0]
        wl = (left_counts - last[1]) * self._rad_per_count / dt
        wr = (right_counts - last[2]) * self._rad_per_count / dt
        m = self.model
        self.currents = (m.normalised(duty[0], self.voltage, wl), m.normalised(duty[1], self.voltage, wr))


@dataclass(frozen=True)
class MotorFieldFit:
    coupling: np.ndarray  # (2, 2): gauss per stall current, rows left and right motor, columns raw x and y
    residual_rms: float  # gauss, per component
    samples: int
    current_rms: tuple[float, float]  # of the normalised currents over the samples
    turn_scale: float  # the odometry's turn scale error the fit took


def fit_motor_field(corrected: np.ndarray, yaw: np.ndarray, currents: np.ndarray, soft_iron: np.ndarray
                    ) -> MotorFieldFit:
    """Least squares of b_i = R(-(1 + s) dyaw_i) c + I_l,i K_l + I_r,i K_r over an excitation in place: b the
    calibrated horizontal field (sensor axes), dyaw the odometry's turn since the first sample, c the field at the
    start (the earth's and the building's, unknown), s the odometry's turn scale error (a nuisance: turning in place
    scrubs, and in a rocking turn the currents peak where the turn does), K the couplings in the calibrated axes;
    Gauss-Newton in s from 0. Returned in raw axes (K_raw = W^-1 K, W the soft-iron correction)."""
    b = np.asarray(corrected, float).reshape(-1, 2)
    cur = np.asarray(currents, float).reshape(-1, 2)
    d = np.asarray(yaw, float) - float(yaw[0])
    n = len(b)
    if n < MIN_SAMPLES:
        raise MotorFieldError(f"{n} excitation samples, need at least {MIN_SAMPLES}")
    rms = np.sqrt(np.mean(cur**2, axis=0))
    if not np.all(rms > 1e-3):
        raise MotorFieldError(f"the currents barely change (rms {rms[0]:.4f}, {rms[1]:.4f} stall currents): the "
                              "coupling is not identifiable")

    def design(scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = (1.0 + scale) * d
        c, s = np.cos(th), np.sin(th)
        a = np.zeros((2 * n, 6))
        a[0::2, 0], a[0::2, 1] = c, s  # x: cos c_x + sin c_y
        a[1::2, 0], a[1::2, 1] = -s, c  # y: -sin c_x + cos c_y
        a[0::2, 2], a[0::2, 4] = cur[:, 0], cur[:, 1]  # K_l,x, K_r,x
        a[1::2, 3], a[1::2, 5] = cur[:, 0], cur[:, 1]  # K_l,y, K_r,y
        return a, c, s

    y = b.reshape(-1)
    a, _, _ = design(0.0)
    x, *_ = np.linalg.lstsq(a, y, rcond=None)
    scale = 0.0
    for _ in range(3):
        a, c, s = design(scale)
        ds = np.empty(2 * n)  # d/ds of R(-(1 + s) dyaw) c
        ds[0::2] = d * (-s * x[0] + c * x[1])
        ds[1::2] = d * (-c * x[0] - s * x[1])
        j = np.column_stack([a, ds])
        if np.linalg.cond(j / np.linalg.norm(j, axis=0)) > 1e4:
            raise MotorFieldError("the currents move with the turn: the coupling is not identifiable")
        step, *_ = np.linalg.lstsq(j, y - a @ x, rcond=None)
        x, scale = x + step[:6], scale + float(step[6])
    a, _, _ = design(scale)
    res = y - a @ x
    k_cal = np.array([[x[2], x[3]], [x[4], x[5]]])
    k_raw = np.linalg.solve(np.asarray(soft_iron, float), k_cal.T).T
    return MotorFieldFit(k_raw, float(np.sqrt(np.mean(res**2))), n, (float(rms[0]), float(rms[1])), float(scale))
