"""Teleop: key and gamepad logic as pure objects, and the I/O loop over a pipe and a loopback serial link."""

import os
import struct
import threading
import time

import pytest

from assistloc_host.link import Link
from assistloc_host.nav.diff_drive import DiffDrive
from assistloc_host.nav.teleop import JS_AXIS, JS_BUTTON, JS_INIT, JoystickConfig, JoystickTeleop, KeyTeleop
from assistloc_host.commands.teleop import drive_loop

DRIVE = DiffDrive(wheel_radius=0.035, wheel_base=0.21, max_wheel_speed=36.6)


def test_keys_hold_for_the_hold_time_then_nothing_is_sent():
    k = KeyTeleop(DRIVE, max_speed=0.3, max_turn_rate=1.5, hold=0.6)
    assert k.command(0.0) is None
    k.press(1.0, "w")
    assert k.speeds(1.0) == pytest.approx((0.15, 0.0))  # half scale to start
    left, right = k.command(1.5)
    assert left == pytest.approx(right) == pytest.approx(0.15 / 0.035)
    assert k.command(1.61) is None  # released: dead-man
    k.press(2.0, "s")
    k.press(2.1, "a")
    v, w = k.speeds(2.2)
    assert v < 0 and w > 0
    left, right = k.command(2.2)
    assert left < right < 0  # reversing while yawing CCW: the right wheel runs backwards slower


def test_auto_repeat_keeps_a_held_key_alive():
    k = KeyTeleop(DRIVE, hold=0.6)
    presses = [0.0] + [0.5 + 0.033 * i for i in range(30)]  # 500 ms delay then ~30 Hz repeat
    active = []
    t = 0.0
    for step in range(200):
        t = step * 0.01
        while presses and presses[0] <= t:
            k.press(presses.pop(0), "d")
        active.append(k.command(t) is not None)
    last_press = 0.5 + 0.033 * 29
    assert all(active[: int(last_press * 100)])
    assert not any(active[int((last_press + 0.61) * 100):])


def test_space_stops_at_once_and_q_quits_and_speed_scale_is_bounded():
    k = KeyTeleop(DRIVE, max_speed=0.4)
    k.press(0.0, "W")
    k.press(0.1, " ")
    assert k.command(0.1) is None and k.stop_requested
    for _ in range(20):
        k.press(0.2, "+")
    k.press(0.2, "w")
    assert k.speeds(0.2) == pytest.approx((0.4, 0.0))  # never above max_speed
    for _ in range(20):
        k.press(0.3, "-")
    assert k.scale == pytest.approx(0.1)
    k.press(0.3, "x")
    k.press(0.3, "")
    k.press(0.4, "q")
    assert k.quit and k.command(0.4) is None


def test_wheel_command_saturates_but_keeps_the_arc():
    fast = DiffDrive(0.035, 0.21, max_wheel_speed=5.0)
    k = KeyTeleop(fast, max_speed=1.0, max_turn_rate=4.0)
    k.scale = 1.0
    k.press(0.0, "w")
    k.press(0.0, "a")
    left, right = k.command(0.0)
    assert max(abs(left), abs(right)) == pytest.approx(5.0)
    v, w = fast.body_speeds(left, right)
    assert w / v == pytest.approx(4.0)


def js(value, kind, number, t=0):
    return struct.pack("<IhBB", t, value, kind, number)


def test_gamepad_events_to_speeds_with_deadzone_and_enable_button():
    j = JoystickTeleop(DRIVE, max_speed=0.3, max_turn_rate=1.5)
    assert j.feed(js(0, JS_AXIS | JS_INIT, 0) + js(0, JS_AXIS | JS_INIT, 1)) == 2
    assert j.command() is None
    j.feed(js(-32767, JS_AXIS, 1))  # stick fully up
    assert j.speeds() == pytest.approx((0.3, 0.0))
    j.feed(js(2000, JS_AXIS, 1) + js(16384, JS_AXIS, 0) + b"\x01\x02")  # a partial event is ignored
    v, w = j.speeds()
    assert v == 0.0 and w < 0  # right on the stick turns clockwise
    gated = JoystickTeleop(DRIVE, config=JoystickConfig(enable_button=4))
    gated.feed(js(-32767, JS_AXIS, 1))
    assert gated.command() is None
    gated.feed(js(1, JS_BUTTON, 4))
    assert gated.command() is not None
    gated.feed(js(0, JS_BUTTON, 4))
    assert gated.command() is None


def test_drive_loop_sends_wheel_commands_only_while_a_key_is_held():
    link = Link.open("loop://", handshake=False, threaded=False, ping_interval=None)
    read_fd, write_fd = os.pipe()
    keys = KeyTeleop(DRIVE, hold=0.5)
    worker = threading.Thread(target=drive_loop, args=(link, read_fd, keys), kwargs={"rate": 20.0, "status": None})
    try:
        worker.start()
        os.write(write_fd, b"w")
        time.sleep(1.2)  # 0.5 s active, then 0.7 s of silence
        os.write(write_fd, b"q")
        worker.join(timeout=5.0)
        assert not worker.is_alive()
        sent = [m for m in link.poll() if m.name == "CMD_WHEELS"]
    finally:
        link.close()
        os.close(read_fd)
        os.close(write_fd)
    moving = [m for m in sent if m["left"] != 0.0]
    assert 6 <= len(moving) <= 13  # 20 Hz for the 0.5 s hold
    assert all(m["left"] == pytest.approx(m["right"]) and m["left"] > 0 for m in moving)
    assert all(m["timeout_ms"] == pytest.approx(0.15) for m in sent)
    assert sent[-1]["left"] == 0.0 and sent[-1]["right"] == 0.0  # stopped on exit
    assert len(sent) == len(moving) + 1  # nothing at all during the silence
