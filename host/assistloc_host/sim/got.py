"""GamesOnTrack ultrasonic positioning: range error model and receiver UART frames (FACTS 2).

The GoT server pings one beacon ("master") per polling cycle, 80 ms apart, round robin; the receiver on the robot
measures the time of flight and emits one type-1 "distances" frame per cycle. Errors modelled here: Gaussian
range noise, dropouts, a range gate (beacons out of hearing range are not reported), per-beacon interference zones
(range scaled and/or biased inside an area, e.g. the thesis' x1.1 faulty beacon), non-line-of-sight detours over
tall obstacles, and occasional multipath jumps (a longer reflected path wins).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.sim.zones import Area

STX, ETX, DLE = 0x02, 0x03, 0x10
MSG_DISTANCES = 1


@dataclass(frozen=True)
class InterferenceZone:
    """Inside the area the beacon's range reads d * scale + bias."""

    area: Area
    scale: float = 1.0
    bias: float = 0.0


@dataclass(frozen=True)
class Beacon:
    id: int  # 24-bit transmitter id
    x: float
    y: float
    z: float
    zones: tuple[InterferenceZone, ...] = ()


@dataclass(frozen=True)
class TallObstacles:
    """Footprint edges (n, 4: x0 y0 x1 y1) of obstacles ultrasound cannot pass, with each edge's height (n,)."""

    edges: np.ndarray
    heights: np.ndarray


@dataclass
class GotParams:
    sigma: float = 0.03  # m, range noise std
    dropout: float = 0.02  # probability a ping is not heard
    poll_interval: float = 0.08  # s between pings (one beacon per cycle)
    range_gate: tuple[float, float] = (0.5, 12.0)  # m, pings from outside are not reported
    multipath_rate: float = 0.0  # probability of a reflected-path jump per ping
    multipath_jump: tuple[float, float] = (0.3, 1.0)  # m, uniform extra path of a jump
    speed_of_sound: float = 343.0  # m/s, what the receiver's time is converted with (FACTS 2)
    latency: float = 0.002  # s from arrival to the frame on the UART
    level: int = 80  # transducer level reported, 0..100
    quiet_time: int | None = 10  # None: the older 17-byte variant without quiet_time


@dataclass(frozen=True)
class Ping:
    """Ground truth of one ping: time, beacon, true receiver position, true and reported range (nan if lost)."""

    t: float
    beacon_id: int
    x: float
    y: float
    z: float
    true_range: float
    range: float


def fletcher16(data: bytes) -> tuple[int, int]:
    """Fletcher-16 over the unescaped layer-3 bytes: (sum1, sum2), both mod 255."""
    s1 = s2 = 0
    for b in data:
        s1 = (s1 + b) % 255
        s2 = (s2 + s1) % 255
    return s1, s2


def _escape(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        if b in (STX, ETX, DLE):
            out += bytes((DLE, b + 0x20))
        else:
            out.append(b)
    return bytes(out)


def encode_distances(receiver_id: int, level: int, quiet_time: int | None,
                     masters: list[tuple[int, int, int]]) -> bytes:
    """One receiver UART frame: STX LEN <layer-3> CKS_LO CKS_HI ETX, escaped; masters are (rssi, tx_id, time_us)."""
    body = bytearray((MSG_DISTANCES,))
    body += receiver_id.to_bytes(3, "little")
    body.append(level)
    if quiet_time is not None:
        body.append(quiet_time)
    body.append(len(masters))
    for rssi, tx_id, time_us in masters:
        body.append(rssi)
        body += tx_id.to_bytes(3, "little")
        body += time_us.to_bytes(2, "little")
    s1, s2 = fletcher16(body)
    return bytes((STX,)) + _escape(bytes((len(body),)) + bytes(body) + bytes((s1, s2))) + bytes((ETX,))


def nlos_detour(obstacles: TallObstacles, r: np.ndarray, b: np.ndarray) -> float:
    """Extra path (m) when the straight receiver->beacon line passes below an obstacle's top: the sound diffracts
    over the top edge at the crossing that needs the longest detour."""
    e = obstacles.edges
    if not len(e):
        return 0.0
    dx, dy = b[0] - r[0], b[1] - r[1]
    ex, ey = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
    wx, wy = e[:, 0] - r[0], e[:, 1] - r[1]
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wx * ey - wy * ex) / den
        u = (wx * dy - wy * dx) / den
    hit = (np.abs(den) > 1e-12) & (s > 0.0) & (s < 1.0) & (u >= 0.0) & (u <= 1.0)
    hit &= r[2] + (b[2] - r[2]) * s < obstacles.heights
    if not hit.any():
        return 0.0
    s, h = s[hit], obstacles.heights[hit]
    tops = np.stack([r[0] + dx * s, r[1] + dy * s, h], axis=1)
    detours = np.linalg.norm(tops - r, axis=1) + np.linalg.norm(b - tops, axis=1) - float(np.linalg.norm(b - r))
    return float(detours.max())


class GotReceiver:
    """Produces the receiver's UART bytes over time for a receiver whose true position the caller supplies."""

    def __init__(self, p: GotParams, beacons: tuple[Beacon, ...], receiver_id: int, rng: np.random.Generator,
                 obstacles: TallObstacles | None = None, first_poll: float = 0.0) -> None:
        if not beacons:
            raise ValueError("a GoT receiver needs at least one beacon")
        self.p = p
        self.beacons = beacons
        self.receiver_id = receiver_id
        self.rng = rng
        self.obstacles = obstacles
        self.next_poll = first_poll
        self._cycle = 0
        self._pending: list[tuple[float, bytes]] = []
        self.pings: list[Ping] = []  # ground truth, drained by the caller

    def poll_due(self, t: float) -> bool:
        return self.next_poll <= t

    def ping(self, rx: float, ry: float, rz: float) -> None:
        """Run the ping cycle scheduled at next_poll with the receiver at (rx, ry, rz)."""
        p = self.p
        t = self.next_poll
        beacon = self.beacons[self._cycle % len(self.beacons)]
        self._cycle += 1
        self.next_poll = t + p.poll_interval
        r = np.array([rx, ry, rz])
        bpos = np.array([beacon.x, beacon.y, beacon.z])
        true_d = float(np.linalg.norm(bpos - r))
        d = true_d + (nlos_detour(self.obstacles, r, bpos) if self.obstacles is not None else 0.0)
        for zone in beacon.zones:
            if zone.area.contains(rx, ry):
                d = d * zone.scale + zone.bias
        # Draw every random number every cycle so one error source never shifts another's sequence.
        u_jump, jump, noise, u_drop = self.rng.random(), self.rng.uniform(*p.multipath_jump), \
            self.rng.standard_normal(), self.rng.random()
        if u_jump < p.multipath_rate:
            d += jump
        d += p.sigma * noise
        heard = p.range_gate[0] <= d <= p.range_gate[1] and u_drop >= p.dropout
        time_us = round(d / p.speed_of_sound * 1e6)
        heard = heard and 0 < time_us <= 0xFFFF
        self.pings.append(Ping(t, beacon.id, rx, ry, rz, true_d, time_us * p.speed_of_sound * 1e-6 if heard else math.nan))
        if heard:
            rssi = max(1, min(255, int(220 - 12 * d)))
            frame = encode_distances(self.receiver_id, p.level, p.quiet_time, [(rssi, beacon.id, time_us)])
            self._pending.append((t + true_d / p.speed_of_sound + p.latency, frame))

    def take_bytes(self, t: float) -> bytes:
        """UART bytes of every frame completed by time t, oldest first."""
        if not self._pending or self._pending[0][0] > t:
            return b""
        out = bytearray()
        while self._pending and self._pending[0][0] <= t:
            out += self._pending.pop(0)[1]
        return bytes(out)
