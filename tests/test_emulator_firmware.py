"""The unmodified firmware in the emulator, driven through pyserial exactly as a host drives a real board (over
the in-process line emulator://NAME, so that no result depends on when the kernel hands a pty's bytes over)."""

from __future__ import annotations

import pytest
import serial

from assistloc_host.emulator.board import EmulatedBoard
from assistloc_host.emulator.robot_model import SimpleRobot
from assistloc_host.link.codec import StreamDecoder, encode
from assistloc_protocol import schema as S
from emulator_host import Host

pytestmark = pytest.mark.emulator


@pytest.fixture
def robot():
    return SimpleRobot()


def _host(model, config=None, **kw):
    return Host(EmulatedBoard(model, config, transport="inprocess", **kw))


def test_hello_announces_protocol_ticks_and_board(robot):
    h = _host(robot)
    try:
        h.send("REQUEST_HELLO")
        hello = h.of("HELLO", h.run(0.05))
        assert len(hello) == 1
        f = hello[0].fields
        assert (f["proto_major"], f["tick_bits"], f["board"]) == (S.PROTO_MAJOR, 30, "teensy41")
        assert f["caps"] & S.CAP_MAG and f["caps"] & S.CAP_GOT and f["caps"] & S.CAP_WDT
        assert h.board.crash is None
    finally:
        h.close()


def test_stream_rates_in_emulated_time(robot):
    h = _host(robot)
    try:
        h.run(0.5)
        msgs = h.run(3.0)
        for name, rate in (("ODOM", 100), ("MAG", 75)):
            t = [m["t_us"] for m in h.of(name, msgs)]
            measured = (len(t) - 1) / ((t[-1] - t[0]) * 1e-6)
            assert abs(measured - rate) <= 5, (name, measured)
        assert 2 <= len(h.of("STATUS", msgs)) <= 4 and 2 <= len(h.of("BATTERY", msgs)) <= 4
        got = h.of("GOT", msgs)
        assert 30 <= len(got) <= 40 and len(got[0]["beacons"]) == 5  # one packet per 80 ms
        status = h.of("STATUS", msgs)[-1]
        assert status["rx_bad"] == 0 and status["got_bad"] == 0 and status["loop_hz"] >= 900
        assert abs(h.of("BATTERY", msgs)[-1]["mv"] - 12.2) < 0.1
        assert h.decoder.rejected == 0
    finally:
        h.close()


@pytest.mark.parametrize("board, backend", [("teensy41", "machine"), ("esp32", "irq"), ("pico", "pio")])
def test_cmd_wheels_reaches_setpoint_within_half_a_second(robot, board, backend):
    h = _host(robot, {"board": board, "encoders": {"backend": backend}})
    try:
        h.run(0.2)
        t_cmd = h.board.t
        target = (5.0, -3.0)
        msgs = h.run(1.0, every=0.05, name="CMD_WHEELS", left=target[0], right=target[1], timeout_ms=0)
        odom = h.of("ODOM", msgs)

        def within(m):
            return (abs(m["left_speed"] - target[0]) <= 0.05 * abs(target[0])
                    and abs(m["right_speed"] - target[1]) <= 0.05 * abs(target[1]))

        first = next(m for m in odom if within(m))
        assert first.t_host - t_cmd < 0.5
        settled = [m for m in odom if t_cmd + 0.5 <= m.t_host]
        assert settled and all(within(m) for m in settled)
        assert abs(robot.omega[0] - 5.0) < 0.25 and abs(robot.omega[1] + 3.0) < 0.15  # the wheels, not the estimate
        assert h.of("NACK", msgs) == [] and h.board.crash is None
        assert h.of("STATUS", msgs)[-1]["enc_illegal"] == 0
    finally:
        h.close()


def test_command_watchdog_stops_wheels_within_300_ms(robot):
    h = _host(robot)
    try:
        h.run(0.1)
        h.run(0.6, every=0.05, name="CMD_WHEELS", left=5.0, right=5.0, timeout_ms=0)
        t_last = h.board.t - 0.05  # the last command went out one period before the end
        assert robot.omega[0] > 4.5
        msgs = h.run(0.15)
        assert robot.omega[0] > 4.5, "the watchdog fired before its 250 ms"
        trace = []
        while h.board.t < t_last + 0.30 - 1e-9:
            h.run(0.005)
            trace.append(abs(robot.omega[0]) + abs(robot.omega[1]))
        assert trace[-1] < 0.05 * 10.0, f"wheels still at {trace[-1]:.2f} rad/s 300 ms after the last command"
        msgs = h.run(0.1)
        odom = h.of("ODOM", msgs)
        assert all(m["left_duty"] == 0 and m["right_duty"] == 0 for m in odom)
        assert odom[-1]["left_speed"] == 0 and odom[-1]["right_speed"] == 0
        h.run(1.0)
        assert h.of("STATUS")[-1]["flags"] & S.ST_WATCHDOG
    finally:
        h.close()


@pytest.mark.parametrize("speed", [8.0, 30.0, 34.0])
def test_watchdog_stop_time_at_any_speed_up_to_top(robot, speed):
    """From the last command to both wheels below 0.25 rad/s: under 300 ms at 8, 30 and 34 rad/s (top ~36.6)."""
    h = _host(robot)
    try:
        h.run(0.1)
        h.run(1.0, every=0.05, name="CMD_WHEELS", left=speed, right=speed, timeout_ms=0)
        t_last = h.board.t - 0.05
        assert robot.omega[0] > 0.95 * speed and robot.omega[1] > 0.95 * speed
        stopped_at = None
        while h.board.t < t_last + 0.5 and stopped_at is None:
            h.run(0.001)
            if abs(robot.omega[0]) < 0.25 and abs(robot.omega[1]) < 0.25:
                stopped_at = h.board.t
        assert stopped_at is not None and stopped_at - t_last < 0.300, (
            f"at {speed} rad/s the wheels took {1000 * ((stopped_at or h.board.t) - t_last):.0f} ms to stop")
        assert stopped_at - t_last > 0.25, "stopped before the 250 ms watchdog"
    finally:
        h.close()


def test_command_timeout_above_sixty_seconds_refused(robot):
    """A per-command timeout_ms is bounded as SET_PARAM cmd_timeout_ms is (20..60000 ms): 65.5 s is refused."""
    h = _host(robot)
    try:
        h.run(0.1)
        seq = h.send("CMD_WHEELS", left=5.0, right=5.0, timeout_ms=65.5)
        msgs = h.run(0.5)
        assert [(m["ack_seq"], m["code"]) for m in h.of("NACK", msgs)] == [(seq, S.NACK_BAD_VALUE)]
        assert abs(robot.omega[0]) < 0.05
        h.send("CMD_WHEELS", left=5.0, right=5.0, timeout_ms=60.0)
        h.run(0.5)
        assert robot.omega[0] > 4.5, "60 s is the largest timeout accepted"
    finally:
        h.close()


def test_stop_latches_until_cleared(robot):
    h = _host(robot)
    try:
        h.run(0.1)
        h.run(0.5, every=0.05, name="CMD_WHEELS", left=4.0, right=4.0, timeout_ms=0)
        seq = h.send("STOP", latch=1)
        msgs = h.run(0.05)
        assert [m["ack_seq"] for m in h.of("ACK", msgs)] == [seq]
        msgs = h.run(0.3, every=0.05, name="CMD_WHEELS", left=4.0, right=4.0, timeout_ms=0)
        assert {m["code"] for m in h.of("NACK", msgs)} == {S.NACK_STOPPED}
        assert abs(robot.omega[0]) < 0.05 and robot.brake[0]
        h.send("STOP", latch=0)
        msgs = h.run(0.6, every=0.05, name="CMD_WHEELS", left=4.0, right=4.0, timeout_ms=0)
        assert h.of("NACK", msgs) == [] and robot.omega[0] > 3.5
    finally:
        h.close()


def test_set_param_ping_and_unknown_param(robot):
    h = _host(robot)
    try:
        ok = h.send("SET_PARAM", param=S.PARAM_BY_NAME["odom_rate_hz"][0], value=50)
        bad = h.send("SET_PARAM", param=999, value=1)
        out_of_range = h.send("SET_PARAM", param=S.PARAM_BY_NAME["kp"][0], value=-5)
        h.send("PING", token=0xC0FFEE)
        msgs = h.run(2.0)
        assert [m["ack_seq"] for m in h.of("ACK", msgs)] == [ok]
        assert [(m["ack_seq"], m["code"]) for m in h.of("NACK", msgs)] == [
            (bad, S.NACK_UNKNOWN_PARAM), (out_of_range, S.NACK_BAD_VALUE)]
        assert h.of("PONG", msgs)[0]["token"] == 0xC0FFEE
        t = [m["t_us"] for m in h.of("ODOM", msgs) if m["t_us"] > 500_000]
        assert abs((len(t) - 1) / ((t[-1] - t[0]) * 1e-6) - 50) <= 2
    finally:
        h.close()


def test_bad_config_reported_once_motors_stay_off(robot):
    h = _host(robot, {"motors": {"left": {"pwm": -3}}, "rates": {"odom_hz": "fast"}})
    try:
        h.send("REQUEST_HELLO")
        msgs = h.run(0.1)
        logs = [m["text"] for m in h.of("LOG", msgs)]
        assert any("motors.left.pwm" in t for t in logs) and any("rates.odom_hz" in t for t in logs)
        msgs = h.run(1.5, every=0.1, name="CMD_WHEELS", left=4.0, right=4.0, timeout_ms=0)
        assert len(h.of("NACK", msgs)) == 15 and {m["code"] for m in h.of("NACK", msgs)} == {S.NACK_CONFIG_ERROR}
        assert h.of("LOG", msgs) == [] and h.of("ODOM", msgs) == []
        assert h.of("STATUS", msgs)[-1]["flags"] & S.ST_CONFIG_ERROR
        assert robot.duty == [0.0, 0.0] and robot.omega == [0.0, 0.0]
    finally:
        h.close()


def test_pio_backend_needs_consecutive_pins(robot):
    h = _host(robot, {"board": "pico", "encoders": {"left": {"b": 14}}})
    try:
        h.send("REQUEST_HELLO")
        msgs = h.run(0.1)
        assert any("encoders.left.b must be a + 1" in m["text"] for m in h.of("LOG", msgs))
        assert h.board.crash is None and h.of("ODOM", msgs) == []
    finally:
        h.close()


@pytest.mark.parametrize("step_us, lossless", [(100, True), (2000, False)])
def test_pio_fifo_sized_for_eight_edges_per_iteration(step_us, lossless):
    """Full speed is ~11 k edges/s: an iteration every 0.1 ms keeps up, every 2 ms (22 edges) overflows the FIFO."""
    robot = SimpleRobot()
    h = Host(EmulatedBoard(robot, {"board": "pico"}, step_us=step_us, transport="inprocess"), slice_s=0.01)
    try:
        h.run(0.1)
        h.run(1.0, every=0.05, name="CMD_PWM", left=1.0, right=1.0, timeout_ms=0)
        msgs = h.run(1.0)  # the watchdog stops the wheels; STATUS reports the count of the run
        true = robot.encoder_counts()[0]
        counted = h.of("ODOM", msgs)[-1]["left_counts"]
        illegal = h.of("STATUS", msgs)[-1]["enc_illegal"]
        assert true > 8000
        if lossless:
            assert counted == true and illegal == 0
        else:
            assert illegal > 0 and counted < true  # lost edges are visible, not silent
    finally:
        h.close()


def test_magnetometer_variants():
    overflow = SimpleRobot(field=(3.0, 0.0, 0.1))  # 3 gauss: beyond the +-1.9 gauss of gain code 1
    h = _host(overflow)
    try:
        mag = h.of("MAG", h.run(0.2))
        assert mag and all(m["x"] == -4096 and m["flags"] & S.MAG_OVERFLOW for m in mag)
    finally:
        h.close()
    h = _host(SimpleRobot(), mag_chip="gy88")
    try:
        mag = h.of("MAG", h.run(0.2))
        assert mag and mag[-1]["x"] == round(0.2 * 1090) and mag[-1]["flags"] == 0
        assert h.board.io.mpu.bypass
    finally:
        h.close()
    h = _host(SimpleRobot(), mag_chip="qmc5883l")
    try:
        h.send("REQUEST_HELLO")
        msgs = h.run(1.1)
        assert any("QMC5883L" in m["text"] and "0x0D" in m["text"] for m in h.of("LOG", msgs))
        assert h.of("MAG", msgs) == [] and h.of("STATUS", msgs)[-1]["flags"] & S.ST_MAG_ERROR
        assert len(h.of("ODOM", msgs)) > 90  # the rest of the robot keeps working
    finally:
        h.close()


def test_two_boards_in_one_process_are_isolated():
    a = _host(SimpleRobot())
    b = _host(SimpleRobot(), {"board": "esp32", "encoders": {"backend": "irq"}})
    try:
        for h in (a, b):
            h.send("REQUEST_HELLO")
        a.run(0.05)
        b.run(0.05)
        assert a.of("HELLO")[0]["board"] == "teensy41" and b.of("HELLO")[0]["board"] == "esp32"
        a.run(0.5, every=0.05, name="CMD_WHEELS", left=3.0, right=3.0, timeout_ms=0)
        b.run(0.5)
        assert a.board.model.omega[0] > 2.5 and b.board.model.omega[0] == 0.0
    finally:
        a.close()
        b.close()


class _FailingMag(SimpleRobot):
    """A bus fault that is not an OSError: the firmware loop dies, as a real bug would."""

    def mag_field(self):
        if 0.5 <= self.t < 0.6:
            raise RuntimeError("injected fault")
        return super().mag_field()


def test_machine_wdt_reboots_a_dead_loop():
    h = _host(_FailingMag())
    try:
        h.run(0.55)
        assert h.board.crash is not None and "injected fault" in h.board.crash
        h.run(1.0)
        assert h.board.resets == 0  # the 2 s WDT has not expired yet
        msgs = h.run(2.5)
        assert h.board.resets == 1 and h.board.crash is None
        assert h.of("HELLO", msgs)  # the boot HELLO of the new firmware
        assert h.of("STATUS", msgs)[-1]["flags"] & S.ST_WDT_RESET
    finally:
        h.close()


def test_reboot_param_and_repl_boot_for_reflashing(robot):
    h = _host(robot, {"motors": {"pwm_freq": 0}})  # a bad config must not prevent it
    reboot = S.PARAM_BY_NAME["reboot"][0]
    try:
        seq = h.send("SET_PARAM", param=reboot, value=1)
        msgs = h.run(0.2)
        assert [m["ack_seq"] for m in h.of("ACK", msgs)] == [seq]
        assert h.board.resets == 1 and not h.board.in_repl and h.of("HELLO", msgs)
        seq = h.send("SET_PARAM", param=reboot, value=2)
        msgs = h.run(0.2)
        assert [m["ack_seq"] for m in h.of("ACK", msgs)] == [seq]
        assert h.board.resets == 2 and h.board.in_repl and h.board.firmware is None
        h.run(3.0)
        assert h.of("STATUS", h.msgs[-5:]) == [] and h.board.resets == 2  # no firmware, no WDT: stays in the REPL
        assert h.board.fs.files == {}  # the flag is consumed: the next reset runs the firmware again
    finally:
        h.close()


def test_lockstep_runs_are_deterministic():
    def run_once() -> bytes:
        board = EmulatedBoard(SimpleRobot(), {"board": "esp32", "encoders": {"backend": "irq"}}, transport="inprocess")
        port = serial.serial_for_url(board.device_path, timeout=0)
        out = bytearray()
        try:
            for k in range(150):
                if k % 5 == 0:
                    port.write(encode("CMD_WHEELS", k & 0xFF, left=3.0 + k * 0.01, right=-2.0, timeout_ms=0))
                board.run_until((k + 1) * 0.01)
                out += port.read(1 << 20)
        finally:
            port.close()
            board.close()
        return bytes(out)

    first = run_once()
    assert len(first) > 5000 and first == run_once()


@pytest.mark.parametrize("stop_signal", ["SIGINT", "SIGTERM"])  # Ctrl-C, a service manager
def test_emulate_command_serves_a_pty_in_real_time(stop_signal):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": f"{root / 'host'}{os.pathsep}{root / 'protocol'}"}
    proc = subprocess.Popen([sys.executable, "-m", "assistloc_host.cli", "emulate", "--board", "pico"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=root)
    try:
        path = proc.stdout.readline().decode().strip()
        assert path.startswith("/dev/"), proc.stderr.read().decode() if proc.poll() is not None else path
        with serial.Serial(path, timeout=0.1) as port:
            port.reset_input_buffer()
            port.write(encode("REQUEST_HELLO", 1))
            dec = StreamDecoder()
            msgs = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                msgs += dec.feed(port.read(4096))
        names = [m.name for m in msgs]
        assert "HELLO" in names and [m for m in msgs if m.name == "HELLO"][0]["board"] == "pico"
        odom = [m["t_us"] for m in msgs if m.name == "ODOM"]
        span = (odom[-1] - odom[0]) * 1e-6
        assert 0.5 < span < 2.5  # paced by the wall clock, not run flat out
    finally:
        proc.send_signal(getattr(signal, stop_signal))
        assert proc.wait(timeout=10) == 0


@pytest.mark.parametrize("board, backend", [("teensy41", "machine"), ("esp32", "irq"), ("pico", "pio")])
@pytest.mark.parametrize("side", [0, 1], ids=["left", "right"])
def test_one_wheel_driven_moves_that_wheel_its_encoder_and_turns_the_right_way(robot, board, backend, side):
    """Catches a left/right swap in pins, bridge, encoder or ODOM fields: only the commanded side moves, counts
    forward, and the robot turns away from it (left wheel forward alone: clockwise, yaw < 0 by REP-103)."""
    h = _host(robot, {"board": board, "encoders": {"backend": backend}})
    try:
        h.run(0.1)
        duty = (0.5, 0.0) if side == 0 else (0.0, 0.5)
        msgs = h.run(0.5, every=0.05, name="CMD_PWM", left=duty[0], right=duty[1], timeout_ms=0)
        odom = h.of("ODOM", msgs)[-1]
        names = ("left", "right")
        driven, idle = names[side], names[1 - side]
        assert robot.omega[side] > 5.0 and robot.omega[1 - side] == 0.0
        assert odom[f"{driven}_counts"] > 500 and odom[f"{idle}_counts"] == 0
        assert odom[f"{driven}_speed"] > 5.0 and odom[f"{idle}_speed"] == 0.0
        assert odom[f"{driven}_duty"] == pytest.approx(0.5) and odom[f"{idle}_duty"] == 0.0
        assert (robot.yaw < -0.05) if side == 0 else (robot.yaw > 0.05)
    finally:
        h.close()
