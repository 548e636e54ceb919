"""device/ under the real MicroPython 1.27 (WebAssembly) with the MicroPython stand-in hardware layer."""

from __future__ import annotations

import pytest

from assistloc_host.link.codec import StreamDecoder, encode
from assistloc_host.sim.got import encode_distances
from mp_device import DEVICE, run_device, steady_state_loop

pytestmark = pytest.mark.micropython

MODULES = sorted(p.stem for p in (DEVICE / "lib").glob("*.py"))


def test_every_device_module_imports_and_main_compiles():
    code = f"""
import json
ok = []
for name in {MODULES!r}:
    __import__(name)
    ok.append(name)
with open('/device/main.py') as f:
    compile(f.read(), 'main.py', 'exec')
print(json.dumps({{"imported": ok}}))
"""
    assert run_device(code)["imported"] == MODULES
    assert {"hw", "firmware", "encoders", "got_receiver", "hmc5883l", "vnh5019", "wheel_pid"} <= set(MODULES)


def test_main_loop_allocates_nothing_in_steady_state():
    r = run_device(steady_state_loop(1000))
    assert r["errors"] == []
    assert r["alloc"] == 0, f"{r['alloc']} bytes allocated in 1000 iterations"
    # One second of emulated time: 100 ODOM + 75 MAG + GoT + PONG + BATTERY + STATUS frames were sent.
    assert r["frames"] >= 100 + 75 + 12 + 20 + 2
    assert r["got"] >= 12
    assert r["rx"] == 40
    assert r["target"] == 4000 and r["duty"] > 0


def test_each_board_profile_boots_with_its_encoder_backend():
    code = """
import json
import hw
from loopback import LoopbackSerial
from firmware import Firmware
out = {}
for board, backend in (("teensy41", "machine"), ("esp32", "irq"), ("pico", "pio")):
    fw = Firmware({"board": board, "encoders": {"backend": backend}}, hw, LoopbackSerial())
    out[board] = [fw.errors, type(fw.encoders[0]).__name__ if fw.motors else None]
print(json.dumps(out))
"""
    r = run_device(code)
    assert r["teensy41"] == [[], "HwEncoder"] and r["esp32"] == [[], "IrqEncoder"]
    # No rp2 module on this port: a clear setup error, the board stays up with its motors off.
    assert r["pico"][1] is None and "hardware setup failed" in r["pico"][0][0]


def test_quadrature_table_all_sixteen_transitions():
    code = """
import json
from encoders import QuadDecoder, IrqEncoder, TRANSITIONS
import machine

res = []
for prev in range(4):
    for new in range(4):
        d = QuadDecoder(prev)
        d.update(new)
        res.append([prev, new, d.counts, d.illegal])

# The IRQ backend through stand-in pins: a full forward cycle, then back, then a skipped state.
a = machine.Pin(2)
b = machine.Pin(3)
enc = IrqEncoder(a, b, 1, lambda pin, h: pin.irq(h))
def to(state):
    na, nb = state >> 1, state & 1
    if a.value() != na:
        a.value(na)
        a.handler(a)
    if b.value() != nb:
        b.value(nb)
        b.handler(b)
for s in (2, 3, 1, 0, 2, 3, 1, 0):
    to(s)
fwd = enc.count()
for s in (1, 3, 2, 0):
    to(s)
a.value(1); b.value(1); a.handler(a)  # both changed between two interrupts
print(json.dumps({"res": res, "fwd": fwd, "back": enc.count(), "illegal": enc.illegal()}))
"""
    r = run_device(code)
    seq = [0b00, 0b10, 0b11, 0b01]
    for prev, new, counts, illegal in r["res"]:
        if prev == new:
            assert (counts, illegal) == (0, 0)
        elif seq[(seq.index(prev) + 1) % 4] == new:
            assert (counts, illegal) == (1, 0), (prev, new)
        elif seq[(seq.index(prev) - 1) % 4] == new:
            assert (counts, illegal) == (-1, 0), (prev, new)
        else:
            assert (counts, illegal) == (0, 1), (prev, new)
    assert sum(x[3] for x in r["res"]) == 4
    assert r["fwd"] == 8 and r["back"] == 4 and r["illegal"] == 1


def _got_vectors():
    with_quiet = encode_distances(0x010203, 77, 12, [(200, 42929, 19000), (180, 0x021003, 0x1002)])
    old = encode_distances(0x0A0B0C, 50, None, [(99, 42531, 12345)])
    assert len(old) == 17 or b"\x10" in old  # 17 bytes with one master when nothing needs escaping
    bad_ck = bytearray(old)
    bad_ck[-2] ^= 0x01  # flip a checksum bit
    return [
        ("escapes, 18-byte variant", with_quiet, 1, 0),
        ("17-byte variant", old, 1, 0),
        ("bad checksum", bytes(bad_ck), 0, 1),
        ("truncated then good", with_quiet[:9] + old, 1, 1),
        ("truncated at the end", old[:-3], 0, 0),
        ("line noise around", b"\xff\x55\x03\x10\x00" + old + b"\x7e\x03\x99" + with_quiet, 2, 0),
        ("escape before ETX", b"\x02\x01\x10\x03", 0, 1),
        ("wrong length byte", b"\x02\x05\x01\x04\x05\x03", 0, 1),
    ]


def test_got_parser_vectors():
    vectors = _got_vectors()
    code = f"""
import json
from got_receiver import GotParser
out = []
frames = []
def on_frame():
    frames.append([p.receiver_id, p.level, p.quiet_time, p.count,
                   [[p.tx_id[k], p.rssi[k], p.time_us[k]] for k in range(p.count)]])
for name, data, ok, bad in {vectors!r}:
    p = GotParser(on_frame)
    frames = []
    p.feed(data)
    out.append([name, p.ok, p.bad(), frames])
# byte by byte must give the same as all at once
p = GotParser(on_frame)
frames = []
data = {vectors[5][1]!r}
for i in range(len(data)):
    p.feed(data[i:i + 1])
out.append(["byte by byte", p.ok, p.bad(), frames])
print(json.dumps(out))
"""
    r = run_device(code)
    for (name, _, ok, bad), (rname, rok, rbad, _) in zip(vectors, r):
        assert (rname, rok, rbad) == (name, ok, bad)
    frames = {name: fr for name, _, _, fr in r}
    assert frames["escapes, 18-byte variant"] == [[0x010203, 77, 12, 2, [[42929, 200, 19000], [0x021003, 180, 0x1002]]]]
    assert frames["17-byte variant"] == [[0x0A0B0C, 50, 255, 1, [[42531, 99, 12345]]]]
    assert r[-1][1:3] == [2, 0] and r[-1][3] == frames["line noise around"]


def test_bad_config_is_reported_once_and_keeps_motors_off():
    wheels = encode("CMD_WHEELS", 9, left=4.0, right=4.0, timeout_ms=0)
    code = f"""
import json
import machine
from loopback import LoopbackSerial
import emu_time
import hw
from firmware import Firmware
ser = LoopbackSerial(record=True)
fw = Firmware({{"board": "pico", "motors": {{"pwm_freq": "fast"}}, "pid": {{"kq": 1}}}}, hw, ser)
for i in range(3000):
    emu_time.advance_us(1000)
    if i == 100:
        ser.inject({wheels!r})
    fw.step()
print(json.dumps({{"out": list(ser.record), "motors": fw.motors is None}}))
"""
    r = run_device(code)
    assert r["motors"]
    msgs = StreamDecoder().feed(bytes(r["out"]))
    logs = [m["text"] for m in msgs if m.name == "LOG"]
    assert any("motors.pwm_freq" in t for t in logs) and any("unknown key pid.kq" in t for t in logs)
    assert len(logs) == 2  # once each, not every loop
    nacks = [m for m in msgs if m.name == "NACK"]
    assert [(m["ack_seq"], m["code"]) for m in nacks] == [(9, 3)]
    statuses = [m for m in msgs if m.name == "STATUS"]
    assert statuses and all(m["flags"] & 0x0008 for m in statuses)
    assert not any(m.name == "ODOM" for m in msgs)


def test_frames_on_the_real_stdout_buffer_decode_on_the_host():
    """UsbSerial: the firmware's own binary output through MicroPython's sys.stdout.buffer, no stand-in."""
    from micropython_runner import run_micropython
    from mp_device import MOUNTS, PRELUDE

    code = PRELUDE + """
import gc
import emu_time
import hw
from firmware import Firmware
fw = Firmware({"board": "pico", "encoders": {"backend": "machine"}}, hw)

def run(n, step, adv):
    for i in range(n):
        adv(1000)
        step()

args = (fw.step, emu_time.advance_us)
run(1500, *args)
gc.disable()
a0 = gc.mem_alloc()
run(1000, *args)
print("\\nALLOC", gc.mem_alloc() - a0)
"""
    out = run_micropython(code, MOUNTS)
    frames, _, tail = out.rpartition(b"\nALLOC ")
    assert int(tail) == 0
    dec = StreamDecoder()
    msgs = dec.feed(frames + b"\x00")
    assert dec.rejected == 0
    assert msgs[0].name == "HELLO" and msgs[0]["board"] == "pico"
    odom = [m for m in msgs if m.name == "ODOM"]
    assert 245 <= len(odom) <= 250 and [m.name for m in msgs].count("STATUS") == 2


def test_pid_ramp_antiwindup_battery_and_bridge_truth_table():
    code = """
import json
import machine
from wheel_pid import WheelPID
from battery import Battery
from vnh5019 import VNH5019

# Ramp: 40 rad/s^2 over 10 ms periods moves the setpoint 400 mrad/s per period.
p = WheelPID(500, 8000, 0, 250, 40000)
p.target = 5000
ramp = []
for i in range(3):
    p.update(0, 10, 40000)
    ramp.append(p.setpoint)
# Saturation: the wheel is blocked for 5 s; the integrator must not wind up.
for i in range(500):
    p.update(0, 10, 40000)
saturated = p.duty
p.target = 2000
after = []
for i in range(3):
    after.append(p.update(2000, 10, 1000000))

adc = machine.ADC(machine.Pin(26))
b = Battery(adc, 4.0, 3300, 10500)
machine.SIM.adc_u16 = int(12.0 / 4.0 / 3.3 * 65535)
for i in range(30):
    b.sample()
high = [b.mv, b.low]
machine.SIM.adc_u16 = int(10.45 / 4.0 / 3.3 * 65535)
for i in range(30):
    b.sample()
low = [b.mv, b.low]
machine.SIM.adc_u16 = int(10.55 / 4.0 / 3.3 * 65535)
for i in range(30):
    b.sample()
hysteresis = b.low

pwm = machine.PWM(machine.Pin(2))
ina = machine.Pin(3)
inb = machine.Pin(4)
m = VNH5019(pwm, ina, inb)
table = []
for d in (5000, -10000, 0):
    m.set(d)
    table.append([pwm.duty_u16(), ina.value(), inb.value()])
m.brake()
table.append([pwm.duty_u16(), ina.value(), inb.value()])
m.coast()
table.append([pwm.duty_u16(), ina.value(), inb.value()])
print(json.dumps({"ramp": ramp, "saturated": saturated, "after": after, "high": high, "low": low,
                  "hysteresis": hysteresis, "table": table}))
"""
    r = run_device(code)
    assert r["ramp"] == [400, 800, 1200]
    assert r["saturated"] == 10000
    # The integrator stopped where the output saturated: 10000 - ff 1250 - P 2500 = 6250, plus ff(2 rad/s) 500.
    # Without anti-windup 5 s of error would have driven it to its clamp and the duty would stay at 100 %.
    assert r["after"] == [6750, 6750, 6750]
    assert abs(r["high"][0] - 12000) < 30 and r["high"][1] is False
    assert abs(r["low"][0] - 10450) < 30 and r["low"][1] is True
    assert r["hysteresis"] is True  # 10.55 V is inside the 100 mV band: still low
    assert r["table"] == [[32767, 1, 0], [65535, 0, 1], [0, 1, 0], [65535, 0, 0], [0, 0, 0]]
