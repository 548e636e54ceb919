"""The ``machine`` module the firmware imports under the emulator, wired to one board's hardware state.

Pins know what they are connected to (an encoder channel, a motor input, ...) from the resolved board
config: the emulator mounts the hardware the way the config says it is mounted, mirrored motors included.
"""

from __future__ import annotations

import errno
import types
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from assistloc_host.emulator.board import BoardIO

# Forward quadrature sequence 00 -> 10 -> 11 -> 01, AB = (A << 1) | B, indexed by count mod 4.
GRAY = (0b00, 0b10, 0b11, 0b01)
PWRON_RESET = 1
HARD_RESET = 2
WDT_RESET = 3


class BoardReset(BaseException):
    """machine.reset(): unwinds the firmware to the emulator, which boots it again."""


class Pin:
    IN = 0
    OUT = 1
    OPEN_DRAIN = 2
    PULL_UP = 1
    PULL_DOWN = 2
    IRQ_RISING = 1
    IRQ_FALLING = 2

    def __init__(self, io: BoardIO, pin_id: Any, mode: int = -1, pull: int | None = None, *, value: int | None = None):
        self._io = io
        self.id = pin_id
        self._handler: Callable | None = None
        self._trigger = 0
        if mode == Pin.OUT and value is not None:
            self.value(value)

    def value(self, v: int | None = None) -> int | None:
        if v is None:
            return self._io.pin_level(self.id)
        self._io.drive(self.id, 1 if v else 0)
        return None

    def __call__(self, v: int | None = None) -> int | None:
        return self.value(v)

    def on(self) -> None:
        self.value(1)

    def off(self) -> None:
        self.value(0)

    def irq(self, handler: Callable | None = None, trigger: int = 3, hard: bool = False) -> None:
        self._handler = handler
        self._trigger = trigger
        self._io.irq_pins[self.id] = self

    def fire(self, level: int) -> None:
        if self._handler is not None and self._trigger & (Pin.IRQ_RISING if level else Pin.IRQ_FALLING):
            self._handler(self)


class PWM:
    def __init__(self, io: BoardIO, pin: Pin, freq: int = 1000, duty_u16: int = 0):
        self._io = io
        self.id = pin.id
        self._freq = freq
        self.duty_u16(duty_u16)

    def freq(self, f: int | None = None) -> int | None:
        if f is None:
            return self._freq
        self._freq = f
        return None

    def duty_u16(self, d: int | None = None) -> int | None:
        if d is None:
            return self._io.pin_level(self.id)
        if not 0 <= d <= 65535:
            raise ValueError("duty_u16 must be 0..65535")
        self._io.drive(self.id, d)
        return None

    def deinit(self) -> None:
        self._io.drive(self.id, 0)


class ADC:
    def __init__(self, io: BoardIO, pin: Pin):
        self._io = io
        self.id = pin.id

    def read_u16(self) -> int:
        return self._io.adc_u16(self.id)


class I2C:
    def __init__(self, io: BoardIO, bus: int, *, scl: Pin | None = None, sda: Pin | None = None,
                 freq: int = 400000):
        self._io = io
        self._devices = io.i2c_devices(bus)

    def scan(self) -> list[int]:
        return sorted(a for a in self._devices if self._present(a))

    def _present(self, addr: int) -> bool:
        return self._io.i2c_present(addr)

    def _dev(self, addr: int):
        if addr not in self._devices or not self._present(addr):
            raise OSError(errno.ENODEV, "ENODEV")
        return self._devices[addr]

    def readfrom_mem(self, addr: int, reg: int, n: int, *, addrsize: int = 8) -> bytes:
        return self._dev(addr).read(reg, n)

    def readfrom_mem_into(self, addr: int, reg: int, buf: bytearray, *, addrsize: int = 8) -> None:
        data = self._dev(addr).read(reg, len(buf))
        buf[:] = data

    def writeto_mem(self, addr: int, reg: int, buf: bytes, *, addrsize: int = 8) -> None:
        self._dev(addr).write(reg, bytes(buf))


class UART:
    def __init__(self, io: BoardIO, uart_id: int, baudrate: int = 9600, *, rx: Pin | None = None,
                 tx: Pin | None = None, rxbuf: int = 256, **_: Any):
        self._io = io
        io.uart = self
        self.rxbuf = rxbuf
        self._buf = bytearray()
        self.overruns = 0

    def inject(self, data: bytes) -> None:
        """Bytes arriving on RX; beyond the ring buffer they are lost, as on a real UART."""
        room = self.rxbuf - len(self._buf)
        if len(data) > room:
            self.overruns += len(data) - room
            data = data[:max(room, 0)]
        self._buf += data

    def any(self) -> int:
        return len(self._buf)

    def readinto(self, buf: bytearray, nbytes: int | None = None) -> int | None:
        n = min(len(buf) if nbytes is None else nbytes, len(self._buf))
        if n == 0:
            return None
        buf[:n] = self._buf[:n]
        del self._buf[:n]
        return n

    def read(self, n: int | None = None) -> bytes | None:
        n = len(self._buf) if n is None else min(n, len(self._buf))
        if n == 0:
            return None
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def write(self, data: bytes) -> int:
        return len(data)


class Encoder:
    """machine.Encoder(id, phase_a, phase_b, phases=4): value() is the wheel's 4x count."""

    def __init__(self, io: BoardIO, unit: int, phase_a: Pin, phase_b: Pin, *, phases: int = 4, filter_ns: int = 0,
                 **_: Any):
        if phases != 4:
            raise ValueError("the emulator models 4x decoding only")
        self._io = io
        self._side = io.encoder_side(phase_a.id)

    def value(self, v: int | None = None) -> int:
        return self._io.encoder_value(self._side)


class WDT:
    """Cannot be stopped; the board reboots the firmware when it is not fed within the timeout."""

    def __init__(self, io: BoardIO, id: int = 0, timeout: int = 5000):
        self._io = io
        io.wdt_started(timeout)

    def feed(self) -> None:
        self._io.wdt_fed()


def make_machine(io: BoardIO) -> types.ModuleType:
    """A fresh ``machine`` module bound to one board."""
    m = types.ModuleType("machine")
    for cls in (Pin, PWM, ADC, I2C, UART, Encoder, WDT):
        setattr(m, cls.__name__, _bind(cls, io))
    m.WDT_RESET = WDT_RESET
    m.PWRON_RESET = PWRON_RESET
    m.HARD_RESET = HARD_RESET

    def reset() -> None:
        raise BoardReset()

    m.reset = reset
    m.reset_cause = lambda: io.reset_cause
    m.disable_irq = lambda: 0
    m.enable_irq = lambda state=0: None
    m.idle = lambda: None
    m.freq = lambda *a: 600_000_000
    return m


def _bind(cls: type, io: BoardIO) -> type:
    """The class with the board's io as hidden first constructor argument, keeping its constants."""

    class Bound(cls):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(io, *args, **kwargs)

    Bound.__name__ = cls.__name__
    return Bound
