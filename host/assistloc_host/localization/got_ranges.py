"""Sliding window of the most recent range per GoT beacon, with odometry motion compensation.

GoT pings one beacon per cycle (80 ms), so the ranges of one fix are taken at different places. Each range
carries the receiver displacement from its ping time to the fix time, taken from the odometry pose history
(odom frame, rotated into the map frame by the current map<-odom yaw); the solver moves the beacon by it.
"""

from __future__ import annotations

import bisect
import math

from assistloc_host.localization.beacons import speed_of_sound
from assistloc_host.localization.multilateration import Range

# Odometry arrives at tens of Hz; a ping this close to the ends of the pose history uses the end pose.
MAX_POSE_GAP = 0.1


class RangeWindow:
    """`add_ping` GoT beacon tuples, `add_pose` odometry poses, `collect(t)` the ranges for a fix at t."""

    def __init__(
        self,
        window_s: float = 0.45,
        temperature_c: float | None = None,
        pose_history_s: float = 2.0,
        fresh_only: bool = True,
        latency_s: float = 0.0,
    ):
        if not window_s > 0.0:
            raise ValueError("window_s must be > 0")
        self.window_s = float(window_s)
        self.speed_of_sound = speed_of_sound(temperature_c)
        self.pose_history_s = float(pose_history_s)
        # fresh_only: each range feeds one fix only, so consecutive fixes are independent (what an EKF assumes).
        self.fresh_only = fresh_only
        # Receiver processing + UART time between the sound's arrival and the frame's timestamp.
        self.latency_s = float(latency_s)
        self._latest: dict[int, tuple[float, float]] = {}  # beacon id -> (t, distance)
        self._pose_t: list[float] = []
        self._pose: list[tuple[float, float, float]] = []
        self.rejected = {"bad_ping": 0, "old_pose": 0}

    def set_temperature(self, temperature_c: float | None) -> None:
        self.speed_of_sound = speed_of_sound(temperature_c)

    def add_ping(self, t: float, beacon_id: int, time_us: float, rssi: int | None = None) -> None:
        """One beacon's flight time (µs) in a frame stamped t (s); the range belongs to t - latency_s, when the
        sound arrived. rssi is accepted for the record and not used."""
        if not (math.isfinite(t) and math.isfinite(time_us)) or time_us <= 0:
            self.rejected["bad_ping"] += 1
            return
        self.add_range(t - self.latency_s, beacon_id, time_us * 1e-6 * self.speed_of_sound)

    def add_packet(self, t: float, blocks) -> None:
        """Every beacon block of one GoT packet: dicts with tx_id, rssi, time_us (the GOT message's `beacons`)
        or (tx_id, rssi, time_us) tuples."""
        for b in blocks:
            if isinstance(b, dict):
                self.add_ping(t, b["tx_id"], b["time_us"], b.get("rssi"))
            else:
                self.add_ping(t, b[0], b[2], b[1])

    def add_range(self, t: float, beacon_id: int, distance: float) -> None:
        previous = self._latest.get(beacon_id)
        if previous is None or t >= previous[0]:
            self._latest[beacon_id] = (t, distance)

    def add_pose(self, t: float, x: float, y: float, yaw: float) -> None:
        """Odometry pose (odom frame) at t; out-of-order poses are dropped."""
        if self._pose_t and t <= self._pose_t[-1]:
            self.rejected["old_pose"] += 1
            return
        self._pose_t.append(t)
        self._pose.append((x, y, yaw))
        horizon = t - self.pose_history_s
        if self._pose_t[0] < horizon:
            cut = bisect.bisect_left(self._pose_t, horizon)
            del self._pose_t[:cut], self._pose[:cut]

    def pending(self, t: float) -> int:
        """Number of ranges inside the window at t."""
        return sum(1 for tb, _ in self._latest.values() if t - self.window_s <= tb <= t)

    def collect(self, t: float, map_from_odom_yaw: float = 0.0) -> list[Range]:
        """Ranges inside (t - window_s, t], each with its motion compensation; consumes them if fresh_only."""
        oldest = t - self.window_s
        here = self._position(t)
        c, s = math.cos(map_from_odom_yaw), math.sin(map_from_odom_yaw)
        out = []
        for beacon_id, (tb, distance) in self._latest.items():
            if not oldest < tb <= t:
                continue
            dx = dy = 0.0
            then = self._position(tb)
            if here is not None and then is not None:
                ox, oy = then[0] - here[0], then[1] - here[1]
                dx, dy = c * ox - s * oy, s * ox + c * oy
            out.append(Range(beacon_id, distance, tb, dx, dy))
        if self.fresh_only:
            for r in out:
                del self._latest[r.beacon_id]
        return out

    def _position(self, t: float) -> tuple[float, float] | None:
        """Odometry position at t, linear between poses, held up to MAX_POSE_GAP beyond the history ends."""
        ts = self._pose_t
        if not ts or t < ts[0] - MAX_POSE_GAP or t > ts[-1] + MAX_POSE_GAP:
            return None
        if t <= ts[0]:
            return self._pose[0][:2]
        if t >= ts[-1]:
            return self._pose[-1][:2]
        i = bisect.bisect_left(ts, t)
        if ts[i] == t:
            return self._pose[i][:2]
        a = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
        (x0, y0, _), (x1, y1, _) = self._pose[i - 1], self._pose[i]
        return x0 + a * (x1 - x0), y0 + a * (y1 - y0)
