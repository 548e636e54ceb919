"""Wheel speed from encoder counts: difference over a sliding window of control periods, integer mrad/s."""

from micropython import const

WINDOW = const(4)  # periods: 4 x 10 ms quantises to 0.08 rad/s at 1920 counts/rev
_MAX_DELTA = const(4000)  # counts per window before the product could leave small-int range


class WheelSpeed:
    """speed_mrad = delta_counts * 2*pi*1e9 / cpr / dt_us, scaled by 1/16 to stay below 2**30."""

    def __init__(self, counts_per_rev, ticks_diff):
        self._k = 6283185307 // counts_per_rev // 16
        self._diff = ticks_diff
        self._counts = [0] * WINDOW
        self._times = [0] * WINDOW
        self._i = 0
        self._filled = 0
        self.speed = 0  # mrad/s

    def update(self, counts, t_us):
        i = self._i
        old_c = self._counts[i]
        old_t = self._times[i]
        self._counts[i] = counts
        self._times[i] = t_us
        self._i = (i + 1) % WINDOW
        if self._filled < WINDOW:
            self._filled += 1
            return
        dt = self._diff(t_us, old_t) >> 4
        d = counts - old_c
        if d > _MAX_DELTA:
            d = _MAX_DELTA
        elif d < -_MAX_DELTA:
            d = -_MAX_DELTA
        self.speed = d * self._k // dt if dt > 0 else 0
