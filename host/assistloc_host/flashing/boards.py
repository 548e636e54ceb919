"""The boards `assistloc flash` knows: profile name, mpy-cross architecture, how the board names itself."""

from __future__ import annotations

from dataclasses import dataclass

from assistloc_host.flashing.errors import FlashError


@dataclass(frozen=True)
class BoardKind:
    name: str  # profile name in device/config.json
    mpy_arch: str  # mpy-cross -march value
    machine_marker: str  # substring of sys.implementation._machine on this board


BOARDS = {
    b.name: b
    for b in (
        BoardKind("teensy41", "armv7emdp", "Teensy 4.1"),
        BoardKind("pico", "armv6m", "RP2040"),
        BoardKind("esp32", "xtensawin", "ESP32"),
    )
}


def board_kind(name: str) -> BoardKind:
    try:
        return BOARDS[name]
    except KeyError:
        raise FlashError("board", f"unknown board {name!r}; known: {', '.join(BOARDS)}") from None


def detect(machine: str) -> BoardKind:
    """The board kind from sys.implementation._machine, e.g. 'Raspberry Pi Pico with RP2040'."""
    for b in BOARDS.values():
        if b.machine_marker in machine:
            return b
    raise FlashError("board", f"board reports {machine!r}, not one of {', '.join(BOARDS)}: pass --board")
