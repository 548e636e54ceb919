"""The protocol package under the real MicroPython interpreter: same bytes both ways, no allocation."""

import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from assistloc_host.link import codec
from assistloc_host.link.random_messages import random_message, si_fields
from assistloc_protocol import schema
from micropython_runner import ROOT, run_micropython

DEVICE_TYPES = [m[0] for m in schema.MESSAGES if m[2] == schema.DEVICE_TO_HOST]


def _literal(messages) -> str:
    """Messages as a MicroPython literal: (type, seq, values, items, tail) with bytes as bytes."""
    return repr([(m.type_id, m.seq, m.values, m.items, m.tail) for m in messages])


def _messages(seed: int, n_per_type: int):
    rng = random.Random(seed)
    return [random_message(rng, m[0]) for m in schema.MESSAGES for _ in range(n_per_type)]


ENCODE_IN_MP = """
import binascii
from assistloc_protocol.frames import FrameEncoder
enc = FrameEncoder()
for t, seq, values, items, tail in MESSAGES:
    v = enc.values(t)
    for i in range(len(values)):
        v[i] = values[i]
    slots = enc.items(t)
    for k in range(len(items)):
        for i in range(len(items[k])):
            slots[k][i] = items[k][i]
    n = enc.set_tail(t, tail) if tail else 0
    print(binascii.hexlify(enc.encode(t, seq, len(items), n)).decode())
"""


@pytest.mark.micropython
def test_frames_encoded_in_micropython_decode_in_cpython_byte_identical():
    messages = _messages(11, 20)
    out = run_micropython("MESSAGES = " + _literal(messages) + ENCODE_IN_MP).decode().split()
    assert len(out) == len(messages)
    for line, msg in zip(out, messages):
        frame = bytes.fromhex(line)
        assert frame == codec.encode(msg.type_id, msg.seq, **si_fields(msg))
        decoded = codec.StreamDecoder().feed(frame)
        assert len(decoded) == 1 and decoded[0].type_id == msg.type_id and decoded[0].seq == msg.seq


DECODE_IN_MP = """
import binascii, json
from assistloc_protocol.frames import FrameDecoder, FrameEncoder
enc = FrameEncoder()
def on_frame(t, seq, vals):
    items = dec.items(t)
    its = [list(items[k]) for k in range(dec.count)] if items is not None else []
    tail = bytes(dec.tail(t)[:dec.tail_len])
    plain = [binascii.hexlify(v).decode() if isinstance(v, bytes) else v for v in vals]
    # Re-encode what was decoded: the bytes must come back unchanged.
    v = enc.values(t)
    for i in range(len(vals)):
        v[i] = vals[i]
    for k in range(len(its)):
        for i in range(len(its[k])):
            enc.items(t)[k][i] = its[k][i]
    n = enc.set_tail(t, tail) if tail else 0
    again = binascii.hexlify(enc.encode(t, seq, len(its), n)).decode()
    print(json.dumps([t, seq, plain, its, binascii.hexlify(tail).decode(), again]))
dec = FrameDecoder(on_frame)
dec.feed(binascii.unhexlify(STREAM))
print(json.dumps([dec.ok, dec.rejected()]))
"""


@pytest.mark.micropython
def test_frames_encoded_in_cpython_decode_in_micropython_byte_identical():
    messages = _messages(12, 20)
    frames = [codec.encode(m.type_id, m.seq, **si_fields(m)) for m in messages]
    stream = b"\x00\x13\x37garbage".join(frames)  # garbage between frames must not cost one
    out = run_micropython(f"STREAM = {stream.hex()!r}" + DECODE_IN_MP).decode().splitlines()
    rows = [json.loads(line) for line in out]
    assert rows[-1] == [len(messages), len(messages) - 1]
    for (t, seq, plain, items, tail, again), msg, frame in zip(rows[:-1], messages, frames):
        values = [bytes.fromhex(v).rstrip(b"\0") if isinstance(v, str) else v for v in plain]
        assert (t, seq, values, items, bytes.fromhex(tail)) == (msg.type_id, msg.seq, msg.values, msg.items,
                                                                msg.tail)
        assert bytes.fromhex(again) == frame


ALLOC_IN_MP = """
import gc
from assistloc_protocol import schema
from assistloc_protocol.frames import FrameDecoder, FrameEncoder
enc = FrameEncoder()
for t, seq, values, items, tail in MESSAGES:
    v = enc.values(t)
    for i in range(len(values)):
        v[i] = values[i]
    slots = enc.items(t)
    for k in range(len(items)):
        for i in range(len(items[k])):
            slots[k][i] = items[k][i]
    if tail:
        enc.set_tail(t, tail)

def encode_many(t, count, tail_len, n):
    v = enc.values(t)
    encode = enc.encode
    first = 1 if t == schema.T_STATUS else 0  # t_us-like counter field, small ints only
    gc.collect()
    gc.disable()
    before = gc.mem_alloc()
    for i in range(n):
        if t != schema.T_HELLO:
            v[first] = i
        encode(t, i, count, tail_len)
    after = gc.mem_alloc()
    gc.enable()
    return after - before

for t, seq, values, items, tail in MESSAGES:
    encode_many(t, len(items), len(tail), 10)  # warm-up: first calls may intern or grow caches
    print(t, encode_many(t, len(items), len(tail), 1000))

frame_buf = bytearray(schema.MAX_FRAME)
def decode_many(dec, frame, n):
    feed = dec.feed
    gc.collect()
    gc.disable()
    before = gc.mem_alloc()
    for i in range(n):
        feed(frame)
    after = gc.mem_alloc()
    gc.enable()
    return after - before

got = [0]
def on_cmd(t, seq, vals):
    got[0] += 1
dec = FrameDecoder(on_cmd)
for t, seq, values, items, tail in COMMANDS:
    v = enc.values(t)
    for i in range(len(values)):
        v[i] = values[i]
    frame = bytes(enc.encode(t, seq))
    decode_many(dec, frame, 10)
    print(t, decode_many(dec, frame, 1000))
print("decoded", got[0])
"""


@pytest.mark.micropython
def test_1000_encodes_in_micropython_allocate_nothing():
    """Device-side encode path (every device->host type) and the command decode path."""
    rng = random.Random(13)
    # Values the firmware produces: ticks_us and counters stay small ints (below 2**30) on 32-bit ports.
    telemetry = []
    for t in DEVICE_TYPES:
        m = random_message(rng, t)
        m.values[:] = [v % (1 << 29) if isinstance(v, int) and v > 0 else v for v in m.values]
        telemetry.append(m)
    # Commands with small-int values; a u32 PING token >= 2**30 would need a long int on the board.
    commands = [random_message(rng, t) for t in (schema.T_CMD_WHEELS, schema.T_CMD_PWM, schema.T_STOP,
                                                 schema.T_SET_PARAM, schema.T_PING, schema.T_REQUEST_HELLO)]
    for m in commands:
        m.values[:] = [v % (1 << 29) if v > 0 else max(v, -(1 << 29)) for v in m.values]
    code = f"MESSAGES = {_literal(telemetry)}\nCOMMANDS = {_literal(commands)}\n" + ALLOC_IN_MP
    lines = run_micropython(code).decode().splitlines()
    encoded = dict(tuple(map(int, line.split())) for line in lines[:len(telemetry)])
    decoded = dict(tuple(map(int, line.split())) for line in lines[len(telemetry):-1])
    assert set(encoded) == set(DEVICE_TYPES)
    assert {schema.BY_ID[t][1]: n for t, n in encoded.items() if n} == {}
    assert {schema.BY_ID[t][1]: n for t, n in decoded.items() if n} == {}
    assert lines[-1] == f"decoded {1010 * len(commands)}"


def _mpy_cross() -> list[str]:
    exe = Path(sys.executable).parent / "mpy-cross"
    if exe.exists():
        return [str(exe)]
    if shutil.which("mpy-cross"):
        return ["mpy-cross"]
    return [sys.executable, "-m", "mpy_cross"]


@pytest.mark.micropython
def test_mpy_cross_compiles_every_file_of_protocol_and_device(tmp_path):
    sources = sorted(p for d in ("protocol", "device") for p in (ROOT / d).rglob("*.py")
                     if "__pycache__" not in p.parts)
    assert any(p.parts[-2] == "assistloc_protocol" for p in sources)
    failures = {}
    for src in sources:
        out = tmp_path / (src.stem + ".mpy")
        proc = subprocess.run(_mpy_cross() + ["-o", str(out), str(src)], capture_output=True, timeout=60,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if proc.returncode != 0 or not out.exists() or out.read_bytes()[:1] != b"M":
            failures[str(src.relative_to(ROOT))] = proc.stderr.decode("utf-8", "replace")
    assert failures == {}
