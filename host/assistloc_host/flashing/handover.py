"""Before a reflash: a board that runs the firmware holds its console (kbd_intr(-1), a running WDT), so it is
asked over the protocol to reboot into the REPL (SET_PARAM reboot = 2) and let mpremote in."""

from __future__ import annotations

import time

from assistloc_host.flashing.errors import FlashError
from assistloc_host.link.serial_link import Link, LinkError
from assistloc_protocol import schema

REBOOT_PARAM = schema.PARAM_BY_NAME["reboot"][0]
INTO_REPL = 2


def hand_over_console(port: str, timeout: float) -> bool:
    """True if the firmware answered and is rebooting into the REPL; False if no firmware speaks on the port
    (a plain MicroPython board, nothing to hand over)."""
    try:
        link = Link.open(port, handshake_timeout=min(timeout, 2.0), reconnect=False, ping_interval=None)
    except LinkError:
        return False
    try:
        reply = link.request("SET_PARAM", param=REBOOT_PARAM, value=INTO_REPL)
    except LinkError as e:
        raise FlashError("console handover", f"the firmware on {port} did not answer the reboot request: {e}") from None
    finally:
        link.close()
    if reply.name != "ACK":
        raise FlashError("console handover", f"the firmware on {port} refused to reboot into the REPL "
                                             f"(NACK code {reply['code']}): flash it the hard way (docs/flashing.md)")
    return True


def reopen_after_reboot(open_session, timeout: float):
    """A rebooting board's USB port vanishes and comes back: retry opening it until timeout."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session()
        except FlashError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.2)
