"""One mpremote raw-REPL session with a board, each operation failing as the flash step it belongs to."""

from __future__ import annotations

import contextlib
import errno
import io
import time

import serial
from mpremote.transport import TransportError, TransportExecError
from mpremote.transport_serial import SerialTransport

from assistloc_host.flashing.errors import FlashError

# File bytes per raw-REPL exec. mpremote paces its writes (256 bytes per 10 ms), so the board's input
# buffer is safe; a larger chunk only costs a few kB of heap for the literal and saves round trips.
CHUNK = 1024
SOFT_REBOOT = b"soft reboot"


def _open_failure(port: str) -> str:
    """Why the port cannot be opened, in words a user can act on."""
    try:
        s = serial.serial_for_url(port, exclusive=True, timeout=0.5)
    except (serial.SerialException, OSError, ValueError) as e:
        text = str(e)
        code = getattr(e, "errno", None)
        if "exclusively lock" in text or code in (errno.EBUSY, errno.EAGAIN):
            return f"{port} is busy: another program holds it (close terminals, the agent, other mpremote) ({text})"
        return f"cannot open {port}: {text}"
    s.close()
    return f"cannot open {port} (it opened on a second try: the board may be resetting)"


class BoardSession:
    """A board in raw REPL mode, reached through mpremote's serial transport."""

    def __init__(self, port: str, timeout: float) -> None:
        self.port = port
        self.timeout = timeout
        try:
            # mpremote prints diagnostics to stdout; keep them for our error message instead.
            with contextlib.redirect_stdout(io.StringIO()):
                self.transport = SerialTransport(port, baudrate=115200)
        except TransportError:
            raise FlashError("port", _open_failure(port)) from None

    def close(self) -> None:
        with contextlib.suppress(OSError, serial.SerialException):
            self.transport.close()

    def __enter__(self) -> BoardSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def serial(self) -> serial.SerialBase:
        return self.transport.serial

    def enter_raw_repl(self) -> None:
        """Interrupt whatever runs, soft-reset into the raw REPL (a clean heap, main.py not run)."""
        seen = io.StringIO()
        try:
            with contextlib.redirect_stdout(seen):
                self.transport.enter_raw_repl(soft_reset=True, timeout_overall=self.timeout)
        except (TransportError, OSError, serial.SerialException) as e:
            got = seen.getvalue().strip() or "nothing"
            raise FlashError(
                "raw REPL",
                f"{self.port} did not enter the raw REPL within {self.timeout:g} s ({e}; received {got[:200]}). "
                "Is MicroPython running, and is the firmware not holding the console (kbd_intr(-1))?",
            ) from None

    def eval(self, expression: str, step: str) -> object:
        try:
            return self.transport.eval(expression)
        except (TransportError, OSError, serial.SerialException, ValueError, SyntaxError) as e:
            raise FlashError(step, f"evaluating {expression!r} on the board failed: {e}") from None

    def exec(self, code: str, step: str) -> None:
        try:
            self.transport.exec(code)
        except TransportExecError as e:
            raise FlashError(step, f"the board raised: {e.error_output.strip().splitlines()[-1]}") from None
        except (TransportError, OSError, serial.SerialException) as e:
            raise FlashError(step, f"lost the raw REPL: {e}") from None

    def make_dirs(self, dirs: list[str]) -> None:
        """Create the folders first: copying a flat folder to a missing destination fails (mpremote #17173)."""
        if dirs:
            self.exec(
                "import os\nfor p in %r:\n try:\n  os.stat(p)\n except OSError:\n  os.mkdir(p)" % (dirs,),
                "file copy",
            )

    def remove(self, paths: list[str]) -> None:
        """Delete these files where they exist."""
        if paths:
            self.exec(
                "import os\nfor p in %r:\n try:\n  os.remove(p)\n except OSError:\n  pass" % (paths,),
                "file copy",
            )

    def write_file(self, remote: str, data: bytes, step: str = "file copy") -> None:
        try:
            self.transport.fs_writefile(remote, data, chunk_size=CHUNK)
        except TransportExecError as e:
            raise FlashError(step, f"writing {remote}: {e.error_output.strip().splitlines()[-1]}") from None
        except (TransportError, OSError, serial.SerialException) as e:
            raise FlashError(step, f"writing {remote}: {e}") from None

    def sizes(self, remotes: list[str], step: str = "file copy") -> list[int]:
        """File sizes on the board (os.stat), -1 where missing."""
        self.exec("import os\ndef _sz(p):\n try:\n  return os.stat(p)[6]\n except OSError:\n  return -1", step)
        return list(self.eval(f"[_sz(p) for p in {remotes!r}]", step))

    def soft_reset_to_main(self) -> bytes:
        """Leave the raw REPL and soft-reset so main.py starts; the bytes after the reboot banner."""
        try:
            self.transport.exit_raw_repl()
            self.transport.serial.write(b"\x04")
        except (OSError, serial.SerialException) as e:
            raise FlashError("reset", f"could not send the soft reset: {e}") from None
        seen = b""
        deadline = time.monotonic() + self.timeout
        self.serial.timeout = 0.1
        while time.monotonic() < deadline:
            try:
                seen += self.serial.read(max(1, self.serial.in_waiting))
            except (OSError, serial.SerialException) as e:
                raise FlashError("reset", f"{self.port} went away during the soft reset: {e}") from None
            at = seen.find(SOFT_REBOOT)
            if at >= 0:
                return seen[at + len(SOFT_REBOOT):]
        raise FlashError("reset", f"no 'soft reboot' within {self.timeout:g} s after Ctrl-D (received {seen[:80]!r})")
