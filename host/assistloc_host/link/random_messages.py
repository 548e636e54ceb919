"""Random in-range messages of every schema type, as wire integers and as SI fields (tests and bench)."""

from __future__ import annotations

import random
from typing import Any, NamedTuple

from assistloc_protocol import schema

_TO_TEXT = bytes(0x20 + b % 95 for b in range(256))  # any byte -> printable ASCII (one UTF-8 byte each)


class WireMessage(NamedTuple):
    """A message as the firmware holds it: integers (and bytes) per field, group items, text tail."""

    type_id: int
    seq: int
    values: list
    items: list[list[int]]
    tail: bytes


def int_range(code: str) -> tuple[int, int]:
    """Inclusive range of a struct integer code."""
    bits = 8 * schema.field_size(code)
    if code in "bhi":
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


def _text(rng: random.Random, max_len: int) -> bytes:
    return rng.randbytes(rng.randint(0, max_len)).translate(_TO_TEXT)


def _value(rng: random.Random, code: str) -> int | bytes:
    if code[-1] == "s":
        return _text(rng, schema.field_size(code))
    lo, hi = int_range(code)
    # One draw in five is an edge value: that is where sign and width mistakes show.
    return rng.choice((lo, hi, 0)) if rng.random() < 0.2 else rng.randint(lo, hi)


def random_message(rng: random.Random, type_id: int | None = None) -> WireMessage:
    entry = schema.BY_ID[type_id] if type_id is not None else rng.choice(schema.MESSAGES)
    values = [_value(rng, f[1]) for f in entry[4]]
    items = []
    if entry[5] is not None:
        items = [[_value(rng, f[1]) for f in entry[5][2]] for _ in range(rng.randint(0, entry[5][1]))]
    tail = b""
    if entry[6] is not None:
        tail = _text(rng, entry[6][1])
    return WireMessage(entry[0], rng.randrange(256), values, items, tail)


def _si(fields: tuple, values: list) -> dict[str, Any]:
    out = {}
    for f, w in zip(fields, values):
        scale = f[2]
        out[f[0]] = w.decode("ascii") if scale is None else (w if scale == 1 else w * scale)
    return out


def si_fields(msg: WireMessage) -> dict[str, Any]:
    """The keyword fields codec.encode takes for this message (scales applied)."""
    entry = schema.BY_ID[msg.type_id]
    out = _si(entry[4], msg.values)
    if entry[5] is not None:
        out[entry[5][0]] = [_si(entry[5][2], item) for item in msg.items]
    if entry[6] is not None:
        out[entry[6][0]] = msg.tail.decode("ascii")
    return out


def load_encoder(encoder: Any, msg: WireMessage) -> tuple[int, int]:
    """Copy a message into a frames.FrameEncoder's buffers; returns (count, tail_len) for encode()."""
    encoder.values(msg.type_id)[:] = msg.values
    slots = encoder.items(msg.type_id)
    for slot, item in zip(slots or (), msg.items):
        slot[:] = item
    tail_len = encoder.set_tail(msg.type_id, msg.tail) if msg.tail else 0
    return len(msg.items), tail_len
