"""Ground-truth route driver for robots no agent drives: the thesis go_to_point (turn, then drive) on the true
pose, sent to the emulated board as CMD_WHEELS frames over its serial port, like an agent would."""

from __future__ import annotations

import serial

from assistloc_host.link.codec import Message, StreamDecoder, encode
from assistloc_host.nav.diff_drive import DiffDrive as Kinematics
from assistloc_host.nav.go_to_point import TURN, GoToPoint
from assistloc_host.sim.robot import SimRobot

COMMAND_TIMEOUT = 0.5  # s, board watchdog for our commands
# Stop this long when the controller switches from turning to driving: the firmware ramps each wheel separately,
# so going straight from a 0.7 rad/s turn to 0.5 m/s keeps turning for ~0.3 s and overshoots the pi/30 heading
# window, and the client would oscillate instead of following its route.
SETTLE = 0.2


class RouteDriver:
    """Commands wheel speeds at `rate` Hz from the robot's true pose; drains and decodes what the board sends."""

    def __init__(self, robot: SimRobot, port: serial.Serial, rate: float = 20.0) -> None:
        route = robot.cfg.route
        self.robot = robot
        self.port = port
        self.period = 1.0 / rate
        self.controller = GoToPoint(route.speed, route.turn_rate, route.yaw_tolerance, route.goal_tolerance)
        self.controller.follow(route.waypoints)
        d = robot.cfg.drive
        self.kinematics = Kinematics(d.wheel_radius, d.wheel_base)
        self.decoder = StreamDecoder()
        self.received: dict[str, int] = {}  # messages from the board by name
        self.last: dict[str, Message] = {}  # the newest of each
        self._next = 0.0
        self._seq = 0
        self._state = self.controller.state
        self._settle_until = 0.0

    @property
    def done(self) -> bool:
        return self.controller.done

    def update(self, t: float) -> None:
        waiting = self.port.in_waiting
        if waiting:
            for m in self.decoder.feed(self.port.read(waiting), t):
                self.received[m.name] = self.received.get(m.name, 0) + 1
                self.last[m.name] = m
        if t + 1e-9 < self._next:
            return
        self._next += self.period
        v, w = self.controller.update(t, self.robot.pose)
        if self.controller.state != self._state:
            if self._state == TURN:
                self._settle_until = t + SETTLE
            self._state = self.controller.state
        if t < self._settle_until:
            v = w = 0.0
        left, right = self.kinematics.wheel_speeds(v, w)
        self._seq = (self._seq + 1) & 0xFF
        self.port.write(encode("CMD_WHEELS", self._seq, left=left, right=right, timeout_ms=COMMAND_TIMEOUT))
