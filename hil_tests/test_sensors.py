"""Each sensor streams at its rate (in device time) with values a working robot produces at rest."""

from __future__ import annotations

import math

import pytest

from assistloc_protocol import schema
from hil_tests.robot import mean, named, rate_hz

WINDOW_S = 3.0
ODOM_HZ, MAG_HZ, SLOW_HZ = 100.0, 75.0, 1.0
RATE_TOL_HZ = 5.0
EARTH_FIELD_GAUSS = (0.15, 0.9)  # 0.25-0.65 G outdoors; allow indoor steel and the motors' magnets
BATTERY_V = (5.0, 30.0)
GOT_RANGE_US = (1.0 / 343e-6, 11.0 / 343e-6)  # 1..11 m at 343 m/s, the thesis gate


@pytest.fixture(scope="module")
def at_rest(link):
    from hil_tests.robot import Robot

    r = Robot(link)
    r.settle()
    r.drain()
    return r.record(WINDOW_S)


def test_odom_streams_at_100_hz_and_stands_still(at_rest):
    odom = named(at_rest, "ODOM")
    assert abs(rate_hz(odom) - ODOM_HZ) <= RATE_TOL_HZ, f"ODOM at {rate_hz(odom):.1f} Hz"
    for m in odom:
        assert abs(m["left_speed"]) < 0.5 and abs(m["right_speed"]) < 0.5, m.fields
        assert m["left_duty"] == 0 and m["right_duty"] == 0, m.fields
    assert odom[-1]["left_counts"] - odom[0]["left_counts"] in range(-20, 21)


def test_mag_streams_at_75_hz_with_an_earth_sized_field(robot, at_rest):
    if not robot.has(schema.CAP_MAG):
        pytest.skip("magnetometer not enabled in the board's config.json (HELLO caps)")
    mag = named(at_rest, "MAG")
    assert abs(rate_hz(mag) - MAG_HZ) <= RATE_TOL_HZ, f"MAG at {rate_hz(mag):.1f} Hz"
    for m in mag:
        assert not m["flags"] & (schema.MAG_OVERFLOW | schema.MAG_ERROR), m.fields
    field = mean([math.sqrt(m["x"] ** 2 + m["y"] ** 2 + m["z"] ** 2) / m["gain"] for m in mag])
    assert EARTH_FIELD_GAUSS[0] <= field <= EARTH_FIELD_GAUSS[1], f"|B| = {field:.3f} gauss"


def test_battery_and_status_stream_at_1_hz(robot, at_rest):
    status = named(at_rest, "STATUS")
    assert 2 <= len(status) <= 4, f"{len(status)} STATUS in {WINDOW_S} s"
    s = status[-1]
    assert s["loop_hz"] >= ODOM_HZ, f"main loop at {s['loop_hz']} Hz"
    assert s["rx_bad"] == status[0]["rx_bad"], "the board rejected frames from the host"
    assert not s["flags"] & (schema.ST_CONFIG_ERROR | schema.ST_MAG_ERROR), f"STATUS flags {s['flags']:#x}"
    assert s["free_heap"] > 0
    if not robot.has(schema.CAP_BATTERY):
        pytest.skip("battery monitor not enabled in config.json")
    battery = named(at_rest, "BATTERY")
    assert abs(rate_hz(battery) - SLOW_HZ) <= 0.1, f"BATTERY at {rate_hz(battery):.2f} Hz"
    for m in battery:
        assert BATTERY_V[0] <= m["mv"] <= BATTERY_V[1], f"battery {m['mv']:.2f} V"


def test_got_frames_carry_plausible_beacons(robot, at_rest):
    if not robot.has(schema.CAP_GOT):
        pytest.skip("GoT receiver not enabled in config.json")
    got = named(at_rest, "GOT")
    assert got, f"no GOT frame in {WINDOW_S} s: is the GoT system running?"
    for m in got:
        assert m["receiver_id"] != 0 and 0 <= m["level"] <= 100, m.fields
        assert m["beacons"], m.fields
        for b in m["beacons"]:
            assert b["tx_id"] != 0, b
            assert GOT_RANGE_US[0] <= b["time_us"] <= GOT_RANGE_US[1], f"beacon {b['tx_id']}: {b['time_us']} us"
