"""RobotAgent, the agent's functional core, fed synthetic timestamped data: no board, no clock, no thread."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import CAL_HOLD_S, CALIBRATING, READY, STARTING, RobotAgent
from assistloc_host.agent.estimators import DRIVE_TRACK_ROWS, DRIVE_VARIANT, Track
from assistloc_host.localization import Beacon, BeaconTable, MagCalibration
from assistloc_host.localization.ekf import wrap_angle
from assistloc_host.robot import DEFAULT

BEACONS = BeaconTable([Beacon(1, -2.0, -2.0, 2.5), Beacon(2, 3.0, -2.0, 2.5), Beacon(3, 3.0, 3.0, 2.5),
                       Beacon(4, -2.0, 3.0, 2.5)])
LSB = 1090  # HMC5883L counts per gauss at the default gain (FACTS 4)
SOFT = np.array([[1.1, 0.05], [0.05, 0.9]])
HARD = np.array([0.04, -0.06])


def mag_raw(yaw: float) -> tuple[int, int, int]:
    """A 0.2 G horizontal field along map x, seen by a sensor with hard and soft iron, on a robot at yaw."""
    m = SOFT @ (0.2 * np.array([math.cos(-yaw), math.sin(-yaw)])) + HARD
    return int(round(m[0] * LSB)), int(round(m[1] * LSB)), -400


class Wheels:
    """The robot's kinematics from the wheel speeds the agent commands: counts and yaw (the default geometry)."""

    def __init__(self, yaw: float) -> None:
        self.angle = [0.0, 0.0]
        self.yaw = yaw
        self.x = self.y = 0.0

    def step(self, left: float, right: float, dt: float) -> tuple[int, int]:
        r, b = DEFAULT.wheels.radius, DEFAULT.wheels.base
        self.angle[0] += left * dt
        self.angle[1] += right * dt
        v, w = r * (left + right) / 2, r * (right - left) / b
        self.x += v * math.cos(self.yaw) * dt
        self.y += v * math.sin(self.yaw) * dt
        self.yaw += w * dt
        cpr = DEFAULT.wheels.counts_per_rev
        return tuple(int(a / (2 * math.pi) * cpr) for a in self.angle)


def run(agent: RobotAgent, wheels: Wheels, t0: float, seconds: float, got: bool = False) -> float:
    """100 Hz odometry, 75 Hz magnetometer, 20 Hz control and (got) one beacon per 0.08 s, as the board sends."""
    cmd = agent.control(t0)
    t = t0
    for k in range(1, int(seconds * 100) + 1):
        t = t0 + k / 100
        counts = wheels.step(cmd.left, cmd.right, 0.01)
        agent.on_odometry(t, *counts)
        if k % 4 != 0:  # 75 of 100 steps
            agent.on_magnetometer(t, *mag_raw(wheels.yaw), 0)
        if k % 5 == 0:
            cmd = agent.control(t)
        if got and k % 8 == 0:
            b = BEACONS[1 + (k // 8) % 4]
            r = math.dist((wheels.x, wheels.y, agent.cfg.receiver_z), (b.x, b.y, b.z))
            agent.on_got(t, [(b.id, 100, r / 343.0 * 1e6)])
    return t


def test_start_up_calibration_holds_still_then_spins_then_its_heading_is_the_map_heading():
    agent = RobotAgent(AgentConfig(robot_id="c1", role="client", beacons=BEACONS, initial_pose=(0.0, 0.0, 0.3)))
    wheels = Wheels(0.3)
    assert agent.state == STARTING and agent.mag is None and not agent.ready
    t = run(agent, wheels, 0.0, CAL_HOLD_S - 0.05)
    assert (agent.control(t).left, agent.control(t).right) == (0.0, 0.0)  # the heading reference: still
    t = run(agent, wheels, t, 0.5)
    cmd = agent.control(t)
    assert agent.state == CALIBRATING and cmd.left == pytest.approx(-cmd.right) and cmd.right > 0  # on the spot
    t = run(agent, wheels, t, 30.0)
    assert agent.state == READY and agent.mag is not None
    assert wheels.yaw - 0.3 > 2 * math.pi  # it turned more than once
    assert abs(math.hypot(wheels.x, wheels.y)) < 1e-9  # and never left the spot
    for yaw in np.linspace(-3.0, 3.0, 7):
        assert abs(wrap_angle(agent.mag.heading(mag_raw(yaw)) - yaw)) < math.radians(2.0)
    cmd = agent.control(t)
    assert (cmd.left, cmd.right) == (0.0, 0.0) and cmd.timeout_s == agent.cfg.cmd_timeout_s  # no goal: still


def _ready(role: str = "client", pose=(1.0, 0.5, 0.0), estimators: str = "compare") -> tuple[RobotAgent, Wheels]:
    cal = MagCalibration.fit([mag_raw(a) for a in np.linspace(-math.pi, math.pi, 72, endpoint=False)],
                             north_yaw=0.0)
    cal.mounting_yaw += wrap_angle((cal.heading(mag_raw(0.0)) or 0.0))  # heading 0 at yaw 0
    agent = RobotAgent(AgentConfig(robot_id="c1", role=role, beacons=BEACONS, initial_pose=pose,
                                   magnetometer=cal.to_dict(), estimators=estimators))
    wheels = Wheels(pose[2])
    wheels.x, wheels.y = pose[0], pose[1]
    return agent, wheels


def test_got_fixes_and_odometry_keep_the_estimate_on_the_robot():
    agent, wheels = _ready()
    assert agent.ready
    t = run(agent, wheels, 0.0, 4.0, got=True)
    assert agent.counters.fixes >= 5 and agent.counters.odom == 399  # the first sample only sets the counts
    raw = agent.bank.tracks["got_raw"].array()
    assert np.allclose(raw[-1, 1:3], (1.0, 0.5), atol=0.02)  # noiseless ranges: the fix is the position
    p = agent.pose(t)
    assert math.hypot(p.x - 1.0, p.y - 0.5) < 0.03 and abs(wrap_angle(p.yaw)) < math.radians(3.0)


@pytest.mark.parametrize("estimators", ["compare", "drive"])
def test_a_goal_is_driven_to_on_the_estimate(estimators):
    agent, wheels = _ready(pose=(0.0, 0.0, 0.0), estimators=estimators)
    # a deployed robot runs only what it steers by (plus the sensors' own outputs)
    assert (set(agent.bank.filters) | set(agent.bank.ranging) == {DRIVE_VARIANT["client"]}) == \
        (estimators == "drive")
    agent.set_goals([(1.0, 0.0)])
    t = run(agent, wheels, 0.0, 1.5, got=True)
    cmd = agent.control(t)
    assert cmd.left > 0 and cmd.right > 0 and wheels.x > 0.05 and abs(wheels.y) < 0.02  # straight ahead
    t = run(agent, wheels, t, 12.0, got=True)
    assert math.hypot(wheels.x - 1.0, wheels.y) <= agent.cfg.nav.goal_tolerance + 0.05
    cmd = agent.control(t)
    assert (cmd.left, cmd.right) == (0.0, 0.0)  # arrived: it stops
    est = agent.bank.ranging[DRIVE_VARIANT["client"]]
    logs = (est.headings, est.ranges)
    # the experiment keeps the report's rows; a deployed robot keeps none (it runs for days)
    assert all(len(rows) > 50 for rows in logs) == (estimators == "compare")
    assert all(len(rows) == 0 for rows in logs) == (estimators == "drive")
    keep = {track._rows.maxlen for track in (*agent.bank.tracks.values(), agent.references)}
    assert keep == ({DRIVE_TRACK_ROWS} if estimators == "drive" else {None})  # tracks bounded on a deployed robot


def test_a_bounded_track_keeps_the_newest_rows_and_a_reader_gets_each_row_once():
    track = Track(keep=5)
    seen, start = [], 0
    for k in range(12):
        track.add(float(k), k, 0.0)
        if k in (1, 2, 9, 11):  # a reader that polls now and then, once after falling 7 rows behind
            rows, start = track.since(start), track.added
            seen += [r[0] for r in rows]
    assert seen == [0.0, 1.0, 2.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0]  # 3 and 4 were dropped before it read
    assert len(track) == 5 and track.added == 12 and list(track.array()[:, 0]) == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert track.since(12) == [] and track.since(0) == track.since(7)


def test_a_board_reset_restarts_the_counts_without_moving_the_robot():
    agent, wheels = _ready(pose=(0.0, 0.0, 0.0))
    per_m = DEFAULT.wheels.counts_per_rev / (2 * math.pi * DEFAULT.wheels.radius)
    for k in range(1, 101):  # 0.5 m straight
        agent.on_odometry(k / 100, int(k / 200 * per_m), int(k / 200 * per_m))
    before = agent.odom_pose.copy()
    assert before[0] == pytest.approx(0.5, abs=0.01)

    class Hello:
        name, fields = "HELLO", {}

    agent.on_message(1.0, Hello())  # the board rebooted: its counters start again at 0
    for k in range(1, 11):
        agent.on_odometry(1.0 + k / 100, 0, 0)
    assert agent.counters.board_resets == 1
    assert agent.odom_pose == pytest.approx(before)  # not a jump of -0.5 m


def test_the_lead_fingerprints_its_got_fixes_against_its_reference():
    agent, wheels = _ready(role="lead")
    assert agent.slam is not None
    run(agent, wheels, 0.0, 4.0, got=True)
    assert agent.counters.fixes >= 5
    assert agent.counters.fingerprint_samples >= 1 and len(agent.references) == agent.counters.fixes
