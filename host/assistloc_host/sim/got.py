"""GamesOnTrack ultrasonic positioning: range error model and receiver UART frames (FACTS 2).

The GoT server pings one beacon ("master") per polling cycle, 80 ms apart, round robin; the receiver on the robot
measures the time of flight and emits one type-1 "distances" frame per cycle. Errors modelled here: Gaussian
range noise, dropouts, a range gate (beacons out of hearing range are not reported), per-beacon interference zones
(range scaled and/or biased inside an area, e.g. the thesis' x1.1 faulty beacon), non-line-of-sight paths (over
the top of a blocking obstacle or around its sides, whichever is shorter), a reflection off a wall when the
direct path is blocked (the first arrival wins), air temperature drifting over a run (sound speed
c = 331.3 + 0.606 T), the receiver's dead time (a wall echo arriving within it merges with the first pulse and can
fade it; the detector then triggers on the next echo, a late and long range), and occasional multipath jumps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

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
    """Footprint edges (n, 4: x0 y0 x1 y1) of obstacles ultrasound cannot pass, with each edge's height (n,) and
    the obstacle it belongs to (n,) (edges of one box, one circle, or a single wall segment)."""

    edges: np.ndarray
    heights: np.ndarray
    shape: np.ndarray | None = None

    def shape_ids(self) -> np.ndarray:
        return self.shape if self.shape is not None else np.arange(len(self.edges))

    @cached_property
    def faces(self) -> "_Faces":
        """The edges' constant terms, worked out once (every ping tests every edge)."""
        return _Faces(self)


class _Faces:
    """Edge start points, directions and squared lengths as separate columns, each shape's corner points, the
    groups of touching footprints, and per beacon its mirror images in every face's line: what the ping geometry
    reuses from ping to ping."""

    def __init__(self, obstacles: TallObstacles) -> None:
        e = obstacles.edges
        self.e0, self.e1 = e[:, 0].copy(), e[:, 1].copy()
        self.ex, self.ey = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
        self.ll = np.maximum(self.ex * self.ex + self.ey * self.ey, 1e-18)
        self.heights = obstacles.heights
        self.ids = obstacles.shape_ids()
        self.corners = {int(sid): e[self.ids == sid].reshape(-1, 2) for sid in np.unique(self.ids)}
        self.group, self.convex = _touching_groups(self.corners)
        self.edge_group = np.array([self.group[int(sid)] for sid in self.ids], dtype=self.ids.dtype)
        self.group_corners = {g: np.vstack([self.corners[sid] for sid in sorted(self.corners)
                                            if self.group[sid] == g]) for g in set(self.group.values())}
        self._images: dict[tuple[float, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def images(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y) of the beacon mirrored in each face's line, and which side of each face it is on."""
        key = (float(b[0]), float(b[1]))
        got = self._images.get(key)
        if got is None:
            e0, e1, ex, ey = self.e0, self.e1, self.ex, self.ey
            t = ((b[0] - e0) * ex + (b[1] - e1) * ey) / self.ll
            fx, fy = e0 + t * ex, e1 + t * ey
            got = self._images[key] = (2 * fx - b[0], 2 * fy - b[1], ex * (b[1] - e1) - ey * (b[0] - e0))
        return got

    def crossings(self, r: np.ndarray, b: np.ndarray, wx: np.ndarray | None = None,
                  wy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Edges the 3-D segment r -> b passes below the top of: (mask, parameter s along r -> b); wx, wy are
        e0 - r[0], e1 - r[1] when the caller has them."""
        dx, dy = b[0] - r[0], b[1] - r[1]
        ex, ey = self.ex, self.ey
        if wx is None:
            wx, wy = self.e0 - r[0], self.e1 - r[1]
        den = dx * ey - dy * ex
        hit = np.abs(den) > 1e-12
        den = np.where(hit, den, 1.0)  # parallel edges are masked out: no division by zero to silence
        s = (wx * ey - wy * ex) / den
        u = (wx * dy - wy * dx) / den
        hit &= (s > 1e-9) & (s < 1.0 - 1e-9) & (u >= 0.0) & (u <= 1.0)
        hit &= r[2] + (b[2] - r[2]) * s < self.heights
        return hit, s


@dataclass
class GotParams:
    sigma: float = 0.03  # m, range noise std
    dropout: float = 0.02  # probability a ping is not heard
    poll_interval: float = 0.08  # s between pings (one beacon per cycle)
    range_gate: tuple[float, float] = (0.5, 12.0)  # m, pings from outside are not reported
    multipath_rate: float = 0.0  # probability of a reflected-path jump per ping
    multipath_jump: tuple[float, float] = (0.3, 1.0)  # m, uniform extra path of a jump
    speed_of_sound: float = 343.0  # m/s in the air at the start of the run (the receivers convert with 343)
    side_paths: bool = True  # NLOS sound may pass around the sides of a blocking obstacle
    reflections: bool = True  # a wall reflection can carry a blocked ping
    temperature_drift: float = 1.1  # degC per hour, a steady ramp of the air temperature
    temperature_swing: float = 0.55  # degC amplitude of the HVAC cycle
    temperature_period: float = 900.0  # s, HVAC cycle period
    receiver_model: bool = True  # dead time, near-wall fades and late echoes ([sources] got_receiver)
    dead_time: float = 0.9e-3  # s the detector is blind after it triggers; echoes this close merge with the pulse
    wall_reflectance: float = 0.975  # pressure amplitude reflection coefficient of an obstacle face
    fade_threshold: float = 0.5  # a merged pulse weaker than this fraction of the clean one is not detected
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


_any = np.logical_or.reduce  # ndarray.any without its Python wrapper: the ping geometry asks it a lot
SOUND_PER_DEGREE = 0.606  # m/s per degC (FACTS 2)


def _crossings(e: np.ndarray, h: np.ndarray, r: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges the 3-D segment r -> b passes below the top of: (mask, parameter s along r -> b)."""
    return TallObstacles(e, h).faces.crossings(r, b)


def _around(points: np.ndarray, r: np.ndarray, b: np.ndarray, enclosed: float | None = None) -> float:
    """Horizontal length of the shortest path r -> b around a convex footprint with the given corner points:
    the shorter of the two chains from r to b along the convex hull of {r, b, corners}; where r or b is not on
    that hull, `enclosed`, or (None) the straight line."""
    pts = np.vstack([r[:2], b[:2], points])
    hull = _convex_hull(pts)
    if 0 not in hull or 1 not in hull:
        return float(np.hypot(*(b[:2] - r[:2]))) if enclosed is None else enclosed
    n = len(hull)
    i, j = hull.index(0), hull.index(1)
    ring = pts[hull]
    seg = np.hypot(*(np.roll(ring, -1, axis=0) - ring).T)
    a = seg[[(i + k) % n for k in range((j - i) % n)]].sum()
    return float(min(a, seg.sum() - a))


def _convex_hull(pts: np.ndarray) -> list[int]:
    """Indices of the convex hull, counter-clockwise (Andrew's monotone chain)."""
    xs, ys = pts[:, 0].tolist(), pts[:, 1].tolist()
    order = sorted(range(len(xs)), key=lambda k: (xs[k], ys[k]))

    def cross(o: int, a: int, c: int) -> float:
        return (xs[a] - xs[o]) * (ys[c] - ys[o]) - (ys[a] - ys[o]) * (xs[c] - xs[o])
    lower: list[int] = []
    for k in order:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], k) <= 1e-12:
            lower.pop()
        lower.append(k)
    upper: list[int] = []
    for k in reversed(order):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], k) <= 1e-12:
            upper.pop()
        upper.append(k)
    return lower[:-1] + upper[:-1]


TOUCH = 1e-6  # m: footprints closer than this touch (no sound passes between them)


def _ring(points: np.ndarray) -> np.ndarray | None:
    """A shape's polygon (its edges' start points in order) when its edges close a ring of at least three, else
    None (a free wall segment)."""
    starts, ends = points[0::2], points[1::2]
    if len(starts) < 3 or not np.allclose(np.roll(ends, 1, axis=0), starts, atol=TOUCH):
        return None
    return starts


def _polygon_area(ring: np.ndarray) -> float:
    """Shoelace area of a simple polygon."""
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _overlap_depth(p: np.ndarray, q: np.ndarray) -> float:
    """Smallest overlap of two convex polygons' projections over their edge normals (separating axis theorem):
    negative where a gap separates them, about 0 where they only touch, positive where their interiors meet."""
    depth = math.inf
    for ring in (p, q):
        ex = np.roll(ring, -1, axis=0) - ring
        for nx, ny in zip(-ex[:, 1], ex[:, 0]):
            norm = math.hypot(nx, ny)
            if norm < 1e-12:
                continue
            a, b = (p @ (nx, ny)) / norm, (q @ (nx, ny)) / norm
            depth = min(depth, min(a.max(), b.max()) - max(a.min(), b.min()))
    return depth


def _touching_groups(corners: dict[int, np.ndarray]) -> tuple[dict[int, int], dict[int, bool]]:
    """Closed footprints (boxes, circles) that touch or overlap, joined transitively: each shape's group (its
    smallest member's id; a free wall segment is its own) and whether each group's union is convex (its members'
    interiors are disjoint and their areas add up to their convex hull's)."""
    rings = {sid: _ring(c) for sid, c in corners.items()}
    closed = sorted(sid for sid, ring in rings.items() if ring is not None)
    group = {sid: sid for sid in corners}
    overlaps: set[int] = set()

    def root(sid: int) -> int:
        while group[sid] != sid:
            sid = group[sid]
        return sid
    for k, i in enumerate(closed):
        lo_i, hi_i = rings[i].min(axis=0), rings[i].max(axis=0)
        for j in closed[k + 1:]:
            if np.any(rings[j].min(axis=0) > hi_i + TOUCH) or np.any(rings[j].max(axis=0) < lo_i - TOUCH):
                continue  # bounding boxes apart: the common case, no axis sweep needed
            depth = _overlap_depth(rings[i], rings[j])
            if depth >= -TOUCH:
                a, b = root(i), root(j)
                group[max(a, b)] = min(a, b)
                if depth > TOUCH:
                    overlaps.update((i, j))
    group = {sid: root(sid) for sid in corners}
    convex: dict[int, bool] = {}
    for g in set(group.values()):
        members = [sid for sid in closed if group[sid] == g]
        if len(members) < 2:
            convex[g] = True
            continue
        pts = np.vstack([rings[sid] for sid in members])
        hull = _polygon_area(pts[_convex_hull(pts)])
        area = sum(_polygon_area(rings[sid]) for sid in members)
        convex[g] = not overlaps.intersection(members) and hull - area <= TOUCH
    return group, convex


def nlos_detour(obstacles: TallObstacles, r: np.ndarray, b: np.ndarray, side_paths: bool = True) -> float:
    """Extra path (m) when the straight receiver->beacon line passes below obstacles' tops. Without side paths
    the sound diffracts over the top edge at the crossing that needs the longest detour (the model before issue
    11). With side paths, per blocking obstacle the shorter of over its top (its longest crossing) and around its
    footprint (the horizontal path around it, rising evenly); detours of several obstacles add up. Footprints
    that touch or overlap are one obstacle (no sound passes between them, issue 12z): where their union is convex
    (a shelf row of touching bays) over its longest crossing or round the whole group."""
    if not len(obstacles.edges):
        return 0.0
    faces = obstacles.faces
    hit, s = faces.crossings(r, b)
    if not _any(hit):
        return 0.0
    direct = float(np.linalg.norm(b - r))
    dx, dy = b[0] - r[0], b[1] - r[1]

    def over(mask: np.ndarray) -> float:
        tops = np.stack([r[0] + dx * s[mask], r[1] + dy * s[mask], obstacles.heights[mask]], axis=1)
        return float((np.linalg.norm(tops - r, axis=1) + np.linalg.norm(b - tops, axis=1)).max()) - direct

    if not side_paths:
        return over(hit)
    ids, groups = faces.ids, faces.edge_group
    total = 0.0
    for gid in np.unique(groups[hit]):
        g = int(gid)
        if faces.convex[g]:  # one shape, or touching shapes whose union is convex: one obstacle
            flat = _around(faces.group_corners[g], r, b)
            total += min(over(hit & (groups == gid)), math.hypot(flat, b[2] - r[2]) - direct)
            continue
        # A non-convex group: over each crossed member's top, or once round the group's convex hull (an
        # over-estimate of the side path, but never one through a member); none round it when an end is inside it.
        flat = _around(faces.group_corners[g], r, b, enclosed=math.inf)
        overs = sum(over(hit & (ids == sid)) for sid in np.unique(ids[hit & (groups == gid)]))
        total += min(overs, math.hypot(flat, b[2] - r[2]) - direct)
    return total


def reflection_paths(obstacles: TallObstacles, r: np.ndarray, b: np.ndarray, lo: float = 0.0,
                     hi: float = math.inf, first: bool = False) -> list[float]:
    """Lengths (m) in [lo, hi) of the specular reflections r -> face -> b off obstacle faces whose two legs are
    both clear, shortest first; `first` stops at the shortest (image source: the beacon mirrored in the face's
    vertical plane, Allen & Berkley 1979)."""
    if not len(obstacles.edges):
        return []
    faces = obstacles.faces
    ex, ey = faces.ex, faces.ey
    ix, iy, side_b = faces.images(b)
    dx, dy = ix - r[0], iy - r[1]
    length = np.hypot(np.hypot(dx, dy), b[2] - r[2])
    ok = (length >= lo) & (length < hi)
    if not _any(ok):
        return []  # no image within the window (the receiver's dead time asks for a narrow one)
    # Where r -> image crosses the face.
    wx, wy = faces.e0 - r[0], faces.e1 - r[1]
    den = dx * ey - dy * ex
    ok &= np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)  # what is masked out is not divided by zero
    s = (wx * ey - wy * ex) / den
    u = (wx * dy - wy * dx) / den
    ok &= (s > 0.0) & (s < 1.0) & (u > 0.0) & (u < 1.0)
    # Receiver and beacon on the same side of the face (a reflection, not a path through it).
    side_r = ex * (r[1] - faces.e1) - ey * (r[0] - faces.e0)
    ok &= side_r * side_b > 0
    zp = r[2] + (b[2] - r[2]) * s
    ok &= zp < faces.heights
    out: list[float] = []
    if not _any(ok):
        return out
    for k in np.argsort(np.where(ok, length, np.inf)):
        if not ok[k]:
            break
        p = np.array([r[0] + dx[k] * s[k], r[1] + dy[k] * s[k], zp[k]])
        # Both legs clear of every other face (the face itself is where they meet).
        blocked = faces.crossings(r, p, wx, wy)[0]
        blocked[k] = False
        if _any(blocked):
            continue
        blocked = faces.crossings(p, b)[0]
        blocked[k] = False
        if _any(blocked):
            continue
        out.append(float(length[k]))
        if first:
            break
    return out


def reflected_detour(obstacles: TallObstacles, r: np.ndarray, b: np.ndarray) -> float:
    """Extra path (m) of the shortest clear specular reflection off an obstacle face; inf when there is none."""
    paths = reflection_paths(obstacles, r, b, first=True)
    return paths[0] - float(np.linalg.norm(b - r)) if paths else math.inf


def merged_amplitude(first: float, echoes: list[float], reflectance: float, phases: np.ndarray) -> float:
    """Amplitude of the first pulse merged with the echoes arriving within the dead time, relative to the first
    alone: |1 + sum_k R (d_1 / d_k) exp(i phi_k)| (spherical spreading, one reflection each)."""
    rho = reflectance * first / np.asarray(echoes, float)
    return float(abs(1.0 + np.sum(rho * np.exp(1j * phases))))


def air_speed(p: "GotParams", t: float) -> float:
    """Sound speed (m/s) at time t: the start value plus the temperature ramp and HVAC cycle."""
    dT = p.temperature_drift * t / 3600.0
    if p.temperature_period > 0.0:
        dT += p.temperature_swing * math.sin(2.0 * math.pi * t / p.temperature_period)
    return p.speed_of_sound + SOUND_PER_DEGREE * dT


def reception_delay(d: np.ndarray, vx: float, vy: float, c: float) -> float:
    """Flight time (s) of sound from a fixed source to a receiver that starts at offset -d from it and moves at
    (vx, vy): the positive root of |d - v tau| = c tau, i.e. (c^2 - |v|^2) tau^2 + 2 (d.v) tau - |d|^2 = 0."""
    dv = float(d[0] * vx + d[1] * vy)
    a = c * c - (vx * vx + vy * vy)
    return (math.sqrt(dv * dv + a * float(d @ d)) - dv) / a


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
        # Echo phases come from their own stream (spawning does not advance `rng`), so the receiver model never
        # shifts the draws of the other error sources.
        self.echo_rng = rng.spawn(1)[0]
        self.obstacles = obstacles
        self.next_poll = first_poll
        self._cycle = 0
        self._pending: list[tuple[float, bytes]] = []
        self.pings: list[Ping] = []  # ground truth, drained by the caller

    def poll_due(self, t: float) -> bool:
        return self.next_poll <= t

    def ping(self, rx: float, ry: float, rz: float, vx: float = 0.0, vy: float = 0.0) -> None:
        """Run the ping cycle scheduled at next_poll with the receiver at (rx, ry, rz) then, moving at (vx, vy) m/s.
        The range is the sound's path to where the receiver hears it, so the receiver's position at reception
        (the flight's 10-40 ms at up to 0.5 m/s: up to 2 cm along the track) is what it and the ground truth use."""
        p = self.p
        t = self.next_poll
        beacon = self.beacons[self._cycle % len(self.beacons)]
        self._cycle += 1
        self.next_poll = t + p.poll_interval
        bpos = np.array([beacon.x, beacon.y, beacon.z])
        c = air_speed(p, t)
        flight = reception_delay(bpos - np.array([rx, ry, rz]), vx, vy, c)
        r = np.array([rx + vx * flight, ry + vy * flight, rz])
        rx, ry = float(r[0]), float(r[1])
        true_d = float(np.linalg.norm(bpos - r))
        d = self.detected_path(r, bpos, true_d + self.path_excess(r, bpos))
        for zone in beacon.zones:
            if zone.area.contains(rx, ry):
                d = d * zone.scale + zone.bias
        # Draw every random number every cycle so one error source never shifts another's sequence.
        u_jump, jump, noise, u_drop = self.rng.random(), self.rng.uniform(*p.multipath_jump), \
            self.rng.standard_normal(), self.rng.random()
        if u_jump < p.multipath_rate:
            d += jump
        d += p.sigma * noise
        heard = p.range_gate[0] <= d <= p.range_gate[1] and u_drop >= p.dropout  # nan (faded) compares false
        time_us = round(d / c * 1e6) if heard else 0
        heard = heard and 0 < time_us <= 0xFFFF
        self.pings.append(Ping(t, beacon.id, rx, ry, rz, true_d, time_us * c * 1e-6 if heard else math.nan))
        if heard:
            rssi = max(1, min(255, int(220 - 12 * d)))
            frame = encode_distances(self.receiver_id, p.level, p.quiet_time, [(rssi, beacon.id, time_us)])
            self._pending.append((t + flight + p.latency, frame))

    def path_excess(self, r: np.ndarray, bpos: np.ndarray) -> float:
        """Extra path of the first arrival over the straight line: 0 in line of sight, else the shorter of the
        diffracted detour and (with reflections on) a clear wall reflection."""
        if self.obstacles is None:
            return 0.0
        nlos = nlos_detour(self.obstacles, r, bpos, self.p.side_paths)
        if nlos > 0.0 and self.p.reflections:
            nlos = min(nlos, reflected_detour(self.obstacles, r, bpos))
        return nlos

    def detected_path(self, r: np.ndarray, bpos: np.ndarray, first: float) -> float:
        """Path length (m) the receiver's detector triggers on, nan when the ping is lost. Echoes arriving within
        the dead time after the first arrival merge with it; with random phases (the wavelength is about 1 cm)
        the merged pulse can fade below the detection threshold, and the detector then triggers on the next echo
        outside the dead time, if any (a late, long range)."""
        p = self.p
        if not p.receiver_model or self.obstacles is None:
            return first
        window = p.speed_of_sound * p.dead_time
        merged = reflection_paths(self.obstacles, r, bpos, lo=first + 1e-6, hi=first + window)
        if not merged:
            return first
        phases = self.echo_rng.uniform(0.0, 2.0 * math.pi, len(merged))
        if merged_amplitude(first, merged, p.wall_reflectance, phases) >= p.fade_threshold:
            return first
        late = reflection_paths(self.obstacles, r, bpos, lo=first + window, first=True)
        return late[0] if late else math.nan

    def next_frame_time(self) -> float:
        """Earliest time a frame not taken yet can be complete: the oldest pending one, or the next ping's (which
        comes at least `latency` after the ping is scheduled)."""
        first = self._pending[0][0] if self._pending else math.inf
        return min(first, self.next_poll + self.p.latency)

    def take_bytes(self, t: float) -> bytes:
        """UART bytes of every frame completed by time t, oldest first."""
        if not self._pending or self._pending[0][0] > t:
            return b""
        out = bytearray()
        while self._pending and self._pending[0][0] <= t:
            out += self._pending.pop(0)[1]
        return bytes(out)
