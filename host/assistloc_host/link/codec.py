"""Host codec for the assistloc protocol: C COBS + binascii CRC-16, tables derived from the schema."""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field
from typing import Any

from cobs import cobs

from assistloc_protocol import schema


class ProtocolError(ValueError):
    """A message could not be encoded: names the message and the field at fault."""


@dataclass(slots=True)
class Message:
    """One decoded frame; ``fields`` hold SI values (scales applied), ``t_host`` the receive time.

    ``t_device`` is the unwrapped device time in seconds of a message with ``t_us``, set by the link.
    """

    name: str
    type_id: int
    seq: int
    fields: dict[str, Any]
    t_host: float | None = field(default=None, compare=False)
    t_device: float | None = field(default=None, compare=False)

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]


def _int_range(code: str) -> tuple[int, int]:
    bits = 8 * schema.field_size(code)
    if code in "bhi":
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


class _Spec:
    """Struct layout, names and scales of one message type."""

    def __init__(self, entry: tuple) -> None:
        self.type_id, self.name, self.direction, self.doc, fields, group, tail = entry
        self.names = tuple(f[0] for f in fields)
        self.codes = tuple(f[1] for f in fields)
        self.scales = tuple(f[2] for f in fields)
        self.header = struct.Struct("<" + "".join(self.codes))
        self.group = None
        self.tail = None
        if group is not None:
            gname, gmax, gfields = group
            self.group = (gname, gmax, tuple(f[0] for f in gfields), tuple(f[1] for f in gfields),
                          tuple(f[2] for f in gfields), struct.Struct("<" + "".join(f[1] for f in gfields)))
        if tail is not None:
            self.tail = (tail[0], tail[1])
        self.fixed = self.header.size + (1 if group is not None or tail is not None else 0)  # + count/length
        self.plain = all(s == 1 for s in self.scales) and all(c[-1] != "s" for c in self.codes)

    def to_si(self, raw: tuple, names: tuple, scales: tuple) -> dict[str, Any]:
        out = {}
        for n, s, v in zip(names, scales, raw):
            if s is None:
                v = v.rstrip(b"\x00").decode("utf-8", "replace")
            elif s != 1:
                v = v * s
            out[n] = v
        return out

    def to_wire(self, values: dict[str, Any], names: tuple, codes: tuple, scales: tuple, where: str) -> list:
        out = []
        for n, c, s in zip(names, codes, scales):
            if n not in values:
                raise ProtocolError(f"{where}: missing field {n!r}")
            v = values[n]
            if s is None:
                b = v.encode("utf-8") if isinstance(v, str) else bytes(v)
                if len(b) > schema.field_size(c):
                    raise ProtocolError(f"{where}: field {n!r} longer than {schema.field_size(c)} bytes")
                out.append(b)
                continue
            try:
                w = int(round(v / s)) if s != 1 else int(v)
            except (TypeError, ValueError, OverflowError):
                raise ProtocolError(f"{where}: field {n!r} is not a finite number: {v!r}") from None
            lo, hi = _int_range(c)
            if not lo <= w <= hi:
                raise ProtocolError(f"{where}: field {n!r}={v!r} out of range [{lo * s}, {hi * s}]")
            out.append(w)
        return out


SPECS: dict[int, _Spec] = {e[0]: _Spec(e) for e in schema.MESSAGES}
SPECS_BY_NAME: dict[str, _Spec] = {s.name: s for s in SPECS.values()}
_MAX_ENCODED = schema.MAX_FRAME - 2


def spec(msg_type: int | str) -> _Spec:
    try:
        return SPECS_BY_NAME[msg_type] if isinstance(msg_type, str) else SPECS[msg_type]
    except KeyError:
        raise ProtocolError(f"unknown message type {msg_type!r}") from None


def encode_payload(msg_type: int | str, seq: int, fields: dict[str, Any]) -> bytes:
    """type | seq | body | CRC, before COBS."""
    sp = spec(msg_type)
    body = sp.header.pack(*sp.to_wire(fields, sp.names, sp.codes, sp.scales, sp.name))
    if sp.group is not None:
        gname, gmax, gnames, gcodes, gscales, gstruct = sp.group
        items = fields.get(gname, ())
        if len(items) > gmax:
            raise ProtocolError(f"{sp.name}: {len(items)} {gname}, at most {gmax}")
        parts = [body, bytes((len(items),))]
        for k, item in enumerate(items):
            item = item if isinstance(item, dict) else dict(zip(gnames, item))
            parts.append(gstruct.pack(*sp.to_wire(item, gnames, gcodes, gscales, f"{sp.name}.{gname}[{k}]")))
        body = b"".join(parts)
    if sp.tail is not None:
        tname, tmax = sp.tail
        text = fields.get(tname, b"")
        text = (text.encode("utf-8") if isinstance(text, str) else bytes(text))[:tmax]
        body += bytes((len(text),)) + text
    payload = bytes((sp.type_id, seq & 0xFF)) + body
    return payload + binascii.crc_hqx(payload, 0xFFFF).to_bytes(2, "big")


def encode(msg_type: int | str, seq: int, **fields: Any) -> bytes:
    """A complete frame (0x00, COBS, 0x00) for one message given in SI units."""
    return b"\x00" + cobs.encode(encode_payload(msg_type, seq, fields)) + b"\x00"


def decode_payload(payload: bytes) -> Message | str:
    """A Message, or the name of the rejection counter it falls under."""
    if len(payload) < schema.FRAME_OVERHEAD:
        return "bad_length"
    if binascii.crc_hqx(payload[:-2], 0xFFFF) != int.from_bytes(payload[-2:], "big"):
        return "crc_errors"
    sp = SPECS.get(payload[0])
    if sp is None:
        return "unknown_type"
    body_len = len(payload) - schema.FRAME_OVERHEAD
    hsize = sp.header.size
    if sp.group is not None:
        if body_len < sp.fixed:
            return "bad_length"
        gname, gmax, gnames, _, gscales, gstruct = sp.group
        count = payload[2 + hsize]
        if count > gmax or body_len != sp.fixed + count * gstruct.size:
            return "bad_length"
    elif sp.tail is not None:
        if body_len < sp.fixed:
            return "bad_length"
        text_len = payload[2 + hsize]
        if text_len > sp.tail[1] or body_len != sp.fixed + text_len:
            return "bad_length"
    elif body_len != sp.fixed:
        return "bad_length"
    raw = sp.header.unpack_from(payload, 2)
    fields = dict(zip(sp.names, raw)) if sp.plain else sp.to_si(raw, sp.names, sp.scales)
    if sp.group is not None:
        start = 3 + hsize
        fields[gname] = [sp.to_si(gstruct.unpack_from(payload, start + k * gstruct.size), gnames, gscales)
                         for k in range(count)]
    elif sp.tail is not None:
        fields[sp.tail[0]] = payload[3 + hsize:-2].decode("utf-8", "replace")
    return Message(sp.name, sp.type_id, payload[1], fields)


class StreamDecoder:
    """Feed any bytes, get whole messages; resynchronises on 0x00 and counts every rejection."""

    COUNTERS = ("cobs_errors", "crc_errors", "oversize", "unknown_type", "bad_length")

    def __init__(self) -> None:
        self._buf = b""
        self._skipping = False  # inside an oversize run: drop bytes up to the next delimiter
        self.ok = 0
        self.counts = dict.fromkeys(self.COUNTERS, 0)

    @property
    def rejected(self) -> int:
        return sum(self.counts.values())

    def feed(self, data: bytes, t_host: float | None = None) -> list[Message]:
        chunks = (self._buf + data).split(b"\x00") if self._buf else data.split(b"\x00")
        tail = chunks.pop()
        out = []
        counts = self.counts
        for chunk in chunks:
            if self._skipping:
                self._skipping = False
                counts["oversize"] += 1
                continue
            if not chunk:
                continue
            if len(chunk) > _MAX_ENCODED:
                counts["oversize"] += 1
                continue
            try:
                payload = cobs.decode(chunk)
            except cobs.DecodeError:
                counts["cobs_errors"] += 1
                continue
            m = decode_payload(payload)
            if isinstance(m, str):
                counts[m] += 1
                continue
            m.t_host = t_host
            out.append(m)
        if len(tail) > _MAX_ENCODED:
            self._skipping = True
            tail = b""
        self._buf = tail
        self.ok += len(out)
        return out
