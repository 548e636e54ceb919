"""Magnetometer calibration procedure (spin, collect, fit) and `assistloc calibrate mag` against the emulator."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from assistloc_host.cli import main
from assistloc_host.localization import MagCalibration, OdometryConfig
from assistloc_host.localization.ekf import wrap_angle
from assistloc_host.localization.mag_spin import FAILED, FINISHED, SPINNING, MagSpinCalibration

ODO = OdometryConfig(wheel_radius_left=0.04, wheel_radius_right=0.04, wheel_base=0.2)
SOFT = np.array([[1.1, 0.05], [0.05, 0.9]])
HARD = np.array([0.04, 0.07])


def raw(yaw):
    a = -yaw  # field along the map x axis
    m = SOFT @ (0.2 * np.array([math.cos(a), math.sin(a)])) + HARD
    return int(round(m[0] * 1090)), int(round(m[1] * 1090)), -400


def test_spin_turns_until_enough_rotation_then_stops_and_fits():
    proc = MagSpinCalibration(ODO, turn_rate=0.5, turns=1.25, north_yaw=0.0)
    counts_per_m = ODO.counts_per_rev / (2 * math.pi * ODO.wheel_radius_left)
    yaw, travel, t = 0.0, np.zeros(2), 0.0
    while proc.state == SPINNING and t < 60:
        left, right = proc.command(t)  # wheel rad/s
        dt = 0.02
        travel += np.array([left, right]) * ODO.wheel_radius_left * dt
        yaw += (right - left) * ODO.wheel_radius_left / ODO.wheel_base * dt
        t += dt
        proc.add_odometry(t, *(int(c) for c in np.floor(travel * counts_per_m)))
        if round(t / dt) % 3 == 0:
            proc.add_mag(t, *raw(yaw))
    assert proc.state == FINISHED
    assert 2 * math.pi * 1.25 <= yaw <= 2 * math.pi * 1.3  # stopped right after the requested turns
    assert proc.command(t + 1.0) == (0.0, 0.0)
    cal = proc.result()
    err = [wrap_angle(cal.heading(raw(y)) - y) for y in np.linspace(-3, 3, 50)]
    assert math.degrees(max(map(abs, err))) < 1.0


def test_spin_fails_with_a_reason_when_the_robot_does_not_turn():
    proc = MagSpinCalibration(ODO, timeout_s=5.0)
    for k in range(400):
        t = 0.02 * k
        proc.command(t)
        proc.add_odometry(t, 0, 0)
    assert proc.state == FAILED and "wheels blocked" in proc.failure
    with pytest.raises(ValueError, match="wheels blocked"):
        proc.result()


@pytest.mark.emulator
def test_calibrate_mag_emulated_stores_the_fit(tmp_path, capsys):
    from assistloc_host.commands.calibrate import IronDistortedRobot
    from assistloc_host.emulator.robot_model import SimpleRobot

    config = tmp_path / "host.json"
    config.write_text(json.dumps({"robot": "client-1"}))
    assert main(["calibrate", "mag", "--emulate", "--config", str(config), "--north-yaw", "0"]) == 0
    out = capsys.readouterr().out
    assert "sectors 12/12" in out and "stored in" in out
    stored = json.loads(config.read_text())
    assert stored["robot"] == "client-1"
    cal = MagCalibration.from_dict(stored["magnetometer"])
    distorted = IronDistortedRobot(SimpleRobot())
    assert cal.center == pytest.approx(distorted.hard, abs=0.002)
    for yaw in np.linspace(-3.0, 3.0, 13):
        distorted._robot.yaw = yaw
        x, y, z = (round(v * 1090) for v in distorted.mag_field())
        assert abs(wrap_angle(cal.heading((x, y, z)) - yaw)) < math.radians(1.0)


@pytest.mark.emulator
@pytest.mark.slow
def test_calibrate_mag_over_a_serial_port_in_real_time(tmp_path):
    """The --port path: the threaded link on the emulated board's pty, the board paced by the wall clock."""
    from assistloc_host.emulator.board import EmulatedBoard
    from assistloc_host.emulator.robot_model import SimpleRobot

    board = EmulatedBoard(SimpleRobot())
    stop = threading.Event()

    def pace():
        t0 = time.monotonic()
        while not stop.is_set():
            board.run_until(time.monotonic() - t0)
            stop.wait(0.002)

    pacer = threading.Thread(target=pace, daemon=True)
    pacer.start()
    try:
        config = tmp_path / "host.json"
        rc = main(["calibrate", "mag", "--port", board.device_path, "--config", str(config),
                   "--turn-rate", "2.5", "--turns", "1.1", "--timeout", "20"])
    finally:
        stop.set()
        pacer.join(timeout=5)
        board.close()
    assert rc == 0
    cal = MagCalibration.from_dict(json.loads(config.read_text())["magnetometer"])
    assert cal.radius_gauss == pytest.approx(0.2, rel=0.02) and cal.center == pytest.approx((0.0, 0.0), abs=0.003)


def test_calibrate_refuses_bad_arguments(capsys):
    assert main(["calibrate", "mag", "--emulate", "--turns", "0.5"]) == 2
    assert "--turns must be >= 1" in capsys.readouterr().err
