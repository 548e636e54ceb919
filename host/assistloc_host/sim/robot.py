"""One simulated robot: physics plus every sensor, exposed as the emulator's HardwareModel (docs/architecture.md)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from assistloc_host.sim.battery import Battery
from assistloc_host.sim.encoders import QuadratureEncoder
from assistloc_host.sim.got import GotParams, GotReceiver, Beacon, TallObstacles
from assistloc_host.sim.magnetometer import Magnetometer
from assistloc_host.sim.physics import DiffDrive
from assistloc_host.sim.scenario import RobotConfig
from assistloc_host.sim.world import World

HISTORY_S = 2.0  # pose history kept for lidar sample times


class SimRobot:
    """Physics on a fixed grid of `physics_step`: advance(t) runs every grid step up to t, so the motion does not
    depend on how finely the emulator steps; motor commands take effect from the next grid step."""

    def __init__(self, cfg: RobotConfig, world: World, beacons: tuple[Beacon, ...], got: GotParams,
                 obstacles: TallObstacles, rng: np.random.SeedSequence, physics_step: float) -> None:
        phys_rng, mag_rng, got_rng, self.lidar_rng = (np.random.default_rng(s) for s in rng.spawn(4))
        self.cfg = cfg
        self.id = cfg.id
        self.dt = physics_step
        self.body = DiffDrive(cfg.drive, cfg.start, world, phys_rng)
        self.encoder = QuadratureEncoder(cfg.counts_per_rev)
        self.battery = Battery(cfg.battery)
        self.mag = Magnetometer(cfg.magnetometer, mag_rng) if "magnetometer" in cfg.sensors else None
        self.got = (GotReceiver(got, beacons, cfg.receiver_id, got_rng, obstacles)
                    if "got" in cfg.sensors else None)
        self._k = 0
        self.t = 0.0
        self.collisions: list[tuple[float, float, float]] = []  # (t, x, y) when a collision started
        n = int(HISTORY_S / physics_step) + 2
        self._hist = deque([(0.0, self.body.x, self.body.y, self.body.yaw)], maxlen=n)

    # ------------------------------------------------------------------ HardwareModel
    def advance(self, t: float) -> None:
        dt = self.dt
        while (self._k + 1) * dt <= t + 1e-9:
            self._step(dt)

    def encoder_counts(self) -> tuple[int, int]:
        return self.encoder.counts(self.body.shaft[0]), self.encoder.counts(self.body.shaft[1])

    def mag_field(self) -> tuple[float, float, float]:
        if self.mag is None:
            return 0.0, 0.0, 0.0
        b = self.body
        return self.mag.field(b.x, b.y, b.yaw)

    def got_bytes(self) -> bytes:
        return self.got.take_bytes(self.t) if self.got is not None else b""

    def battery_voltage(self) -> float:
        return self.battery.voltage()

    def set_motor(self, side: int, duty: float, brake: bool) -> None:
        if side not in (0, 1):
            raise ValueError(f"motor side must be 0 (left) or 1 (right), got {side}")
        self.body.motors[side].command(duty, brake)

    # ------------------------------------------------------------------ truth
    @property
    def pose(self) -> tuple[float, float, float]:
        b = self.body
        return b.x, b.y, b.yaw

    def receiver_position(self) -> tuple[float, float, float]:
        ox, oy, oz = self.cfg.receiver_offset
        b = self.body
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        return b.x + c * ox - s * oy, b.y + s * ox + c * oy, oz

    def pose_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True pose at the given times: interpolated from the history, extrapolated with the current body twist
        past the present (a lidar revolution is measured as a whole when it starts)."""
        h = np.array(self._hist)
        times = np.asarray(times, float)
        yaw_h = np.unwrap(h[:, 3])
        x = np.interp(times, h[:, 0], h[:, 1])
        y = np.interp(times, h[:, 0], h[:, 2])
        yaw = np.interp(times, h[:, 0], yaw_h)
        ahead = np.clip(times - h[-1, 0], 0.0, None)
        b = self.body
        yaw_f = yaw_h[-1] + b.w * ahead
        mid = yaw_h[-1] + 0.5 * b.w * ahead
        x = np.where(ahead > 0, h[-1, 1] + b.v * ahead * np.cos(mid), x)
        y = np.where(ahead > 0, h[-1, 2] + b.v * ahead * np.sin(mid), y)
        yaw = np.where(ahead > 0, yaw_f, yaw)
        return x, y, yaw

    def _step(self, dt: float) -> None:
        v = self.battery.voltage()
        started = self.body.step(dt, v)
        self.battery.step(dt, self.body.motor_current(v))
        self._k += 1
        self.t = self._k * dt
        b = self.body
        if started:
            self.collisions.append((self.t, b.x, b.y))
        self._hist.append((self.t, b.x, b.y, b.yaw))
        if self.got is not None and self.got.poll_due(self.t):
            self.got.ping(*self.receiver_position())
