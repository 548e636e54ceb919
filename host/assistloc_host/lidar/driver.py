"""RPLidar A1 on a serial port (pyserial): motor, info, health, scanning, reconnect. The I/O shell around
`ProtocolParser` and `RevolutionAssembler`."""

from __future__ import annotations

import logging
import time
from typing import Callable

import serial

from assistloc_host.lidar.protocol import (
    CMD_GET_HEALTH, CMD_GET_INFO, CMD_RESET, CMD_SCAN, CMD_STOP, TYPE_EXPRESS, TYPE_HEALTH, TYPE_INFO, TYPE_SCAN,
    DeviceInfo, Health, Node, ProtocolParser, express_scan_request, request,
)
from assistloc_host.lidar.revolution import Revolution, RevolutionAssembler

log = logging.getLogger(__name__)


class LidarError(RuntimeError):
    """The lidar did not answer, or answered with an error state that a reset did not clear."""


class RPLidarA1:
    """Driver for one RPLidar A1.

    `poll()` reads whatever bytes have arrived and returns finished revolutions; call it in a loop (it blocks at
    most `read_timeout`). If the port disappears (USB unplugged) `poll()` returns nothing and keeps trying to
    reopen it every `reconnect_interval` seconds; after a reopen the motor and the last scan mode are restored.
    `clock` stamps the data (pass the simulation's clock in lockstep); timeouts always run on the wall clock.
    """

    def __init__(self, port: str, baudrate: int = 115200, read_timeout: float = 0.05,
                 reconnect_interval: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 open_serial: Callable[..., serial.SerialBase] = serial.serial_for_url) -> None:
        self.port = port
        self.baudrate = baudrate
        self.read_timeout = read_timeout
        self.reconnect_interval = reconnect_interval
        self.clock = clock
        self._open_serial = open_serial
        self._ser: serial.SerialBase | None = None
        self.parser = ProtocolParser()
        self.assembler = RevolutionAssembler()
        self._scan_mode: str | None = None  # "scan" or "express" while scanning
        self._resume_mode: str | None = None  # mode to restore after a reconnect
        self._motor_on = False
        self._next_reconnect = 0.0
        self.reconnects = 0
        self.bytes_rx = 0
        self.motor_control = True  # False once DTR turned out not to be settable (e.g. on a pty)

    # ---------------------------------------------------------------- port
    def open(self) -> None:
        try:
            self._ser = self._open_serial(self.port, baudrate=self.baudrate, timeout=self.read_timeout)
        except (serial.SerialException, OSError) as exc:
            raise LidarError(f"cannot open lidar port {self.port}: {exc}") from exc
        self.parser.reset()
        self.assembler.reset()

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
        self._ser = None

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def __enter__(self) -> "RPLidarA1":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.connected:
                self.stop()
                self.stop_motor()
        finally:
            self.close()

    @property
    def counters(self) -> dict[str, int]:
        return {"bad_bytes": self.parser.bad_bytes, "bad_nodes": self.parser.bad_nodes,
                "partial_revolutions": self.assembler.partial_revolutions, "reconnects": self.reconnects}

    # ---------------------------------------------------------------- motor (DTR low = run on the A1 USB adapter)
    def start_motor(self) -> bool:
        self._motor_on = True
        return self._set_dtr(False)

    def stop_motor(self) -> bool:
        self._motor_on = False
        return self._set_dtr(True)

    def _set_dtr(self, level: bool) -> bool:
        if self._ser is None or not self.motor_control:
            return False
        try:
            self._ser.dtr = level
            return True
        except (serial.SerialException, OSError) as exc:
            self.motor_control = False
            log.warning("lidar %s: cannot drive the motor line DTR (%s); motor control disabled", self.port, exc)
            return False

    # ---------------------------------------------------------------- single answers
    def get_info(self, timeout: float = 1.0) -> DeviceInfo:
        return self._single(CMD_GET_INFO, TYPE_INFO, DeviceInfo, timeout)

    def get_health(self, timeout: float = 1.0) -> Health:
        return self._single(CMD_GET_HEALTH, TYPE_HEALTH, Health, timeout)

    def ensure_healthy(self, reset_wait: float = 0.5) -> Health:
        """Report a warning; on an error state try one RESET and ask again; raise if it stays in error."""
        h = self.get_health()
        if h.status == 1:
            log.warning("lidar %s health warning, code 0x%04x", self.port, h.error_code)
        if h.status != 2:
            return h
        log.error("lidar %s health error, code 0x%04x: resetting", self.port, h.error_code)
        self.reset(reset_wait)
        h = self.get_health()
        if h.status == 2:
            raise LidarError(f"lidar {self.port} stays in error state after reset (code 0x{h.error_code:04x})")
        return h

    def reset(self, wait: float = 0.5) -> None:
        """RESET the core; its boot text is discarded."""
        self._write(request(CMD_RESET))
        self._scan_mode = None
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            self._read()
        self.parser.reset()

    def _single(self, cmd: int, rtype: int, want: type, timeout: float):
        if self._scan_mode is not None:
            self.stop()
        self.parser.expect(rtype)
        self._write(request(cmd))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for item in self.parser.feed(self._read()):
                if isinstance(item, want):
                    return item
        raise LidarError(f"lidar {self.port}: no answer to command 0x{cmd:02X} within {timeout} s")

    # ---------------------------------------------------------------- scanning
    def start_scan(self, express: bool = False) -> None:
        """STOP whatever runs, then SCAN (or legacy EXPRESS_SCAN); revolutions then come from poll()."""
        self.stop()
        self.parser.expect(TYPE_EXPRESS if express else TYPE_SCAN)
        self.assembler.reset()
        self._write(express_scan_request() if express else request(CMD_SCAN))
        self._scan_mode = "express" if express else "scan"

    def stop(self) -> None:
        self._write(request(CMD_STOP))
        self._scan_mode = None
        time.sleep(0.002)  # the A1 needs ~1 ms before the next request
        # Discard what the scan left in the input by reading it, so bytes_rx counts every byte that arrived.
        while self._ser is not None and self._ser.in_waiting:
            self._read()
        self.parser.expect(None)
        self.parser.reset()

    def poll(self) -> list[Revolution]:
        if self._ser is None:
            self._try_reconnect()
            return []
        data = self._read()
        if not data:
            return []
        t = self.clock()
        nodes = [x for x in self.parser.feed(data) if isinstance(x, Node)]
        return self.assembler.add(nodes, t)

    def revolutions(self, count: int, timeout: float) -> list[Revolution]:
        """Poll until `count` revolutions arrived or `timeout` seconds passed."""
        out: list[Revolution] = []
        deadline = time.monotonic() + timeout
        while len(out) < count and time.monotonic() < deadline:
            out += self.poll()
        return out[:count] if len(out) > count else out

    # ---------------------------------------------------------------- I/O and unplug handling
    def _write(self, data: bytes) -> None:
        if self._ser is None:
            return
        try:
            self._ser.write(data)
            self._ser.flush()
        except (serial.SerialException, OSError):
            self._disconnected()

    def _read(self) -> bytes:
        if self._ser is None:
            return b""
        try:
            data = self._ser.read(max(1, self._ser.in_waiting))
        except (serial.SerialException, OSError):
            self._disconnected()
            return b""
        self.bytes_rx += len(data)
        return data

    def _disconnected(self) -> None:
        if self._ser is None:
            return
        log.warning("lidar %s disconnected", self.port)
        self._resume_mode = self._scan_mode or self._resume_mode
        self.close()
        self._next_reconnect = time.monotonic() + self.reconnect_interval

    def _try_reconnect(self) -> None:
        now = time.monotonic()
        if now < self._next_reconnect:
            time.sleep(min(self.read_timeout, self._next_reconnect - now))
            return
        self._next_reconnect = now + self.reconnect_interval
        try:
            self.open()
        except LidarError:
            return
        self.reconnects += 1
        log.info("lidar %s reconnected", self.port)
        if self._motor_on:
            self.start_motor()
        if self._resume_mode is not None:
            self.start_scan(express=(self._resume_mode == "express"))

