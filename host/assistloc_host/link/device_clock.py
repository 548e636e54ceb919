"""Device time: unwrap the wrapping ``t_us`` tick counter and map device seconds to host seconds.

Plain objects fed with numbers; nothing here reads a clock. The link feeds them from its reader.
"""

from __future__ import annotations

import math
from collections import deque


class TickUnwrapper:
    """Extends a counter that wraps at ``2**bits`` into an unbounded integer.

    Each new raw value is placed at the signed modular distance from the previous one, so small steps
    backwards (a reply stamped just before the telemetry sent ahead of it) stay consistent and a wrap
    moves forward. Consecutive values must be less than half a period (``2**(bits-1)`` us) apart.
    """

    def __init__(self, bits: int) -> None:
        if not 8 <= bits <= 64:
            raise ValueError(f"tick_bits must be 8..64, got {bits}")
        self.bits = bits
        self._period = 1 << bits
        self._half = 1 << (bits - 1)
        self._last: int | None = None

    def unwrap(self, raw: int) -> int:
        raw %= self._period
        if self._last is None:
            self._last = raw
            return raw
        step = (raw - self._last) % self._period
        if step >= self._half:
            step -= self._period
        self._last += step
        return self._last


class DeviceClock:
    """Device seconds and a linear map host = offset + (1 + drift) * device, fitted by least squares.

    Probes are PING/PONG exchanges: the PONG's device time is paired with the midpoint of the host send
    and receive times (the symmetric-delay assumption). Only the most recent ``window`` probes are kept,
    and probes whose round trip is more than twice the window's median (plus 1 ms) are left out of the
    fit because a queued-up reply says little about when the device stamped it.
    """

    def __init__(self, tick_bits: int = 32, window: int = 32) -> None:
        self.window = window
        self.epoch = -1  # reset() starts epoch 0
        self.reset(tick_bits)

    def reset(self, tick_bits: int) -> None:
        """Start a new epoch (after a handshake): the device may have rebooted and restarted its ticks."""
        self._ticks = TickUnwrapper(tick_bits)
        self._probes: deque[tuple[float, float, float]] = deque(maxlen=self.window)  # device, host, rtt
        self.offset: float | None = None
        self.drift = 0.0
        self.residual_us: float | None = None
        self.epoch += 1

    @property
    def tick_bits(self) -> int:
        return self._ticks.bits

    @property
    def synced(self) -> bool:
        return self.offset is not None

    @property
    def probes(self) -> int:
        return len(self._probes)

    def device_seconds(self, t_us: int) -> float:
        """Unwrapped device time in seconds; call in arrival order."""
        return self._ticks.unwrap(t_us) * 1e-6

    def add_probe(self, t_send: float, t_recv: float, device_s: float) -> None:
        """One PING sent at host t_send, answered at device_s (unwrapped), PONG received at host t_recv."""
        self._probes.append((device_s, 0.5 * (t_send + t_recv), t_recv - t_send))
        self._fit()

    def to_host(self, device_s: float) -> float | None:
        """Host time of a device time, or None before the first probe."""
        if self.offset is None:
            return None
        return self.offset + (1.0 + self.drift) * device_s

    def _fit(self) -> None:
        """Ordinary least squares of (host - device) against device over the retained probes."""
        rtts = sorted(p[2] for p in self._probes)
        limit = 2.0 * rtts[len(rtts) // 2] + 1e-3
        used = [p for p in self._probes if p[2] <= limit]
        dev0 = used[0][0]
        xs = [p[0] - dev0 for p in used]
        ys = [p[1] - p[0] for p in used]
        n = len(used)
        mx = sum(xs) / n
        my = sum(ys) / n
        sxx = sum((x - mx) ** 2 for x in xs)
        # Drift needs a spread of device times; a burst of probes within 0.1 s only fixes the offset.
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if n > 1 and sxx > 0.01 else 0.0
        intercept = my - slope * mx
        self.drift = slope
        self.offset = intercept - slope * dev0
        sq = sum((y - (intercept + slope * x)) ** 2 for x, y in zip(xs, ys))
        self.residual_us = math.sqrt(sq / n) * 1e6
