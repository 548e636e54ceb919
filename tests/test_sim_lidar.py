"""Emulated RPLidar A1: the byte stream decoded by a reference decoder written from FACTS 4, in the box room."""

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
import serial

from assistloc_host.sim.lidar_device import LidarPort, PtyEndpoint, Rfc2217Endpoint, RPLidarA1Device
from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.robot import SimRobot
from assistloc_host.sim.scenario import load_scenario

EMPTY = load_scenario("empty")
START = (0.7, -0.4, 0.5)


def decode_descriptor(data: bytes):
    assert data[:2] == b"\xa5\x5a", data[:8].hex()
    word = int.from_bytes(data[2:6], "little")
    return word & 0x3FFFFFFF, word >> 30, data[6]


def decode_scan_nodes(data: bytes):
    """FACTS 4: b0 = quality<<2 | !S<<1 | S; b1 = angle_q6 low 7 bits<<1 | 1; b2 = high 8; b3-b4 distance_q2."""
    assert len(data) % 5 == 0
    nodes = []
    for i in range(0, len(data), 5):
        b0, b1, b2, b3, b4 = data[i:i + 5]
        s = b0 & 1
        assert ((b0 >> 1) & 1) == 1 - s, "S and !S must differ"
        assert b1 & 1 == 1, "check bit"
        angle = ((b1 >> 1) | (b2 << 7)) / 64.0
        dist = (b3 | (b4 << 8)) / 4.0
        nodes.append((s, b0 >> 2, angle, dist))
    return nodes


def box_distance(x, y, angle, half=3.0):
    """Distance from (x, y) along angle to the walls of the square room |x|, |y| <= half."""
    c, s = math.cos(angle), math.sin(angle)
    ts = []
    if abs(c) > 1e-12:
        ts.append(((half if c > 0 else -half) - x) / c)
    if abs(s) > 1e-12:
        ts.append(((half if s > 0 else -half) - y) / s)
    return min(t for t in ts if t > 0)


@pytest.fixture
def lidar():
    cfg = dataclasses.replace(EMPTY.robots[0], start=START)
    robot = SimRobot(cfg, EMPTY.world, EMPTY.beacons, EMPTY.got, EMPTY.tall_obstacles(0.2),
                     np.random.SeedSequence(1), 0.002)
    model = RPLidarA1Model(EMPTY.world, np.random.default_rng(4), points_per_rev=360, rate_jitter=0.0,
                           range_sigma_abs=0.0, range_sigma_rel=0.0, dropout=0.0)
    port = LidarPort(RPLidarA1Device(model, robot.pose_at), PtyEndpoint())
    ser = serial.Serial(port.path, 115200, timeout=0)
    yield port, ser, robot
    ser.close()
    port.close()


def exchange(port, ser, request: bytes, t: float, settle=0.02) -> bytes:
    ser.write(request)
    deadline = time.monotonic() + 2.0
    while True:
        port.run_until(t)
        time.sleep(settle)
        data = ser.read(1 << 20)
        if data or time.monotonic() > deadline:
            return data


def read_until(port, ser, t0, t1, dt=0.01):
    out = bytearray()
    t = t0
    while t < t1 - 1e-9:
        t += dt
        port.run_until(t)
        out += ser.read(1 << 20)
    time.sleep(0.02)
    return bytes(out + ser.read(1 << 20))


def test_info_health_and_samplerate_answers(lidar):
    port, ser, _ = lidar
    info = exchange(port, ser, b"\xa5\x50", 0.0)
    assert decode_descriptor(info[:7]) == (20, 0, 0x04) and len(info) == 27
    assert info[7] == 0x18 and (info[9], info[8]) == (1, 29)
    health = exchange(port, ser, b"\xa5\x52", 0.0)
    assert decode_descriptor(health[:7]) == (3, 0, 0x06) and health[7:] == b"\x00\x00\x00"
    rate = exchange(port, ser, b"\xa5\x59", 0.0)
    assert decode_descriptor(rate[:7]) == (4, 0, 0x15)
    assert int.from_bytes(rate[7:9], "little") == round(1e6 / (5.5 * 360))
    banner = exchange(port, ser, b"\xa5\x40", 0.0)
    assert banner.startswith(b"RP LIDAR System.")


def test_scan_ranges_equal_the_analytic_box_distance_to_1mm(lidar):
    """Acceptance 1 + 2: noise off, every decoded node matches the analytic distance to the walls."""
    port, ser, robot = lidar
    robot.advance(1.0)
    head = exchange(port, ser, b"\xa5\x20", 1.0, settle=0.0)
    assert decode_descriptor(head[:7]) == (5, 1, 0x81)
    data = head[7:] + read_until(port, ser, 1.0, 1.0 + 3.0 / 5.5 + 0.05)
    nodes = decode_scan_nodes(data)
    starts = [i for i, n in enumerate(nodes) if n[0] == 1]
    assert len(starts) == 4 and np.diff(starts).tolist() == [360, 360, 360]  # 3 whole revolutions + 1 started
    x, y, yaw = START
    for s, quality, wire_deg, dist_mm in nodes:
        assert dist_mm > 0 and 0 < quality < 64
        expected = box_distance(x, y, yaw - math.radians(wire_deg)) * 1000.0
        assert abs(dist_mm - expected) <= 1.0, (wire_deg, dist_mm, expected)
    angles = [n[2] for n in nodes[starts[0]:starts[1]]]
    assert max(np.diff(angles) % 360) < 2.0  # one clockwise revolution in ~1 degree steps


def test_nodes_arrive_at_measurement_time_and_stop_on_stop(lidar):
    port, ser, _ = lidar
    exchange(port, ser, b"\xa5\x20", 0.0)
    first = read_until(port, ser, 0.0, 0.5)
    assert len(first) // 5 == pytest.approx(0.5 * 5.5 * 360, abs=3)  # 1980 samples/s, streamed, not in bursts
    ser.write(b"\xa5\x25")  # STOP has no answer
    time.sleep(0.02)
    port.run_until(0.5)
    ser.reset_input_buffer()
    assert read_until(port, ser, 0.5, 1.0) == b""


def decode_express(data: bytes):
    """Legacy express packets (84 bytes): sync 0xA/0x5 nibbles, XOR checksum, start angle q6, 16 cabins."""
    packets = []
    for i in range(0, len(data) - 83, 84):
        p = data[i:i + 84]
        assert p[0] >> 4 == 0xA and p[1] >> 4 == 0x5
        cs = 0
        for b in p[2:]:
            cs ^= b
        assert cs == (p[0] & 0xF) | ((p[1] & 0xF) << 4)
        word = int.from_bytes(p[2:4], "little")
        dists = []
        for c in range(16):
            o = 4 + 5 * c
            dists += [int.from_bytes(p[o:o + 2], "little") >> 2, int.from_bytes(p[o + 2:o + 4], "little") >> 2]
        packets.append(((word & 0x7FFF) / 64.0, word >> 15, dists))
    return packets


def test_legacy_express_scan_decodes(lidar):
    port, ser, _ = lidar
    req = bytes([0xA5, 0x82, 0x05, 0, 0, 0, 0, 0])
    cs = 0
    for b in req:
        cs ^= b
    head = exchange(port, ser, req + bytes([cs]), 0.0)
    assert decode_descriptor(head[:7]) == (84, 1, 0x82)
    packets = decode_express(head[7:] + read_until(port, ser, 0.0, 1.0))
    assert len(packets) == pytest.approx(5.5 * 360 / 32, abs=2)
    assert packets[0][1] == 1 and all(p[1] == 0 for p in packets[1:])
    x, y, yaw = START
    for (a0, _, dists), (a1, _, _) in zip(packets, packets[1:]):
        step = ((a1 - a0) % 360) / 32
        for k, d in enumerate(dists):
            wire = a0 + k * step
            # Without angle compensation the interpolated angle is within one sample step of the true one
            # (the sampling phase moves between revolutions), so the range lies within that span's distances.
            span = [box_distance(x, y, yaw - math.radians(wire + e)) * 1000 for e in np.linspace(-1.1, 1.1, 23)]
            assert min(span) - 1 <= d <= max(span) + 1


def test_dtr_drives_the_motor_over_rfc2217():
    cfg = dataclasses.replace(EMPTY.robots[0], start=START)
    robot = SimRobot(cfg, EMPTY.world, EMPTY.beacons, EMPTY.got, EMPTY.tall_obstacles(0.2),
                     np.random.SeedSequence(1), 0.002)
    model = RPLidarA1Model(EMPTY.world, np.random.default_rng(4))
    port = LidarPort(RPLidarA1Device(model, robot.pose_at, spin_up=0.2), Rfc2217Endpoint())
    stop = threading.Event()
    wall0 = time.monotonic()

    def poll():  # the device side, paced by the wall clock as in real-time mode
        while not stop.is_set():
            port.run_until(time.monotonic() - wall0)
            time.sleep(0.005)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        ser = serial.serial_for_url(port.path, 115200, timeout=0.3)
        ser.dtr = True  # DTR high: motor stopped
        ser.write(b"\xa5\x20")
        head = ser.read(7)
        assert decode_descriptor(head) == (5, 1, 0x81)
        time.sleep(0.4)
        ser.reset_input_buffer()
        time.sleep(0.3)
        assert ser.in_waiting == 0 and not port.device.motor
        ser.dtr = False  # DTR low: motor runs, nodes flow after spin-up
        time.sleep(0.8)
        assert port.device.motor
        nodes = decode_scan_nodes(ser.read(5 * 200))
        assert len(nodes) == 200
        ser.close()
    finally:
        stop.set()
        thread.join()
        port.close()


def test_points_are_taken_from_the_pose_at_their_own_time(lidar):
    """A spinning robot skews the scan: each node matches the pose at its measurement time, not the scan start."""
    port, ser, robot = lidar
    robot.set_motor(0, -0.3, False)
    robot.set_motor(1, 0.3, False)
    robot.advance(2.0)  # steady turn in place
    t0 = 2.0
    head = exchange(port, ser, b"\xa5\x20", t0, settle=0.0)
    data = head[7:]
    t = t0
    while t < t0 + 1.0 / 5.5 + 0.02:
        t += 0.005
        robot.advance(t)
        port.run_until(t)
        data += ser.read(1 << 20)
    time.sleep(0.02)
    nodes = decode_scan_nodes(data + ser.read(1 << 20))[:360]
    assert nodes[0][0] == 1
    times = t0 + np.arange(360) / (5.5 * 360)
    xs, ys, yaws = robot.pose_at(times)
    assert yaws[-1] - yaws[0] > 0.3  # the robot turned ~20 degrees during the revolution
    own, start = [], []
    for (_, _, wire, dist), x, y, yaw in zip(nodes, xs, ys, yaws):
        own.append(abs(dist - box_distance(x, y, yaw - math.radians(wire)) * 1000))
        start.append(abs(dist - box_distance(x, y, yaws[0] - math.radians(wire)) * 1000))
    assert max(own) <= 1.0
    assert max(start) > 50.0


def test_a_revolution_is_remeasured_when_the_robot_changes_speed_during_it(lidar):
    """Measured at its start from an extrapolated pose, a revolution is measured again when the robot starts
    turning mid-way, so every node still matches the pose at its own time (to the device's tolerance)."""
    port, ser, robot = lidar
    t0 = 1.0
    robot.advance(t0)
    head = exchange(port, ser, b"\xa5\x20", t0, settle=0.0)
    data, t = head[7:], t0
    while t < t0 + 1.0 / 5.5 + 0.02:
        t += 0.005
        if abs(t - (t0 + 0.03)) < 1e-9:
            robot.set_motor(0, -0.4, False)
            robot.set_motor(1, 0.4, False)
        robot.advance(t)
        port.run_until(t)
        data += ser.read(1 << 20)
    time.sleep(0.02)
    nodes = decode_scan_nodes(data + ser.read(1 << 20))[:360]
    assert port.device.remeasured >= 1
    times = t0 + np.arange(360) / (5.5 * 360)
    xs, ys, yaws = robot.pose_at(times)
    assert yaws[-1] - yaws[0] > 0.2
    for (_, _, wire, dist), x, y, yaw in zip(nodes, xs, ys, yaws):
        expected = box_distance(x, y, yaw - math.radians(wire)) * 1000
        # Tolerance 10 mm, 10 mrad: a yaw error e moves the hit by about r * e (more at grazing incidence: 3x).
        assert abs(dist - expected) <= 3 * expected * 0.01 + 10 + 1
