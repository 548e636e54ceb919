"""Differential-drive physics: first-order DC motors fed by PWM duty and battery voltage, slipping wheels,
exact arc integration of the body, and collisions that stop the robot."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from assistloc_host.sim.world import World


CONTACT_RELEASE = 0.02  # m the robot must move away from a collision before another one is reported


@dataclass
class MotorParams:
    # XH-500-37D: 350 rpm at the gearbox output at the nominal voltage.
    no_load_speed: float = 350.0 * 2.0 * math.pi / 60.0  # rad/s at the wheel
    nominal_voltage: float = 12.0
    time_constant: float = 0.08  # s, mechanical time constant with the robot's inertia
    brake_time_constant: float = 0.03  # s, VNH5019 brake (INA = INB) shorts the windings
    stall_current: float = 5.5  # A at the nominal voltage


@dataclass
class DriveParams:
    wheel_radius: float = 0.035  # nominal, what odometry assumes
    wheel_base: float = 0.21  # nominal track width
    radius_error: tuple[float, float] = (0.0, 0.0)  # true radius = nominal * (1 + e), left, right
    base_error: float = 0.0  # true base = nominal * (1 + e)
    slip_sigma: float = 0.0  # wheel slip: relative std of each wheel's ground travel after 1 s (random walk)
    footprint_radius: float = 0.15  # disc used for collisions
    motor: MotorParams = field(default_factory=MotorParams)


class Motor:
    """First-order DC motor: tau dw/dt = duty * (V / V_nom) * w_nl - w; brake drives w to 0 faster."""

    def __init__(self, p: MotorParams) -> None:
        self.p = p
        self.omega = 0.0
        self.duty = 0.0
        self.brake = False
        self._alpha: dict[tuple[float, float], float] = {}

    def command(self, duty: float, brake: bool) -> None:
        self.duty = min(1.0, max(-1.0, float(duty)))
        self.brake = bool(brake)

    def step(self, dt: float, voltage: float) -> None:
        p = self.p
        if self.brake:
            target, tau = 0.0, p.brake_time_constant
        else:
            target, tau = self.duty * voltage / p.nominal_voltage * p.no_load_speed, p.time_constant
        key = (dt, tau)
        alpha = self._alpha.get(key)
        if alpha is None:
            alpha = self._alpha[key] = 1.0 - math.exp(-dt / tau)
        self.omega += (target - self.omega) * alpha

    def current(self, voltage: float) -> float:
        """Armature current drawn from the battery: I = I_stall * (duty V / V_nom - w / w_nl), sign-aware."""
        if self.brake or self.duty == 0.0:
            return 0.0
        p = self.p
        drive = self.duty * voltage / p.nominal_voltage - self.omega / p.no_load_speed
        return abs(p.stall_current * drive)

    def stall(self) -> None:
        self.omega = 0.0


class DiffDrive:
    """Body pose (x, y, yaw) in the map frame plus wheel shaft angles (what the encoders see)."""

    def __init__(self, p: DriveParams, pose: tuple[float, float, float], world: World,
                 rng: np.random.Generator) -> None:
        self.p = p
        self.world = world
        self.rng = rng
        self.x, self.y, self.yaw = (float(v) for v in pose)
        self.shaft = [0.0, 0.0]
        self.motors = (Motor(p.motor), Motor(p.motor))
        self.true_radius = (p.wheel_radius * (1.0 + p.radius_error[0]), p.wheel_radius * (1.0 + p.radius_error[1]))
        self.true_base = p.wheel_base * (1.0 + p.base_error)
        self.v = 0.0
        self.w = 0.0
        self.contact: tuple[float, float] | None = None  # where the current collision happened
        # Free disc around a point where the clearance was last measured: no obstacle test needed inside it.
        self._free = (self.x, self.y, 0.0)
        if self._blocked(self.x, self.y):
            raise ValueError(f"start pose ({self.x:.3f}, {self.y:.3f}) is inside an obstacle")

    def _blocked(self, x: float, y: float) -> bool:
        fx, fy, fr = self._free
        if (x - fx) ** 2 + (y - fy) ** 2 < fr * fr:
            return False
        margin = float(self.world.clearance(x, y)) - self.p.footprint_radius
        if margin < 0.0:
            return True
        self._free = (x, y, margin)
        return False

    def motor_current(self, voltage: float) -> float:
        return self.motors[0].current(voltage) + self.motors[1].current(voltage)

    def step(self, dt: float, voltage: float) -> bool:
        """Advance dt seconds; returns True when this step started a collision (the robot is stopped)."""
        for m in self.motors:
            m.step(dt, voltage)
        wl, wr = self.motors[0].omega, self.motors[1].omega
        slip = self.p.slip_sigma
        if slip > 0.0:
            e = self.rng.standard_normal(2) * (slip / math.sqrt(dt))
            # Slip scales each wheel's ground speed, never its shaft rotation: encoders keep counting.
            sl, sr = 1.0 + float(e[0]), 1.0 + float(e[1])
        else:
            sl = sr = 1.0
        vl = wl * self.true_radius[0] * sl
        vr = wr * self.true_radius[1] * sr
        v = 0.5 * (vl + vr)
        w = (vr - vl) / self.true_base
        x, y, yaw = self._arc(v, w, dt)
        if self._blocked(x, y):
            for m in self.motors:
                m.stall()
            self.v = self.w = 0.0
            started = self.contact is None
            self.contact = (self.x, self.y)
            return started
        if self.contact is not None and math.hypot(x - self.contact[0], y - self.contact[1]) > CONTACT_RELEASE:
            self.contact = None
        self.shaft[0] += wl * dt
        self.shaft[1] += wr * dt
        self.x, self.y, self.yaw = x, y, yaw
        # The body twist without this step's slip: what the wheels are driving at, for extrapolating the pose.
        rl, rr = self.true_radius
        self.v, self.w = 0.5 * (wl * rl + wr * rr), (wr * rr - wl * rl) / self.true_base
        return False

    def _arc(self, v: float, w: float, dt: float) -> tuple[float, float, float]:
        """Exact integration of constant (v, w) over dt (straight line when w ~ 0)."""
        th = self.yaw
        dth = w * dt
        if abs(dth) < 1e-9:
            x = self.x + v * dt * math.cos(th + 0.5 * dth)
            y = self.y + v * dt * math.sin(th + 0.5 * dth)
        else:
            r = v / w
            x = self.x + r * (math.sin(th + dth) - math.sin(th))
            y = self.y - r * (math.cos(th + dth) - math.cos(th))
        yaw = math.atan2(math.sin(th + dth), math.cos(th + dth))
        return x, y, yaw
