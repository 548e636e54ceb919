"""What the experiment runner and the agent shell report to: one sink interface, several sinks.

A sink takes the hooks `LockstepExperiment` and `AgentShell` call on their `recorder` (device, scan, control,
goals, tiles, range_cells, magnetic_cells, occupancy, estimates, truth); `FanOut` passes each call to every sink,
so a run can be recorded and watched live at once. `RealtimePacer` is a simulator consumer that holds lockstep to
the wall clock, for watching.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

HOOKS = ("device", "scan", "control", "goals", "tiles", "range_cells", "magnetic_cells", "occupancy", "estimates",
         "truth")


class FanOut:
    """Calls each hook on every sink in order; a sink may leave hooks out (e.g. one that only watches)."""

    def __init__(self, sinks: Sequence[object]) -> None:
        self.sinks = [s for s in sinks if s is not None]
        for hook in HOOKS:
            targets = [getattr(s, hook) for s in self.sinks if hasattr(s, hook)]
            setattr(self, hook, _fan(targets))

    @classmethod
    def of(cls, *sinks):
        """None for no sink, the sink itself for one, a FanOut for more (the runner skips work for None)."""
        present = [s for s in sinks if s is not None]
        if not present:
            return None
        return present[0] if len(present) == 1 else cls(present)


def _fan(targets):
    def call(*args):
        for target in targets:
            target(*args)
    return call


class RealtimePacer:
    """Simulator consumer: sleeps until the wall clock has caught up with sim time / speed."""

    def __init__(self, speed: float = 1.0, clock=time.monotonic, sleep=time.sleep) -> None:
        if speed <= 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed, self.clock, self.sleep = speed, clock, sleep
        self._t0: float | None = None  # wall time at sim time 0

    def __call__(self, t: float) -> None:
        now = self.clock()
        if self._t0 is None:
            self._t0 = now - t / self.speed
        delay = self._t0 + t / self.speed - now
        if delay > 0:
            self.sleep(delay)
