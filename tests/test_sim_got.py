"""GoT error model and receiver frames, checked through the UART bytes with a decoder written from FACTS 2."""

import dataclasses
import math

import numpy as np
import pytest

from assistloc_host.sim.got import Beacon, GotParams, GotReceiver, InterferenceZone, encode_distances
from assistloc_host.sim.robot import SimRobot
from assistloc_host.sim.scenario import load_scenario
from assistloc_host.sim.zones import Circle, Polygon

C = 343.0


def decode_got_stream(data: bytes):
    """Reference decoder: STX LEN <layer 3> CKS_LO CKS_HI ETX with 0x10-escapes and Fletcher-16 (FACTS 2)."""
    frames, bad = [], 0
    i = 0
    while True:
        try:
            i = data.index(0x02, i)
        except ValueError:
            break
        j = data.index(0x03, i + 1)
        raw, k = bytearray(), i + 1
        while k < j:
            if data[k] == 0x10:
                raw.append(data[k + 1] - 0x20)
                k += 2
            else:
                raw.append(data[k])
                k += 1
        i = j + 1
        n, body, cks = raw[0], bytes(raw[1:-2]), raw[-2:]
        s1 = s2 = 0
        for b in body:
            s1 = (s1 + b) % 255
            s2 = (s2 + s1) % 255
        if n != len(body) or (s1, s2) != (cks[0], cks[1]) or body[0] != 1:
            bad += 1
            continue
        # 7 header bytes with quiet_time, 6 without (the older receivers), then 6 per master.
        has_quiet = (len(body) - 7) % 6 == 0
        off = 7 if has_quiet else 6
        count = body[off - 1]
        masters = []
        for m in range(count):
            o = off + 6 * m
            masters.append((body[o], int.from_bytes(body[o + 1:o + 4], "little"),
                            int.from_bytes(body[o + 4:o + 6], "little")))
        frames.append({"receiver": int.from_bytes(body[1:4], "little"), "level": body[4],
                       "quiet": body[5] if has_quiet else None, "masters": masters})
    return frames, bad


def ranges_by_beacon(frames):
    out = {}
    for f in frames:
        for _, tx, t_us in f["masters"]:
            out.setdefault(tx, []).append(t_us * C * 1e-6)
    return {k: np.array(v) for k, v in out.items()}


def test_frame_escapes_and_checksum_round_trip():
    # Receiver id and time chosen so that 0x02, 0x03 and 0x10 occur in the layer-3 bytes.
    frame = encode_distances(0x021003, 100, 16, [(2, 0x100302, 0x0310)])
    assert frame[0] == 0x02 and frame[-1] == 0x03
    assert 0x02 not in frame[1:-1] and 0x03 not in frame[1:-1]
    frames, bad = decode_got_stream(frame)
    assert bad == 0
    assert frames == [{"receiver": 0x021003, "level": 100, "quiet": 16, "masters": [(2, 0x100302, 0x0310)]}]
    short, bad = decode_got_stream(encode_distances(7, 50, None, [(9, 5, 1234)]))
    assert bad == 0 and short[0]["quiet"] is None and short[0]["masters"] == [(9, 5, 1234)]
    corrupt = bytearray(frame)
    corrupt[-3] ^= 0x01
    assert decode_got_stream(bytes(corrupt))[1] == 1


def test_static_range_std_matches_sigma_through_the_uart():
    """Acceptance 1: ranges of a static receiver scatter with the configured sigma (within 10 %)."""
    sc = load_scenario("empty")
    got = dataclasses.replace(sc.got, sigma=0.04, dropout=0.0, multipath_rate=0.0)
    cfg = sc.robots[0]
    robot = SimRobot(cfg, sc.world, sc.beacons, got, sc.tall_obstacles(0.2), np.random.SeedSequence(7), 0.004)
    data = bytearray()
    for k in range(1, 161):  # 160 s: 2000 pings, 500 per beacon
        robot.advance(float(k))
        data += robot.got_bytes()
    frames, bad = decode_got_stream(bytes(data))
    assert bad == 0 and len(frames) == 2000
    assert all(f["receiver"] == cfg.receiver_id for f in frames)
    rx, ry, rz = robot.receiver_position()
    for b in sc.beacons:
        r = ranges_by_beacon(frames)[b.id]
        true = math.dist((rx, ry, rz), (b.x, b.y, b.z))
        assert abs(r.std(ddof=1) - 0.04) < 0.004, (b.id, r.std(ddof=1))
        assert abs(r.mean() - true) < 4 * 0.04 / math.sqrt(len(r)) + 0.001


def _pings(receiver: GotReceiver, pos, n):
    for _ in range(n):
        receiver.ping(*pos)
    return receiver


def test_interference_zone_scales_and_biases_the_range():
    """Acceptance 1: inside the zone the range bias matches the configured x1.1 (and an additive bias)."""
    beacon = Beacon(0, -2.0, 4.0, 5.0, (InterferenceZone(Circle(-2.0, 4.0, 2.5), scale=1.1),
                                        InterferenceZone(Polygon(((3.0, -1.0), (5.0, -1.0), (5.0, 1.0), (3.0, 1.0))),
                                                         bias=0.25)))
    p = GotParams(sigma=0.03, dropout=0.0)
    for pos, expect in (((-1.0, 3.0, 0.2), lambda d: 1.1 * d), ((4.0, 0.0, 0.2), lambda d: d + 0.25),
                        ((1.0, 0.0, 0.2), lambda d: d)):
        rec = _pings(GotReceiver(p, (beacon,), 1, np.random.default_rng(3)), pos, 1500)
        true = np.array([q.true_range for q in rec.pings])
        got = np.array([q.range for q in rec.pings])
        assert abs(np.mean(got) - expect(true[0])) < 0.004, pos
        frames, bad = decode_got_stream(rec.take_bytes(1e9))
        assert bad == 0 and abs(ranges_by_beacon(frames)[0].mean() - expect(true[0])) < 0.004


def test_thesis_beacon_zero_reads_ten_percent_long_only_near_it():
    sc = load_scenario("thesis-maze")
    p = dataclasses.replace(sc.got, sigma=0.0, dropout=0.0, multipath_rate=0.0)
    b0 = sc.beacons[0]
    inside = _pings(GotReceiver(p, (b0,), 1, np.random.default_rng(1)), (-1.0, 3.0, 0.2), 1).pings[0]
    outside = _pings(GotReceiver(p, (b0,), 1, np.random.default_rng(1)), (2.0, -1.0, 0.2), 1).pings[0]
    assert inside.range == pytest.approx(1.1 * inside.true_range, abs=0.001)
    assert outside.range == pytest.approx(outside.true_range, abs=0.001)


def test_polling_is_round_robin_every_80_ms_with_dropouts_gate_and_jumps():
    beacons = tuple(Beacon(i, 0.0, float(i), 3.0) for i in range(1, 6)) + (Beacon(99, 40.0, 0.0, 3.0),)
    p = GotParams(sigma=0.0, dropout=0.1, multipath_rate=0.05, multipath_jump=(0.5, 0.6), range_gate=(0.5, 12.0))
    rec = GotReceiver(p, beacons, 1, np.random.default_rng(5))
    for k in range(6000):
        assert rec.poll_due(k * 0.08 + 1e-9)
        rec.ping(0.0, 0.0, 0.0)
    ids = [q.beacon_id for q in rec.pings]
    assert ids[:7] == [1, 2, 3, 4, 5, 99, 1]
    assert rec.next_poll == pytest.approx(6000 * 0.08)
    far = [q for q in rec.pings if q.beacon_id == 99]
    assert all(math.isnan(q.range) for q in far)  # 40 m: outside the range gate, never reported
    near = np.array([[q.true_range, q.range] for q in rec.pings if q.beacon_id != 99])
    lost = np.isnan(near[:, 1])
    assert 0.08 < lost.mean() < 0.12
    err = near[~lost, 1] - near[~lost, 0]
    jumps = err > 0.4
    assert 0.03 < jumps.mean() < 0.07
    assert np.all((err[jumps] > 0.49) & (err[jumps] < 0.61)) and np.all(np.abs(err[~jumps]) < 0.001)


def test_tall_obstacle_lengthens_the_path_only_when_it_blocks():
    sc = load_scenario("aau-lab")
    p = dataclasses.replace(sc.got, sigma=0.0, dropout=0.0, multipath_rate=0.0)
    beacon = next(b for b in sc.beacons if b.id == 42928)  # (10.157, 4.204, 5.499), behind the 2.2 m shelf
    obstacles = sc.tall_obstacles(0.2)
    behind = _pings(GotReceiver(p, (beacon,), 1, np.random.default_rng(1), obstacles), (6.6, 0.5, 0.2), 1).pings[0]
    clear = _pings(GotReceiver(p, (beacon,), 1, np.random.default_rng(1), obstacles), (6.0, 3.5, 0.2), 1).pings[0]
    assert behind.range > behind.true_range + 0.05
    assert clear.range == pytest.approx(clear.true_range, abs=0.001)


def test_range_is_to_where_the_receiver_hears_the_ping():
    """A moving receiver's range is the sound's path to its position at reception, not at emission: driving away
    at 0.5 m/s it hears the ping 0.5 m/s x the flight farther out, and the ground truth records that position."""
    p = GotParams(sigma=0.0, dropout=0.0, multipath_rate=0.0, temperature_drift=0.0, temperature_swing=0.0)
    beacon = Beacon(0, 0.0, 0.0, 3.0)
    rec = GotReceiver(p, (beacon,), 1, np.random.default_rng(0))
    rec.ping(4.0, 0.0, 0.2, 0.5, 0.0)
    ping = rec.pings[0]
    at_emission = math.dist((4.0, 0.0, 0.2), (0.0, 0.0, 3.0))
    flight = ping.true_range / p.speed_of_sound
    assert ping.x == pytest.approx(4.0 + 0.5 * flight, abs=1e-12) and ping.y == 0.0
    assert ping.true_range == pytest.approx(math.dist((ping.x, 0.0, 0.2), (0.0, 0.0, 3.0)), abs=1e-12)
    assert ping.true_range - at_emission == pytest.approx(0.5 * flight * 4.0 / at_emission, rel=1e-3)  # ~6 mm
    assert ping.range == pytest.approx(ping.true_range, abs=p.speed_of_sound * 1e-6)  # the µs the frame counts in
    still = GotReceiver(p, (beacon,), 1, np.random.default_rng(0))
    still.ping(4.0, 0.0, 0.2)
    assert still.pings[0].true_range == pytest.approx(at_emission, abs=1e-12)


def test_receiver_velocity_is_the_twist_at_its_offset():
    """Turning in place, a receiver mounted ahead of the axle moves sideways at w x offset; driving, at v."""
    sc = load_scenario("empty")
    cfg = dataclasses.replace(sc.robots[0], receiver_offset=(0.1, 0.0, 0.2))
    robot = SimRobot(cfg, sc.world, sc.beacons, sc.got, sc.tall_obstacles(0.2), np.random.SeedSequence(7), 0.004)
    b = robot.body
    b.yaw, b.v, b.w = math.pi / 2, 0.0, 1.0
    vx, vy = robot.receiver_velocity()
    assert (vx, vy) == (pytest.approx(-0.1), pytest.approx(0.0, abs=1e-12))
    b.v, b.w = 0.3, 0.0
    vx, vy = robot.receiver_velocity()
    assert (vx, vy) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.3))
