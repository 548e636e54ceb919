"""Motors and encoders, wheels free: open loop, closed loop, the command watchdog, the STOP latch."""

from __future__ import annotations

import pytest

from assistloc_protocol import schema
from hil_tests.robot import mean, named

PWM_DUTY = 0.3
MIN_COUNTS = 200  # in 1 s at 30 % duty a 1920-count wheel turns several times
SETPOINTS = (4.0, 8.0)  # rad/s, well inside the 36 rad/s (350 rpm) free-running speed
SPEED_TOL = 0.10
SETTLE_S, MEASURE_S = 1.5, 1.0
WATCHDOG_S = 0.300
STOPPED = 0.05  # a wheel below 5 % of the speed it had is stopped
REST_COUNTS = 2  # a wheel that moves no more than this from some frame on has come to rest there


def wheel_speeds(odom):
    return [m["left_speed"] for m in odom], [m["right_speed"] for m in odom]


def came_to_rest(odom):
    """The first ODOM from which on neither wheel's count moves more than REST_COUNTS, or None.

    Counts, not the board's speed estimate: that one averages over a window and lags the wheel.
    """
    last = odom[-1]
    lo = [last["left_counts"], last["right_counts"]]
    hi = list(lo)
    rest = None
    for m in reversed(odom):
        for i, c in enumerate((m["left_counts"], m["right_counts"])):
            lo[i], hi[i] = min(lo[i], c), max(hi[i], c)
        if max(hi[0] - lo[0], hi[1] - lo[1]) > REST_COUNTS:
            break
        rest = m
    return rest


@pytest.mark.parametrize("direction", [1, -1], ids=["forward", "backward"])
def test_encoders_count_with_the_sign_of_the_duty(robot, direction):
    duty = direction * PWM_DUTY
    odom = named(robot.record(1.0, lambda: robot.pwm(duty, duty)), "ODOM")
    d_left = odom[-1]["left_counts"] - odom[0]["left_counts"]
    d_right = odom[-1]["right_counts"] - odom[0]["right_counts"]
    assert d_left * direction >= MIN_COUNTS, f"left counted {d_left} at duty {duty}"
    assert d_right * direction >= MIN_COUNTS, f"right counted {d_right} at duty {duty}"
    assert odom[-1]["left_duty"] == pytest.approx(duty, abs=1e-3)
    assert odom[-1]["right_duty"] == pytest.approx(duty, abs=1e-3)


@pytest.mark.parametrize("setpoint", SETPOINTS)
def test_closed_loop_speed_within_10_percent(robot, setpoint):
    msgs = robot.record(SETTLE_S + MEASURE_S, lambda: robot.wheels(setpoint, setpoint))
    odom = named(msgs, "ODOM")
    t_from = odom[-1].t_device - MEASURE_S
    left, right = wheel_speeds([m for m in odom if m.t_device >= t_from])
    for side, speeds in (("left", left), ("right", right)):
        v = mean(speeds)
        assert abs(v - setpoint) <= SPEED_TOL * setpoint, f"{side} wheel {v:.2f} rad/s for {setpoint} rad/s"
    assert not named(msgs, "NACK"), named(msgs, "NACK")


def test_watchdog_stops_the_wheels_within_300_ms_of_silence(robot):
    setpoint = SETPOINTS[0]
    robot.record(SETTLE_S, lambda: robot.wheels(setpoint, setpoint, timeout=0))  # 0: the board's own timeout
    robot.wheels(setpoint, setpoint, timeout=0)
    t_last = robot.device_now()  # handled with (or just after) the last command
    msgs = robot.record(1.6)  # long enough for a STATUS after the stop
    after = [m for m in named(msgs, "ODOM") if m.t_device >= t_last]
    assert after and min(abs(after[0]["left_speed"]), abs(after[0]["right_speed"])) > 0.5 * setpoint, \
        "the wheels were not turning when the host fell silent"
    stopped = came_to_rest(after)
    assert stopped is not None and stopped is not after[-1], "the wheels never stopped"
    delay = stopped.t_device - t_last
    assert delay <= WATCHDOG_S, f"wheels stopped {delay * 1000:.0f} ms after the last command"
    later = named(msgs[msgs.index(stopped):], "STATUS")
    assert later and later[-1]["flags"] & schema.ST_WATCHDOG, "STATUS does not report the watchdog"


def test_stop_latches_until_cleared(robot):
    setpoint = SETPOINTS[0]
    robot.record(SETTLE_S, lambda: robot.wheels(setpoint, setpoint))
    assert robot.link.request("STOP", latch=1, timeout=2.0).name == "ACK"
    t_stop = robot.device_now()
    seqs = []
    msgs = robot.record(1.5, lambda: seqs.append(robot.wheels(setpoint, setpoint)))
    robot.device_now()  # answered after every command before it: their replies are in
    msgs += robot.link.poll()
    odom = [m for m in named(msgs, "ODOM") if m.t_device >= t_stop + WATCHDOG_S]
    assert odom and all(abs(m["left_speed"]) <= STOPPED * setpoint and abs(m["right_speed"]) <= STOPPED * setpoint
                        for m in odom), "a wheel turned while STOP was latched"
    refused = {m["ack_seq"] for m in named(msgs, "NACK") if m["code"] == schema.NACK_STOPPED}
    assert set(seqs) <= refused, "CMD_WHEELS during STOP was not refused with NACK_STOPPED"
    assert any(m["flags"] & schema.ST_STOP_LATCHED for m in named(msgs, "STATUS"))

    assert robot.link.request("STOP", latch=0, timeout=2.0).name == "ACK"
    odom = named(robot.record(SETTLE_S, lambda: robot.wheels(setpoint, setpoint)), "ODOM")
    assert mean(wheel_speeds(odom[-10:])[0]) > 0.5 * setpoint, "the wheels did not resume after clearing STOP"
