"""RPLidar A1 serial protocol: requests, response descriptors, and a streaming byte parser (no I/O).

Requests are `A5 cmd` or `A5 cmd size payload checksum` (checksum = XOR of all previous bytes). Every answer starts
with a 7-byte descriptor `A5 5A len(30 bits) mode(2 bits) type`; single answers follow once, scan answers repeat.
Scan node (5 bytes): quality<<2 | !S<<1 | S, angle_q6 low 7 bits<<1 | 1 (check bit), angle_q6 high byte,
distance_q2 LE. Legacy express capsule (84 bytes): sync nibbles 0xA / 0x5 carrying an XOR checksum of bytes 2..83,
start angle q6 with the new-scan flag in bit 15, then 16 cabins of two distances and their angle offsets.
Angles on the wire are clockwise degrees; `laser_angle_rad` turns them into REP-103 counter-clockwise radians.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

SYNC1, SYNC2 = 0xA5, 0x5A
CMD_STOP, CMD_RESET, CMD_SCAN, CMD_FORCE_SCAN = 0x25, 0x40, 0x20, 0x21
CMD_EXPRESS_SCAN, CMD_GET_INFO, CMD_GET_HEALTH = 0x82, 0x50, 0x52
TYPE_SCAN, TYPE_EXPRESS, TYPE_INFO, TYPE_HEALTH = 0x81, 0x82, 0x04, 0x06
DESCRIPTOR_LEN = 7
NODE_LEN = 5
CAPSULE_LEN = 84
INFO_LEN = 20
HEALTH_LEN = 3
HEALTH_NAMES = {0: "good", 1: "warning", 2: "error"}
_FULL_TURN_Q6 = 360 * 64
_MAX_NODE_STEP_DEG = 10.0  # consecutive nodes are 0.25..1 degree apart; allow a few missing ones


def wire_angle_deg(angle_rad):
    """Laser-frame CCW angle (rad) -> clockwise wire angle in degrees, [0, 360)."""
    return np.mod(-np.degrees(angle_rad), 360.0)


def laser_angle_rad(wire_deg):
    """Clockwise wire angle (degrees) -> laser-frame CCW angle (rad), (-pi, pi]."""
    a = -np.radians(wire_deg)
    return np.arctan2(np.sin(a), np.cos(a))


def request(cmd: int, payload: bytes = b"") -> bytes:
    """Encode a request; with a payload it carries size and XOR checksum."""
    if not payload:
        return bytes([SYNC1, cmd])
    body = bytes([SYNC1, cmd, len(payload)]) + payload
    chk = 0
    for b in body:
        chk ^= b
    return body + bytes([chk])


def express_scan_request(working_mode: int = 0) -> bytes:
    """Legacy EXPRESS_SCAN: payload working_mode u8 + 4 reserved bytes."""
    return request(CMD_EXPRESS_SCAN, struct.pack("<BI", working_mode, 0))


def descriptor(length: int, mode: int, rtype: int) -> bytes:
    """Response descriptor bytes (used by tests and emulators)."""
    return bytes([SYNC1, SYNC2]) + struct.pack("<I", (length & 0x3FFFFFFF) | (mode << 30)) + bytes([rtype])


@dataclass(frozen=True)
class Descriptor:
    length: int
    mode: int  # 0 single, 1 multiple
    rtype: int


@dataclass(frozen=True)
class DeviceInfo:
    model: int
    firmware: tuple[int, int]  # (major, minor)
    hardware: int
    serial: str  # hex


@dataclass(frozen=True)
class Health:
    status: int  # 0 good, 1 warning, 2 error
    error_code: int

    @property
    def name(self) -> str:
        return HEALTH_NAMES.get(self.status, f"unknown({self.status})")


@dataclass(frozen=True)
class Node:
    """One measurement as on the wire: clockwise degrees, millimetres (0 = no return)."""

    start: bool
    quality: int
    angle_deg: float
    distance_mm: float


def encode_node(start: bool, quality: int, angle_deg: float, distance_mm: float) -> bytes:
    """Scan node bytes (for tests and emulators)."""
    q6 = int(round(angle_deg * 64.0)) % _FULL_TURN_Q6
    d = min(int(round(distance_mm * 4.0)), 0xFFFF)
    return bytes([((quality & 0x3F) << 2) | (0 if start else 2) | (1 if start else 0),
                  ((q6 & 0x7F) << 1) | 1, (q6 >> 7) & 0xFF, d & 0xFF, d >> 8])


def decode_node(b: bytes | memoryview) -> Node | None:
    """A 5-byte scan node, or None if its check bits are inconsistent."""
    s = b[0] & 0x01
    if ((b[0] >> 1) & 0x01) == s or not (b[1] & 0x01):
        return None
    q6 = (b[1] >> 1) | (b[2] << 7)
    if q6 >= _FULL_TURN_Q6:
        return None
    return Node(bool(s), b[0] >> 2, q6 / 64.0, (b[3] | (b[4] << 8)) / 4.0)


def encode_capsule(start_angle_deg: float, distances_mm, offsets_q3=None, new_scan: bool = False) -> bytes:
    """Legacy express capsule of 32 distances (for tests and emulators); offsets are signed 6-bit q3 degrees."""
    offsets_q3 = [0] * 32 if offsets_q3 is None else list(offsets_q3)
    q6 = int(round(start_angle_deg * 64.0)) % _FULL_TURN_Q6
    body = bytearray(struct.pack("<H", q6 | (0x8000 if new_scan else 0)))
    for c in range(16):
        d1, d2 = (int(distances_mm[2 * c + k]) & 0x3FFF for k in (0, 1))
        o1, o2 = (offsets_q3[2 * c + k] & 0x3F for k in (0, 1))
        body += struct.pack("<HHB", (d1 << 2) | (o1 >> 4), (d2 << 2) | (o2 >> 4), (o1 & 0xF) | ((o2 & 0xF) << 4))
    chk = 0
    for b in body:
        chk ^= b
    return bytes([0xA0 | (chk & 0xF), 0x50 | (chk >> 4)]) + bytes(body)


@dataclass(frozen=True)
class Capsule:
    start_angle_deg: float
    new_scan: bool
    distances_mm: tuple[float, ...]  # 32
    offsets_deg: tuple[float, ...]  # 32, subtracted from the interpolated angle


def decode_capsule(b: bytes | memoryview) -> Capsule | None:
    """An 84-byte express capsule, or None if sync nibbles or checksum are wrong."""
    if (b[0] >> 4) != 0xA or (b[1] >> 4) != 0x5:
        return None
    chk = 0
    for x in bytes(b[2:CAPSULE_LEN]):
        chk ^= x
    if chk != ((b[0] & 0xF) | ((b[1] & 0xF) << 4)):
        return None
    sa = b[2] | (b[3] << 8)
    dist, offs = [], []
    for c in range(16):
        d1, d2, o = struct.unpack_from("<HHB", bytes(b), 4 + 5 * c)
        for d, raw in ((d1, ((d1 & 0x3) << 4) | (o & 0xF)), (d2, ((d2 & 0x3) << 4) | (o >> 4))):
            dist.append(float(d >> 2))
            offs.append((raw - 64 if raw & 0x20 else raw) / 8.0)
    return Capsule((sa & 0x7FFF) / 64.0, bool(sa & 0x8000), tuple(dist), tuple(offs))


def capsule_nodes(cur: Capsule, nxt: Capsule) -> list[Node]:
    """The 32 measurements of `cur`: angles interpolate from its start angle to the next capsule's."""
    span = (nxt.start_angle_deg - cur.start_angle_deg) % 360.0
    out = []
    for i in range(32):
        angle = (cur.start_angle_deg + span * i / 32.0 - cur.offsets_deg[i]) % 360.0
        out.append(Node(False, 0 if cur.distances_mm[i] == 0 else 47, angle, cur.distances_mm[i]))
    return out


class ProtocolParser:
    """Turns a byte stream into descriptors, info/health answers and measurement nodes; never raises on bad bytes.

    Call `expect(rtype)` after sending a request; `feed(data)` returns the decoded items. Bytes that cannot start a
    descriptor, node or capsule are skipped one at a time and counted in `bad_bytes` (resynchronisation); a
    trailing partial node is kept for the next feed.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._expect: int | None = None
        self._mode: int | None = None  # rtype whose payloads are streaming
        self._prev_capsule: Capsule | None = None
        self._last_angle: float | None = None
        self._rejects = 0
        self.bad_bytes = 0
        self.bad_nodes = 0
        self.bad_capsules = 0

    def expect(self, rtype: int | None) -> None:
        """The next descriptor should be of this type (None: expect nothing, e.g. after STOP)."""
        self._expect = rtype
        self._mode = None
        self._prev_capsule = None
        self._last_angle = None

    def reset(self) -> None:
        self._buf.clear()
        self.expect(None)

    def feed(self, data: bytes) -> list[object]:
        self._buf += data
        out: list[object] = []
        buf = self._buf
        pos = 0
        while True:
            if self._mode is None:
                if self._expect is None:
                    self.bad_bytes += len(buf) - pos  # nothing asked for: stray bytes
                    pos = len(buf)
                    break
                if len(buf) - pos < DESCRIPTOR_LEN:
                    break
                if buf[pos] != SYNC1 or buf[pos + 1] != SYNC2 or buf[pos + 6] != self._expect:
                    pos += 1
                    self.bad_bytes += 1
                    continue
                size_mode = struct.unpack_from("<I", buf, pos + 2)[0]
                d = Descriptor(size_mode & 0x3FFFFFFF, size_mode >> 30, buf[pos + 6])
                pos += DESCRIPTOR_LEN
                out.append(d)
                self._mode = d.rtype
                continue
            if self._mode == TYPE_INFO or self._mode == TYPE_HEALTH:
                need = INFO_LEN if self._mode == TYPE_INFO else HEALTH_LEN
                if len(buf) - pos < need:
                    break
                out.append(_decode_single(self._mode, bytes(buf[pos:pos + need])))
                pos += need
                self._mode = None
                self._expect = None
                continue
            if self._mode == TYPE_SCAN:
                # Random bytes pass a node's check bits one time in four. A candidate is taken when it continues
                # the angle of the last node taken, or when the 5 bytes after it decode as its successor.
                avail = len(buf) - pos
                if avail < NODE_LEN:
                    break
                node = decode_node(bytes(buf[pos:pos + NODE_LEN]))
                if node is None:
                    pos += 1
                    self.bad_bytes += 1
                    continue
                continuous = (self._last_angle is not None and self._rejects == 0
                              and (node.angle_deg - self._last_angle) % 360.0 <= _MAX_NODE_STEP_DEG)
                chained = None
                if not continuous and avail >= 2 * NODE_LEN:  # the successor decides only a discontinuity
                    nxt = decode_node(bytes(buf[pos + NODE_LEN:pos + 2 * NODE_LEN]))
                    chained = nxt is not None and (nxt.angle_deg - node.angle_deg) % 360.0 <= _MAX_NODE_STEP_DEG
                if chained is None and not continuous:
                    break  # wait for the next node to decide
                if (continuous or chained) and self._plausible(node):
                    out.append(node)
                    pos += NODE_LEN
                else:
                    pos += 1
                    self.bad_bytes += 1
                continue
            if self._mode == TYPE_EXPRESS:
                if len(buf) - pos < CAPSULE_LEN:
                    break
                cap = decode_capsule(bytes(buf[pos:pos + CAPSULE_LEN]))
                if cap is None:
                    pos += 1
                    self.bad_bytes += 1
                    continue
                pos += CAPSULE_LEN
                if self._prev_capsule is not None and not cap.new_scan:
                    for node in capsule_nodes(self._prev_capsule, cap):
                        # Express nodes carry no start flag: a revolution starts where the angle wraps past 0.
                        if self._last_angle is not None and node.angle_deg < self._last_angle - 180.0:
                            node = Node(True, node.quality, node.angle_deg, node.distance_mm)
                        self._last_angle = node.angle_deg
                        out.append(node)
                self._prev_capsule = cap
                continue
            # A type this parser does not decode (e.g. 0x84, ultra capsules): drop what came and wait for more.
            # Without the break this loop never ended once such a descriptor had been taken.
            self.bad_bytes += len(buf) - pos
            pos = len(buf)
            break
        del buf[:pos]
        return out

    def _plausible(self, node: Node) -> bool:
        """A candidate far from the last accepted angle is misaligned garbage; after 16 rejects in a row the last
        angle is the suspect one, and the stream is trusted again."""
        if self._last_angle is not None and self._rejects < 16:
            if (node.angle_deg - self._last_angle) % 360.0 > 2 * _MAX_NODE_STEP_DEG:
                self._rejects += 1
                self.bad_nodes += 1
                return False
        self._rejects = 0
        self._last_angle = node.angle_deg
        return True


def _decode_single(rtype: int, b: bytes) -> DeviceInfo | Health:
    if rtype == TYPE_INFO:
        return DeviceInfo(b[0], (b[2], b[1]), b[3], b[4:20].hex().upper())
    return Health(b[0], b[1] | (b[2] << 8))
