"""One simulated robot: physics plus every sensor, exposed as the emulator's HardwareModel (docs/architecture.md)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.sim.battery import Battery
from assistloc_host.sim.building_field import BuildingField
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
                 obstacles: TallObstacles, rng: np.random.SeedSequence, physics_step: float,
                 building: BuildingField | None = None) -> None:
        # The first four streams are the original ones, so switching the newer sources off reproduces old runs.
        phys_rng, mag_rng, got_rng, self.lidar_rng, sys_rng, motor_rng = (np.random.default_rng(s)
                                                                           for s in rng.spawn(6))
        self.cfg = cfg
        self.id = cfg.id
        self.dt = physics_step
        self.body = DiffDrive(cfg.drive, cfg.start, world, phys_rng, sys_rng)
        self.encoder = QuadratureEncoder(cfg.counts_per_rev) if "encoders" in cfg.sensors else None
        self.battery = Battery(cfg.battery)
        self.mag = (Magnetometer(cfg.magnetometer, mag_rng, building, motor_rng)
                    if "magnetometer" in cfg.sensors else None)
        self.got = (GotReceiver(got, beacons, cfg.receiver_id, got_rng, obstacles)
                    if "got" in cfg.sensors else None)
        self._k = 0
        self.t = 0.0
        self.collisions: list[tuple[float, float, float]] = []  # (t, x, y) when a collision started
        # Only a lidar asks for past poses (its samples' times): the others keep none.
        self._hist = _PoseHistory(int(HISTORY_S / physics_step) + 2) if "lidar" in cfg.sensors else None
        if self._hist is not None:
            self._hist.append(0.0, self.body.x, self.body.y, self.body.yaw)

    # ------------------------------------------------------------------ HardwareModel
    def advance(self, t: float) -> None:
        dt = self.dt
        while (self._k + 1) * dt <= t + 1e-9:
            self._step(dt)

    def encoder_counts(self) -> tuple[int, int]:
        if self.encoder is None:
            return 0, 0
        return self.encoder.counts(self.body.shaft[0]), self.encoder.counts(self.body.shaft[1])

    def mag_field(self) -> tuple[float, float, float]:
        if self.mag is None:
            return 0.0, 0.0, 0.0
        b = self.body
        v = self.battery.voltage()
        return self.mag.field(b.x, b.y, b.yaw, self.t,
                              (b.motors[0].signed_current(v), b.motors[1].signed_current(v)))

    def got_bytes(self) -> bytes:
        return self.got.take_bytes(self.t) if self.got is not None else b""

    def next_input_time(self) -> float:
        """The first grid time at which got_bytes() may hand bytes over (a lower bound; inf: never): frames are
        handed over by the grid step at or after they complete."""
        if self.got is None:
            return math.inf
        t, dt = self.got.next_frame_time(), self.dt
        k = math.ceil(t / dt)
        if (k - 1) * dt >= t:
            k -= 1
        return k * dt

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

    def receiver_velocity(self) -> tuple[float, float]:
        """The receiver's velocity (m/s, map frame): the body's twist at the receiver's offset, v + w x offset."""
        ox, oy, _ = self.cfg.receiver_offset
        b = self.body
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        wx, wy = c * ox - s * oy, s * ox + c * oy
        return b.v * c - b.w * wy, b.v * s + b.w * wx

    def pose_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True pose at the given times: interpolated from the history, extrapolated with the current body twist
        past the present (a lidar revolution is measured as a whole when it starts). Robots with a lidar only."""
        if self._hist is None:
            raise ValueError(f"robot {self.id!r} has no lidar: its pose history is not kept")
        ht, hx, hy, hyaw = self._hist.arrays()
        times = np.asarray(times, float)
        x = np.interp(times, ht, hx)
        y = np.interp(times, ht, hy)
        yaw = np.interp(times, ht, hyaw)
        ahead = np.clip(times - ht[-1], 0.0, None)
        if not np.logical_or.reduce(ahead > 0, axis=None):
            return x, y, yaw  # all in the past (what the lidar checks its samples against): no extrapolation
        b = self.body
        mid = hyaw[-1] + 0.5 * b.w * ahead
        x = np.where(ahead > 0, hx[-1] + b.v * ahead * np.cos(mid), x)
        y = np.where(ahead > 0, hy[-1] + b.v * ahead * np.sin(mid), y)
        yaw = np.where(ahead > 0, hyaw[-1] + b.w * ahead, yaw)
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
        if self._hist is not None:
            self._hist.append(self.t, b.x, b.y, b.yaw)
        if self.got is not None and self.got.poll_due(self.t):
            self.got.ping(*self.receiver_position(), *self.receiver_velocity())


class _PoseHistory:
    """The last `size` poses as numpy columns (t, x, y, continuous yaw), appended in O(1) amortised."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._buf = np.empty((2 * size, 4))
        self._start = 0
        self._end = 0
        self._raw_yaw = 0.0

    def append(self, t: float, x: float, y: float, yaw: float) -> None:
        if self._end > self._start:
            # Unwrapped as it comes: the yaw column never jumps by 2 pi, so it can be interpolated.
            cont = self._buf[self._end - 1, 3] + math.remainder(yaw - self._raw_yaw, 2.0 * math.pi)
        else:
            cont = yaw
        self._raw_yaw = yaw
        if self._end == len(self._buf):
            keep = self._buf[self._end - self.size + 1:self._end].copy()
            self._buf[:len(keep)] = keep
            self._start, self._end = 0, len(keep)
        self._buf[self._end] = (t, x, y, cont)
        self._end += 1
        self._start = max(self._start, self._end - self.size)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        h = self._buf[self._start:self._end]
        return h[:, 0], h[:, 1], h[:, 2], h[:, 3]
