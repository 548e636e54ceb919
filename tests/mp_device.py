"""Helpers for tests that run device/ code under the real MicroPython with the stand-ins of tests/mp_stubs."""

from __future__ import annotations

import json
from pathlib import Path

from micropython_runner import PROTOCOL_MOUNT, run_micropython

ROOT = Path(__file__).resolve().parent.parent
DEVICE = ROOT / "device"
MOUNTS = [PROTOCOL_MOUNT, (DEVICE / "lib", "/lib"), (ROOT / "tests" / "mp_stubs", "/lib")]
PRELUDE = "import sys\nimport emu_time\nsys.modules['time'] = emu_time\n"


def run_device(code: str) -> dict:
    """Run code (after the prelude installing the test clock) in MicroPython; it prints one JSON object."""
    out = run_micropython(PRELUDE + code, MOUNTS + [(DEVICE, "/device")])
    lines = out.decode().strip().splitlines()
    return json.loads(lines[-1])
