"""Pace an EmulatedBoard by the wall clock, for hosts that expect a board running in real time."""

from __future__ import annotations

import time
from collections.abc import Callable

from assistloc_host.emulator.board import EmulatedBoard


def run_realtime(board: EmulatedBoard, should_stop: Callable[[], bool] = lambda: False, speed: float = 1.0,
                 tick: float = 0.002) -> None:
    """Keep emulated time at speed x wall time since the call; sleeps between slices of ``tick`` seconds."""
    if speed <= 0:
        raise ValueError("speed must be positive")
    wall0 = time.monotonic()
    t0 = board.t
    while not should_stop():
        board.run_until(t0 + (time.monotonic() - wall0) * speed)
        time.sleep(tick)
