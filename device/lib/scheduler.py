"""Fixed-rate task timing on a wrapping microsecond clock, and loop-time statistics."""


class Periodic:
    """``due(now)`` is true once per period; the next deadline advances by the period so the mean rate is exact."""

    def __init__(self, period_us, now, ticks_add, ticks_diff):
        self.period = period_us
        self._add = ticks_add
        self._diff = ticks_diff
        self.next = ticks_add(now, period_us)
        self.overruns = 0

    def set_period(self, period_us, now):
        self.period = period_us
        self.next = self._add(now, period_us)

    def due(self, now):
        if self._diff(now, self.next) < 0:
            return False
        self.next = self._add(self.next, self.period)
        if self._diff(now, self.next) >= 0:
            # More than a whole period late: skip the missed runs instead of bursting them.
            self.overruns += 1
            self.next = self._add(now, self.period)
        return True


class LoopStats:
    """Iteration count, worst and mean iteration time (us) of the current window."""

    def __init__(self):
        self.count = 0
        self.total = 0
        self.worst = 0
        self.hz = 0
        self.mean = 0
        self.max = 0

    def add(self, us):
        self.count += 1
        if self.total < 0x3FFFFFFF - us:
            self.total += us
        if us > self.worst:
            self.worst = us

    def close_window(self):
        """Publish the window as hz/mean/max and start a new one."""
        self.hz = self.count
        self.mean = self.total // self.count if self.count else 0
        self.max = self.worst
        self.count = 0
        self.total = 0
        self.worst = 0
