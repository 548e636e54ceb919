"""Allocation-free frame encoder and streaming decoder derived from the schema table.

Runs on MicroPython and CPython. After construction neither allocates for integer fields: values live in
pre-allocated lists, struct.pack_into writes one field at a time, integers are read back with shifts, and
the encoder hands out pre-built memoryviews of its output buffer.
"""

import struct

from assistloc_protocol import schema
from assistloc_protocol.cobs import decode_into, encode_into
from assistloc_protocol.crc16 import crc16


def _signed(code):
    return code in ("b", "h", "i")


def _layout(fields, base):
    """Per-field (pack format, offset, size, signed) of a field list starting at byte offset base."""
    fmts = []
    offs = []
    sizes = []
    signs = []
    off = base
    for f in fields:
        code = f[1]
        size = schema.field_size(code)
        fmts.append("<" + code)
        offs.append(off)
        sizes.append(size)
        signs.append(_signed(code))
        off += size
    return fmts, offs, sizes, signs, off - base


class _Type:
    """Byte layout of one message type (offsets are into the payload, after type and seq)."""

    def __init__(self, entry):
        self.id = entry[0]
        self.fmts, self.offs, self.sizes, self.signs, self.header = _layout(entry[4], 2)
        self.values = [0] * len(entry[4])
        self.is_bytes = [f[1][-1] == "s" for f in entry[4]]
        for i in range(len(self.values)):
            if self.is_bytes[i]:
                self.values[i] = b""
        self.group_max = 0
        self.item_size = 0
        self.items = None
        fixed = self.header
        if entry[5] is not None:
            self.group_max = entry[5][1]
            self.ifmts, ioffs, self.isizes, self.isigns, self.item_size = _layout(entry[5][2], 0)
            self.ioffs = ioffs
            self.items = [[0] * len(entry[5][2]) for _ in range(self.group_max)]
            fixed += 1
        self.tail_max = entry[6][1] if entry[6] is not None else 0
        self.tail = bytearray(self.tail_max)
        if self.tail_max:
            fixed += 1
        self.fixed = fixed  # body bytes before any items or text: fields and the count/length byte
        # A text tail is a group of 1-byte items: one length rule, body == fixed + count * unit.
        self.count_max = self.group_max or self.tail_max
        self.unit = self.item_size or 1


def _tables():
    """One _Type per message; each encoder and decoder owns its own, so several boards in one process
    (the emulator, tests) never share field buffers."""
    types = {}
    for e in schema.MESSAGES:
        types[e[0]] = _Type(e)
    return types


def _read_int(buf, off, size, signed):
    """Little-endian integer; the sign is applied to the top byte so no intermediate leaves small-int range."""
    if size == 1:
        v = buf[off]
        return v - 256 if signed and v >= 128 else v
    if size == 2:
        v = buf[off] | (buf[off + 1] << 8)
        return v - 65536 if signed and v >= 32768 else v
    hi = buf[off + 3]
    if signed and hi >= 128:
        hi -= 256
    return (buf[off] | (buf[off + 1] << 8) | (buf[off + 2] << 16)) + (hi << 24)


class FrameEncoder:
    """Fill ``values(type)`` (and ``items(type)`` for groups), then ``encode`` returns the framed bytes."""

    def __init__(self):
        self._types = _tables()
        self._payload = bytearray(schema.MAX_PAYLOAD)
        self._frame = bytearray(schema.MAX_FRAME)
        mv = memoryview(self._frame)
        self._views = [mv[:i] for i in range(schema.MAX_FRAME + 1)]
        self.pack_into = struct.pack_into

    def values(self, type_id):
        """The pre-allocated field list of a type, in schema order."""
        return self._types[type_id].values

    def items(self, type_id):
        """The pre-allocated item lists of a type's repeated group."""
        return self._types[type_id].items

    def set_tail(self, type_id, data, n=-1):
        """Copy text bytes into the type's tail buffer (truncated to its maximum); return the length kept."""
        ty = self._types[type_id]
        if n < 0:
            n = len(data)
        if n > ty.tail_max:
            n = ty.tail_max
        t = ty.tail
        for i in range(n):
            t[i] = data[i]
        return n

    def encode(self, type_id, seq, count=0, tail_len=0):
        """Frame the current values of type_id; return a memoryview of exactly the frame's bytes."""
        ty = self._types[type_id]
        p = self._payload
        p[0] = type_id
        p[1] = seq & 0xFF
        pack = self.pack_into
        vals = ty.values
        fmts = ty.fmts
        offs = ty.offs
        for i in range(len(vals)):
            pack(fmts[i], p, offs[i], vals[i])
        end = 2 + ty.header
        if ty.items is not None:
            if count > ty.group_max:
                count = ty.group_max
            p[end] = count
            end += 1
            ifmts = ty.ifmts
            ioffs = ty.ioffs
            for k in range(count):
                item = ty.items[k]
                for i in range(len(item)):
                    pack(ifmts[i], p, end + ioffs[i], item[i])
                end += ty.item_size
        if ty.tail_max:
            if tail_len > ty.tail_max:
                tail_len = ty.tail_max
            p[end] = tail_len
            end += 1
            t = ty.tail
            for i in range(tail_len):
                p[end] = t[i]
                end += 1
        crc = crc16(p, 0, end)
        p[end] = crc >> 8
        p[end + 1] = crc & 0xFF
        f = self._frame
        f[0] = 0
        n = encode_into(p, end + 2, f, 1)
        f[n] = 0
        return self._views[n + 1]


class FrameDecoder:
    """Streaming decoder: feed any bytes; each valid frame calls ``handler(type_id, seq, values)``.

    Never raises on bad input; rejections are counted per kind. For a group type the items are in
    ``items(type_id)`` and their number in ``count``; a tail's bytes are in ``tail(type_id)[:tail_len]``.
    """

    def __init__(self, handler):
        self.handler = handler
        self._types = _tables()
        self._raw = bytearray(schema.MAX_FRAME - 2)  # the COBS bytes between the delimiters
        self._payload = bytearray(schema.MAX_FRAME)
        self._n = 0
        self._overflow = False
        self.count = 0
        self.tail_len = 0
        self.ok = 0
        self.cobs_errors = 0
        self.crc_errors = 0
        self.oversize = 0
        self.unknown_type = 0
        self.bad_length = 0

    def rejected(self):
        return self.cobs_errors + self.crc_errors + self.oversize + self.unknown_type + self.bad_length

    def items(self, type_id):
        return self._types[type_id].items

    def tail(self, type_id):
        return self._types[type_id].tail

    def feed(self, data, n=-1):
        """Consume data[:n] (n=-1: all of it)."""
        if n < 0:
            n = len(data)
        raw = self._raw
        cap = len(raw)
        for i in range(n):
            b = data[i]
            if b == 0:
                if self._overflow:
                    self.oversize += 1
                    self._overflow = False
                elif self._n:
                    self._frame(self._n)
                self._n = 0
            elif self._overflow:
                pass
            elif self._n < cap:
                raw[self._n] = b
                self._n += 1
            else:
                self._overflow = True
                self._n = 0

    def _frame(self, n):
        p = self._payload
        m = decode_into(self._raw, 0, n, p)
        if m < 0:
            self.cobs_errors += 1
            return
        if m < schema.FRAME_OVERHEAD:
            self.bad_length += 1
            return
        if crc16(p, 0, m - 2) != (p[m - 2] << 8) | p[m - 1]:
            self.crc_errors += 1
            return
        ty = self._types.get(p[0])
        if ty is None:
            self.unknown_type += 1
            return
        body = m - schema.FRAME_OVERHEAD
        if body < ty.fixed:
            self.bad_length += 1
            return
        if ty.count_max:
            count = p[2 + ty.header]
            if count > ty.count_max or body != ty.fixed + count * ty.unit:
                self.bad_length += 1
                return
        elif body != ty.fixed:
            self.bad_length += 1
            return
        vals = ty.values
        offs = ty.offs
        sizes = ty.sizes
        signs = ty.signs
        for i in range(len(vals)):
            if ty.is_bytes[i]:
                vals[i] = bytes(p[offs[i]:offs[i] + sizes[i]])
            else:
                vals[i] = _read_int(p, offs[i], sizes[i], signs[i])
        self.count = 0
        self.tail_len = 0
        if ty.items is not None:
            self.count = count
            pos = 3 + ty.header
            for k in range(count):
                item = ty.items[k]
                for i in range(len(item)):
                    item[i] = _read_int(p, pos + ty.ioffs[i], ty.isizes[i], ty.isigns[i])
                pos += ty.item_size
        elif ty.tail_max:
            self.tail_len = count
            t = ty.tail
            pos = 3 + ty.header
            for i in range(count):
                t[i] = p[pos + i]
        self.ok += 1
        self.handler(p[0], p[1], vals)
