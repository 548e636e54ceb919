"""`assistloc teleop` end to end: keys typed into a real terminal (pty), CMD_WHEELS frames out of a real serial pty."""

import os
import pty
import select
import subprocess
import sys
import termios
import time
import tty
from pathlib import Path

from assistloc_host.link.codec import StreamDecoder

ROOT = Path(__file__).resolve().parents[1]


def drain(fd: int, wait: float = 0.2) -> bytes:
    """What is readable now (waiting up to `wait` for the first byte), without waiting for a writer to pause."""
    data = b""
    while select.select([fd], [], [], wait)[0]:
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        data += chunk
        wait = 0.0
    return data


def test_teleop_drives_while_a_key_is_held_and_restores_the_terminal():
    dev_master, dev_slave = pty.openpty()
    tty.setraw(dev_master)
    tty.setraw(dev_slave)
    term_master, term_slave = pty.openpty()
    before = termios.tcgetattr(term_slave)
    env = dict(os.environ, PYTHONPATH=f"{ROOT / 'host'}:{ROOT / 'protocol'}")
    proc = subprocess.Popen([sys.executable, "-m", "assistloc_host.cli", "teleop", "--port", os.ttyname(dev_slave),
                             "--no-handshake", "--joystick", "/nonexistent", "--hold", "0.5", "--rate", "10"],
                            stdin=term_slave, stdout=term_slave, stderr=term_slave, env=env)
    try:
        deadline = time.monotonic() + 20.0
        screen = b""
        while b"q quit" not in screen and time.monotonic() < deadline:  # wait for the banner
            screen += drain(term_master)
        assert b"q quit" in screen, screen
        time.sleep(0.3)
        os.write(term_master, b"a")
        time.sleep(1.5)  # 0.5 s active, then silence
        os.write(term_master, b"q")
        assert proc.wait(timeout=10) == 0
        after = termios.tcgetattr(term_slave)
        frames = StreamDecoder().feed(drain(dev_master), 0.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        for fd in (dev_master, dev_slave, term_master, term_slave):
            os.close(fd)
    wheels = [m for m in frames if m.name == "CMD_WHEELS"]
    turning = [m for m in wheels if m["right"] != 0.0]
    assert 3 <= len(turning) <= 7  # 10 Hz during the 0.5 s hold
    assert all(m["left"] < 0 < m["right"] for m in turning)  # 'a' turns left in place
    assert wheels[-1]["left"] == wheels[-1]["right"] == 0.0 and len(wheels) == len(turning) + 1
    assert after[3] & termios.ECHO and after[3] & termios.ICANON and after == before
