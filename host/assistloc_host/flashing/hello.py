"""Wait for the firmware's HELLO on an open port and check it speaks our protocol."""

from __future__ import annotations

import time

import serial

from assistloc_host.flashing.errors import FlashError
from assistloc_host.link.codec import Message, StreamDecoder, encode
from assistloc_protocol import schema

# A board that booted before we listened has sent its HELLO already: ask again at this interval.
REQUEST_EVERY = 0.5


def wait_for_hello(port: serial.SerialBase, timeout: float, already: bytes = b"") -> Message:
    """The first HELLO within timeout seconds; `already` holds bytes read before (e.g. after the reboot banner)."""
    decoder = StreamDecoder()
    port.timeout = 0.05
    deadline = time.monotonic() + timeout
    next_request = time.monotonic()
    seq = 0
    data = already
    while True:
        for m in decoder.feed(data):
            if m.name == "HELLO":
                return m
        now = time.monotonic()
        if now >= deadline:
            break
        if now >= next_request:
            try:
                port.write(encode("REQUEST_HELLO", seq))
            except (OSError, serial.SerialException) as e:
                raise FlashError("HELLO", f"writing REQUEST_HELLO failed: {e}") from None
            seq = (seq + 1) & 0xFF
            next_request = now + REQUEST_EVERY
        try:
            data = port.read(max(1, port.in_waiting))
        except (OSError, serial.SerialException) as e:
            raise FlashError("HELLO", f"the port went away while waiting for HELLO: {e}") from None
    raise FlashError(
        "HELLO",
        f"no HELLO within {timeout:g} s ({decoder.ok} frames, {decoder.rejected} rejected): "
        "main.py did not start or crashed; connect with `mpremote repl` to see its traceback",
    )


def check_protocol(hello: Message) -> str:
    """A one-line description of the board; FlashError when its protocol major differs from ours."""
    major, minor = hello["proto_major"], hello["proto_minor"]
    if major != schema.PROTO_MAJOR:
        raise FlashError(
            "HELLO",
            f"board speaks protocol {major}.{minor}, this host {schema.PROTO_MAJOR}.{schema.PROTO_MINOR}: "
            "flash the firmware from this checkout",
        )
    fw = f"{hello['fw_major']}.{hello['fw_minor']}.{hello['fw_patch']}"
    return f"protocol {major}.{minor}, firmware {fw}, board {hello['board']!r}"
