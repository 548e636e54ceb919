"""CARMEN log reader: ODOM, FLASER and ROBOTLASER1 lines (the format of the public 2-D SLAM benchmark logs).

FLASER beams span 180 degrees from -90 to +90 (first and last beam on the ends); ROBOTLASER1 states its own start
angle and resolution. Both carry the laser pose and the robot's odometry pose; the laser's mounting is the first
seen from the second. Readings at or beyond the maximum range are no returns. Times are the ipc_timestamp.

Some public logs carry no usable stamps (all 0, one value for the whole run, or a wrapped 32-bit counter):
`check_stamps` counts the laser stamps that cannot order the scans, and `load_log` then orders by file position
instead: each scan is retimed to its index (t = 0, 1, 2, ... s) and takes the ODOM pose of the line before it.

A log with ODOM lines gives the odometry from them (`with_odometry`): the pose fields of the laser lines of a
"corrected" log are the corrected poses, not odometry. Non-finite numbers and coordinates farther than
MAX_COORDINATE_M from the origin are errors naming the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from assistloc_host.slam.geometry import relative
from assistloc_host.slam.mapper import SlamConfig


# No building a robot maps is 1,000 km across; a coordinate beyond it is a corrupt field, not a place.
MAX_COORDINATE_M = 1.0e6


# The Radish logs' lasers are SICK LMS 200/291 (FLASER lines): range error about constant with range, statistical
# 5 mm (1 sigma) and systematic +-15 mm in mm mode (the LMS 200 datasheet as issue 13 quotes it; SICK's knowledge-base
# values for the LMS5xx, 6-9 mm and +-25-35 mm over 1-20 m, show the same flat profile). The systematic bound is
# taken as the sigma: for the map it is an error like any other (docs/slam.md, "Far points from the noise model").
SICK_LMS_RANGE_SIGMA = 0.015


def carmen_config(max_range: float, resolution: float, laser_pose, loop_closure: bool) -> SlamConfig:
    """SLAM settings for a CARMEN log: the SICK's range noise; hits are mapped as far as the noise model allows
    (up to max_range); matching keeps the default match_max_range."""
    return SlamConfig(resolution=resolution, max_range=max_range, map_max_range=max_range,
                      match_max_range=min(SlamConfig.match_max_range, max_range),
                      range_sigma_const=SICK_LMS_RANGE_SIGMA, range_sigma_rel=0.0,
                      laser_pose=tuple(float(v) for v in laser_pose), loop_closure=loop_closure)


# The shared scorer scores a trajectory covering 90 % of the reference poses; past a tenth of bad stamps a log's
# times cannot pair its scans.
MAX_BAD_STAMP_SHARE = 0.1


class CarmenFormatError(ValueError):
    """A CARMEN line that cannot be read."""


@dataclass
class CarmenOdometry:
    t: float
    pose: np.ndarray


@dataclass
class CarmenScan:
    t: float
    angles: np.ndarray  # rad, laser frame
    ranges: np.ndarray  # m; 0 = no return
    odom_pose: np.ndarray  # robot odometry pose at the scan
    laser_pose: np.ndarray  # laser in the robot frame
    times: None = None  # CARMEN scans are treated as instantaneous


def _floats(tokens: list[str], where: str) -> list[float]:
    try:
        v = [float(t) for t in tokens]
    except ValueError as exc:
        raise CarmenFormatError(f"{where}: non-numeric field ({exc})") from exc
    bad = [t for t, x in zip(tokens, v) if not math.isfinite(x)]
    if bad:
        raise CarmenFormatError(f"{where}: non-finite value {bad[0]!r}")
    return v


def _count(token: str, where: str, what: str) -> int:
    v = _floats([token], where)[0]
    if v != int(v) or v < 0:
        raise CarmenFormatError(f"{where}: {what} must be a non-negative integer, got {token!r}")
    return int(v)


def _pose(v: list[float], where: str) -> list[float]:
    if abs(v[0]) > MAX_COORDINATE_M or abs(v[1]) > MAX_COORDINATE_M:
        raise CarmenFormatError(f"{where}: pose ({v[0]:g}, {v[1]:g}) is more than {MAX_COORDINATE_M:g} m from "
                                f"the origin")
    return v


def _scan(t, angles, ranges, max_range, laser, robot) -> CarmenScan:
    r = np.asarray(ranges, float)
    r = np.where((r >= max_range) | ~np.isfinite(r) | (r <= 0), 0.0, r)
    return CarmenScan(t, np.asarray(angles, float), r, np.asarray(robot, float),
                      relative(np.asarray(robot, float), np.asarray(laser, float)))


def parse_line(line: str, lineno: int = 0, max_range: float = 50.0) -> CarmenOdometry | CarmenScan | None:
    """One log line; None for lines of other kinds, comments and blanks."""
    tok = line.split()
    if not tok or tok[0].startswith("#"):
        return None
    kind, where = tok[0], f"line {lineno} ({tok[0]})"
    if kind == "ODOM":
        if len(tok) < 10:
            raise CarmenFormatError(f"{where}: expected 9 fields after ODOM, got {len(tok) - 1}")
        v = _floats(tok[1:7] + [tok[7]], where)
        return CarmenOdometry(v[6], np.array(_pose(v[0:3], where)))
    if kind == "FLASER":
        n = _count(tok[1], where, "the range count") if len(tok) > 1 else -1
        if n < 2 or len(tok) < 2 + n + 9:
            raise CarmenFormatError(f"{where}: expected n, n ranges and 9 more fields, got {len(tok) - 1} fields")
        v = _floats(tok[2:2 + n + 7], where)
        angles = np.linspace(-math.pi / 2, math.pi / 2, n)
        return _scan(v[n + 6], angles, v[:n], max_range, _pose(v[n:n + 3], where), _pose(v[n + 3:n + 6], where))
    if kind == "ROBOTLASER1":
        if len(tok) < 9:
            raise CarmenFormatError(f"{where}: truncated header")
        head = _floats(tok[2:9], where)
        start, res, mr = head[0], head[2], head[3]
        n = _count(tok[8], where, "the range count")
        k = 9 + n
        if len(tok) < k + 1:
            raise CarmenFormatError(f"{where}: says {n} ranges, line too short")
        ranges = _floats(tok[9:k], where)
        n_rem = _count(tok[k], where, "the remission count")
        k += 1 + n_rem
        if len(tok) < k + 12:
            raise CarmenFormatError(f"{where}: missing poses/timestamps after {n_rem} remissions")
        v = _floats(tok[k:k + 12], where)
        angles = start + res * np.arange(n)
        return _scan(v[11], angles, ranges, min(max_range, mr) if mr > 0 else max_range, _pose(v[0:3], where),
                     _pose(v[3:6], where))
    return None


def read_log(path: str | Path, max_range: float = 50.0) -> Iterator[CarmenOdometry | CarmenScan]:
    """ODOM and laser records of a log in file order."""
    path = Path(path)
    try:
        f = path.open()
    except OSError as exc:
        raise CarmenFormatError(f"{path}: cannot open ({exc.strerror})") from exc
    with f:
        for n, line in enumerate(f, 1):
            try:
                rec = parse_line(line, n, max_range)
            except CarmenFormatError as exc:
                raise CarmenFormatError(f"{path}: {exc}") from None
            if rec is not None:
                yield rec


@dataclass
class StampCheck:
    """How many of a log's stamps cannot order its records (see check_stamps)."""

    count: int
    bad: int

    @property
    def usable(self) -> bool:
        return self.bad <= MAX_BAD_STAMP_SHARE * self.count


def check_stamps(times) -> StampCheck:
    """Count the stamps that cannot order their records: those not after the last good one (a value repeated, e.g.
    0 throughout, a clock that went back or a counter that wrapped)."""
    bad, last = 0, None
    for t in times:
        if last is not None and t <= last:
            bad += 1
        else:
            last = t
    return StampCheck(len(times), bad)


@dataclass
class CarmenLog:
    """A log's records, each scan with its odometry pose, and the check of the laser lines' stamps. (The ODOM
    lines' are not checked: the corrected Radish logs repeat one ODOM stamp per scan, and where ODOM stamps do not
    increase, `with_odometry` already gives a scan the pose of the ODOM line before it, i.e. file order.)"""

    records: list[CarmenOdometry | CarmenScan]
    stamps: StampCheck

    @property
    def by_index(self) -> bool:
        """The scans were retimed to their index: their stamps cannot order them."""
        return not self.stamps.usable

    def stamp_warning(self) -> str | None:
        """What is wrong with the stamps, None if nothing."""
        s = self.stamps
        if not s.bad:
            return None
        what = f"{s.bad} of {s.count} laser timestamps repeat or go back (constant, out of order or wrapped)"
        if self.by_index:
            return (f"{what}: the scans are ordered by file position, each with the ODOM pose before it, and the "
                    f"trajectory's t is the scan index (0, 1, 2, ... s)")
        return f"{what}; the log's timestamps are kept"


def load_log(path: str | Path, max_range: float = 50.0) -> CarmenLog:
    """The log read whole (read_log, with_odometry); retimed to scan index when its laser stamps are unusable."""
    records = list(read_log(path, max_range))
    scans = [r for r in records if isinstance(r, CarmenScan)]
    log = CarmenLog(records, check_stamps([s.t for s in scans]))
    log.records = list(with_odometry(iter(records), by_time=not log.by_index))
    if log.by_index:
        for i, scan in enumerate(scans):
            scan.t = float(i)
    return log


def with_odometry(records: Iterator[CarmenOdometry | CarmenScan],
                  by_time: bool = True) -> Iterator[CarmenOdometry | CarmenScan]:
    """The records in order, except that once the log has shown ODOM lines each scan's odometry pose is the ODOM
    pose interpolated at the scan's time (scans wait for the next ODOM line; at the end of the log the last one),
    or, not by_time, the pose of the last ODOM line before it."""
    prev: CarmenOdometry | None = None
    waiting: list[CarmenScan] = []
    for rec in records:
        if not by_time and isinstance(rec, CarmenScan) and prev is not None:
            rec.odom_pose = prev.pose.copy()
            yield rec
        elif isinstance(rec, CarmenOdometry):
            for scan in waiting:
                scan.odom_pose = _interpolate(prev, rec, scan.t)
                yield scan
            waiting = []
            prev = rec
            yield rec
        elif prev is None:
            yield rec
        else:
            waiting.append(rec)
    for scan in waiting:
        scan.odom_pose = prev.pose.copy()
        yield scan


def _interpolate(a: CarmenOdometry, b: CarmenOdometry, t: float) -> np.ndarray:
    # Logs repeat timestamps: a scan stamped like the ODOM line before it gets that line's pose.
    if t <= a.t or b.t <= a.t:
        return a.pose.copy()
    f = min(max((t - a.t) / (b.t - a.t), 0.0), 1.0)
    d = b.pose - a.pose
    d[2] = math.atan2(math.sin(d[2]), math.cos(d[2]))
    return a.pose + f * d
