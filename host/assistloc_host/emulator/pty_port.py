"""A pseudo-terminal as the board's USB serial, and the sys/select stand-ins the firmware reads it through."""

from __future__ import annotations

import os
import select as _select
import types

from assistloc_host.emulator.raw_pty import RawPty

OUT_LIMIT = 16384  # bytes kept for a host that is not reading; older output is dropped like a full USB FIFO


class PtyPort(RawPty):
    """Master side owned by the emulator; ``device_path`` is the slave a host opens with pyserial."""

    def __init__(self) -> None:
        super().__init__()
        self.device_path = self.path
        self.rx = bytearray()
        self._out = bytearray()
        self.tx_bytes = 0
        self.tx_dropped = 0
        # Bytes that crossed the pty fd, each way: a lockstep host waits on these to read everything written.
        self.delivered = 0
        self.received = 0

    def pump_in(self) -> None:
        """Move whatever the host wrote into the firmware's stdin buffer."""
        while True:
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, OSError):
                return
            if not data:
                return
            self.received += len(data)
            self.rx += data

    def write(self, data) -> int:
        self._out += data
        self.tx_bytes += len(data)
        if len(self._out) > OUT_LIMIT:
            drop = len(self._out) - OUT_LIMIT
            self.tx_dropped += drop
            del self._out[:drop]
        return len(data)

    def flush(self) -> None:
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except (BlockingIOError, OSError):
                return
            self.delivered += n
            del self._out[:n]



class _Stdin:
    def __init__(self, port: PtyPort) -> None:
        self._port = port

    def readinto(self, buf) -> int:
        rx = self._port.rx
        n = min(len(buf), len(rx))
        buf[:n] = rx[:n]
        del rx[:n]
        return n

    def read(self, n: int = -1) -> bytes:
        rx = self._port.rx
        n = len(rx) if n < 0 else min(n, len(rx))
        out = bytes(rx[:n])
        del rx[:n]
        return out


class _Stdout:
    def __init__(self, port: PtyPort) -> None:
        self.write = port.write


class _Poll:
    def __init__(self) -> None:
        self._objs: list = []

    def register(self, obj, mask: int = 1) -> None:
        self._objs.append(obj)

    def unregister(self, obj) -> None:
        self._objs.remove(obj)

    def poll(self, timeout: int = -1) -> list:
        return [(o, 1) for o in self._objs if isinstance(o, _Stdin) and o._port.rx]

    def ipoll(self, timeout: int = -1, flags: int = 0):
        return iter(self.poll(timeout))


def sys_module(port: PtyPort) -> types.ModuleType:
    m = types.ModuleType("sys")
    m.stdin = types.SimpleNamespace(buffer=_Stdin(port))
    m.stdout = types.SimpleNamespace(buffer=_Stdout(port))
    m.implementation = types.SimpleNamespace(name="micropython-emulator")
    m.platform = "emulator"
    m.byteorder = "little"
    return m


def select_module() -> types.ModuleType:
    m = types.ModuleType("select")
    m.POLLIN = _select.POLLIN
    m.POLLOUT = _select.POLLOUT
    m.poll = _Poll
    return m
