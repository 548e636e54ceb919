"""The motors' field at the magnetometer (localization.motor_field): the host's current model against the simulator's
motor, the coupling identified on the calibration's excitation, the compensated heading while the currents swing,
and calibrations stored before it still loading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent import core, estimators
from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import READY, RobotAgent
from assistloc_host.link.codec import Message
from assistloc_host.localization import Beacon, BeaconTable, MagCalibration
from assistloc_host.localization.ekf import wrap_angle
from assistloc_host.localization.motor_field import MotorCurrentModel, MotorFieldError, fit_motor_field
from assistloc_host.robot import DEFAULT
from assistloc_host.sim.physics import Motor, MotorParams

BEACONS = BeaconTable([Beacon(1, -2.0, -2.0, 2.5), Beacon(2, 3.0, -2.0, 2.5), Beacon(3, 3.0, 3.0, 2.5)])
LSB = 1090
SOFT = np.array([[1.1, 0.05], [0.05, 0.9]])
HARD = np.array([0.04, -0.06])
B_H = 0.17  # G, horizontal
# the simulator's |k| (0.004 G/A, sim/magnetometer.py) along two horizontal directions, left and right motor
K_TRUE = 0.004 * np.array([[0.6, -0.8], [-0.28, 0.96]])  # G/A
VOLTAGE = 12.3


def test_the_hosts_current_is_the_simulators_armature_current():
    p = MotorParams()
    m = Motor(p)
    model = MotorCurrentModel()
    for duty in (0.4, 0.4, -0.3, 0.8, 0.8, 0.1):
        m.command(duty, False)
        for _ in range(7):
            m.step(0.005, VOLTAGE)
            want = m.signed_current(VOLTAGE)
            assert model.normalised(duty, VOLTAGE, m.omega) * p.stall_current == pytest.approx(want, rel=1e-9)
            assert abs(want) > 0.0


class Robot:
    """Two first-order motors under a feed-forward + P speed loop at 100 Hz (the firmware's shape), the kinematics,
    and the field at the sensor: soft and hard iron on the earth's, plus each armature current times its coupling."""

    def __init__(self, yaw: float, coupling: np.ndarray = K_TRUE) -> None:
        self.motors = (Motor(MotorParams()), Motor(MotorParams()))
        self.angle = [0.0, 0.0]
        self.yaw = yaw
        self.coupling = coupling
        self.duty = (0.0, 0.0)

    def step(self, left: float, right: float) -> tuple[int, int]:
        """10 ms at these wheel speed targets (rad/s)."""
        wl = MotorParams().no_load_speed
        duty = []
        for m, target in zip(self.motors, (left, right)):
            d = min(1.0, max(-1.0, target / wl + 0.05 * (target - m.omega)))
            d = round(d, 4)  # the wire's 1e-4
            m.command(d, False)
            duty.append(d)
        self.duty = tuple(duty)
        r, b = DEFAULT.wheels.radius, DEFAULT.wheels.base
        for _ in range(10):
            for i, m in enumerate(self.motors):
                m.step(0.001, VOLTAGE)
                self.angle[i] += m.omega * 0.001
            self.yaw += r * (self.motors[1].omega - self.motors[0].omega) / b * 0.001
        cpr = DEFAULT.wheels.counts_per_rev
        return tuple(int(a / (2 * math.pi) * cpr) for a in self.angle)

    def currents(self) -> tuple[float, float]:
        return self.motors[0].signed_current(VOLTAGE), self.motors[1].signed_current(VOLTAGE)

    def raw(self, with_motors: bool = True) -> tuple[int, int, int]:
        m = SOFT @ (B_H * np.array([math.cos(-self.yaw), math.sin(-self.yaw)])) + HARD
        if with_motors:
            il, ir = self.currents()
            m = m + il * self.coupling[0] + ir * self.coupling[1]
        return int(round(m[0] * LSB)), int(round(m[1] * LSB)), -400


def odom(robot: Robot, counts: tuple[int, int]) -> Message:
    return Message("ODOM", 0, 0, {"left_counts": counts[0], "right_counts": counts[1], "left_duty": robot.duty[0],
                                  "right_duty": robot.duty[1]})


def run(agent: RobotAgent, robot: Robot, t0: float, seconds: float, wheels=None) -> tuple[float, list]:
    """100 Hz ODOM, 75 Hz MAG, 20 Hz control (or the wheel targets wheels(t)); the headings while driving as
    (truth, compensated, uncompensated, |current| sum)."""
    agent.on_message(t0, Message("BATTERY", 0, 0, {"mv": VOLTAGE}))
    cmd = agent.control(t0)
    target = (cmd.left, cmd.right)
    t, out = t0, []
    for k in range(1, int(seconds * 100) + 1):
        t = t0 + k / 100
        agent.on_message(t, odom(robot, robot.step(*target)))
        if k % 4 != 0:
            raw = robot.raw()
            agent.on_magnetometer(t, *raw, 0)
            if agent.ready and agent.mag is not None and agent._currents is not None:
                out.append((robot.yaw, agent.mag.heading(raw, agent._currents.currents), agent.mag.heading(raw),
                            sum(abs(c) for c in robot.currents())))
        if k % 5 == 0:
            cmd = agent.control(t)
            target = (cmd.left, cmd.right) if wheels is None else wheels(t)
    return t, out


@pytest.fixture
def compensation(monkeypatch):
    monkeypatch.setattr(estimators, "MOTOR_FIELD_COMPENSATION", True)


def calibrated(yaw0: float = 0.3) -> tuple[RobotAgent, Robot, float]:
    agent = RobotAgent(AgentConfig(robot_id="c1", role="client", beacons=BEACONS, initial_pose=(0.0, 0.0, yaw0)))
    robot = Robot(yaw0)
    t, _ = run(agent, robot, 0.0, 40.0)
    assert agent.state == READY and agent.mag is not None
    return agent, robot, t


def test_the_excitation_identifies_each_motors_coupling(compensation):
    agent, _, _ = calibrated()
    k = agent.mag.motor_field  # gauss per stall current, raw axes
    assert k is not None
    got = k / MotorParams().stall_current  # G/A
    # each motor's coupling within 10 % of its magnitude (0.004 G/A); swapped motors or axes miss by 100 % or more
    assert np.linalg.norm(got - K_TRUE, axis=1) == pytest.approx([0.0, 0.0], abs=0.1 * 0.004)
    assert agent._spin.motor_field_fit.current_rms[0] > 0.02  # the excitation moved the currents
    # stored and loaded with it
    back = MagCalibration.from_dict(agent.mag.to_dict())
    assert np.allclose(back.motor_field, k)


def test_while_driving_the_compensated_heading_follows_the_yaw_and_the_plain_one_does_not(compensation):
    agent, robot, t = calibrated()

    def weave(tt: float) -> tuple[float, float]:  # a 0.5 s weave: the currents swing
        s = 3.0 * math.copysign(1.0, math.sin(4.0 * math.pi * tt))
        return 8.0 - s, 8.0 + s

    _, rows = run(agent, robot, t, 10.0, wheels=weave)
    rows = np.array([r for r in rows if r[1] is not None and r[2] is not None])
    assert np.mean(rows[:, 3]) > 0.2  # A: currents flowed
    comp = np.array([wrap_angle(h - y) for y, h, _, _ in rows])
    plain = np.array([wrap_angle(h - y) for y, _, h, _ in rows])
    fast = lambda e: float(np.std(e - np.median(e)))  # noqa: E731  (the constant mounting offset aside)
    assert math.degrees(fast(plain)) > 0.5  # the motors' field is seen without the compensation
    assert fast(comp) < 0.3 * fast(plain)


def test_off_by_default_no_excitation_and_nothing_subtracted():
    assert estimators.MOTOR_FIELD_COMPENSATION is False
    agent = RobotAgent(AgentConfig(robot_id="c1", role="client", beacons=BEACONS, initial_pose=(0.0, 0.0, 0.3)))
    assert agent._currents is None and agent._spin.excite_s == 0.0
    assert core.CAL_EXCITE_S > 0.0


def test_a_calibration_stored_before_the_motor_field_loads_and_subtracts_nothing():
    old = {"center_gauss": [0.04, -0.06], "soft_iron": SOFT.tolist(), "radius_gauss": 0.17, "declination": 0.0,
           "mounting_yaw": 0.0, "north_yaw": math.pi / 2, "lsb_per_gauss": 1090.0, "magnitude_tolerance": 0.15}
    cal = MagCalibration.from_dict(old)
    assert cal.motor_field is None and "motor_field_gauss_per_stall" not in cal.to_dict()
    assert cal.corrected(100, -50, (0.5, -0.5)) == cal.corrected(100, -50)


def test_currents_that_do_not_change_cannot_identify_a_coupling():
    n = 100
    yaw = np.linspace(0.0, 0.3, n)
    b = np.column_stack([np.cos(-yaw), np.sin(-yaw)]) * B_H
    with pytest.raises(MotorFieldError, match="barely change"):
        fit_motor_field(b, yaw, np.zeros((n, 2)), np.eye(2))
    with pytest.raises(MotorFieldError, match="excitation samples"):
        fit_motor_field(b[:10], yaw[:10], np.ones((10, 2)), np.eye(2))


def test_the_fit_takes_the_odometrys_turn_scale_error_not_the_coupling():
    # a rocking turn: the currents peak where the turn does, so a 3 % turn scale error (scrub) would leak into K
    n = 600
    tt = np.arange(n) * 0.0133
    turn = 0.05 * np.sign(np.sin(2 * math.pi * tt / 0.6))
    yaw = np.cumsum(turn) * 0.0133 / 0.15
    cur = np.column_stack([-np.gradient(turn, tt), np.gradient(turn, tt)]) * 0.05 + 0.01 * np.sin(tt[:, None] * [7, 3])
    k = K_TRUE * MotorParams().stall_current
    true_yaw = 1.03 * yaw  # what the field turned by; the odometry says yaw
    b = B_H * np.column_stack([np.cos(0.4 - true_yaw), np.sin(0.4 - true_yaw)]) + cur @ k
    fit = fit_motor_field(b, yaw, cur, np.eye(2))
    assert fit.turn_scale == pytest.approx(0.03, abs=0.005)
    assert np.abs(fit.coupling - k).max() < 0.02 * np.abs(k).max()
