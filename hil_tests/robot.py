"""The robot under test, through the host link: send commands, record what it sends, in device time."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from assistloc_host.link import Link, Message

# Host-time allowance per second of device time before a recording gives up (a slow emulator, a
# stalled board): generous, since the measurements themselves are in device time.
WALL_PER_DEVICE_S = 5.0


class Robot:
    """Commands and recordings over one link; what the tests assert on."""

    def __init__(self, link: Link) -> None:
        self.link = link

    @property
    def hello(self) -> Message:
        return self.link.hello

    def has(self, cap: int) -> bool:
        return bool(self.hello["caps"] & cap)

    def drain(self) -> None:
        """Forget what arrived so far: recordings start now."""
        self.link.poll()

    def record(self, device_seconds: float, command: Callable[[], object] | None = None,
               every: float = 0.05) -> list[Message]:
        """Messages until `device_seconds` of device time have passed, calling command() every `every` s."""
        out: list[Message] = []
        start = None
        wall_end = time.monotonic() + WALL_PER_DEVICE_S * device_seconds + 2.0
        next_command = 0.0
        while (now := time.monotonic()) < wall_end:
            if command is not None and now >= next_command:
                command()
                next_command = now + every
            m = self.link.get(timeout=0.005)
            if m is None:
                continue
            out.append(m)
            if m.t_device is not None:
                start = m.t_device if start is None else start
                if m.t_device - start >= device_seconds:
                    break
        else:
            raise AssertionError(f"recording {device_seconds} s of device time took more than "
                                 f"{WALL_PER_DEVICE_S * device_seconds + 2.0:.0f} s: is the board streaming?")
        return out

    # Commands are repeated every 50 ms; their 0.5 s timeout rides out a host (or emulator) that stalls
    # for a few hundred ms, so only the watchdog test, which asks for the board's default, sees silence.
    def wheels(self, left: float, right: float, timeout: float = 0.5) -> int:
        return self.link.send("CMD_WHEELS", left=left, right=right, timeout_ms=timeout)

    def pwm(self, left: float, right: float, timeout: float = 0.5) -> int:
        return self.link.send("CMD_PWM", left=left, right=right, timeout_ms=timeout)

    def device_now(self) -> float:
        """Device time (s) at which the board handled a PING: a timestamp for host-side events."""
        return self.link.request("PING", timeout=2.0).t_device

    def settle(self, device_seconds: float = 0.3) -> None:
        """Brake (STOP), clear the latch, and give the wheels time to come to rest."""
        self.link.request("STOP", latch=1, timeout=2.0)
        self.link.request("STOP", latch=0, timeout=2.0)
        self.record(device_seconds)


def named(messages: list[Message], name: str) -> list[Message]:
    return [m for m in messages if m.name == name]


def rate_hz(messages: list[Message]) -> float:
    """Mean rate over device time: (n - 1) intervals between the first and the last message."""
    if len(messages) < 2:
        return 0.0
    return (len(messages) - 1) / (messages[-1].t_device - messages[0].t_device)


def mean(values: list[float]) -> float:
    return math.fsum(values) / len(values)
