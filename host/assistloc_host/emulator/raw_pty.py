"""A raw (binary) pseudo-terminal: the emulators own the master side, a serial port opens the slave."""

from __future__ import annotations

import os
import tty


class RawPty:
    """Non-blocking master fd and the slave's `path`; raw mode, so no echo and no newline translation."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)

    def close(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
