"""Run code under the real MicroPython interpreter (the WebAssembly build under Node.js)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODE_DIR = ROOT / "tools" / "node"
RUNNER = NODE_DIR / "run_micropython.mjs"
PROTOCOL_MOUNT = (ROOT / "protocol" / "assistloc_protocol", "/lib/assistloc_protocol")


class MicroPythonError(RuntimeError):
    """The MicroPython script raised; the message carries its traceback."""


def require_node() -> str:
    """The node binary; in CI (CI=true) a missing Node or package is a failure, elsewhere a skip."""
    node = shutil.which("node")
    missing = None
    if node is None:
        missing = "node is not installed"
    elif not (NODE_DIR / "node_modules" / "@micropython" / "micropython-webassembly-pyscript").is_dir():
        missing = "MicroPython WebAssembly package missing: run `make setup`"
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{missing} (required in CI)")
        pytest.skip(missing)
    return node


def run_micropython(code: str, mounts: list[tuple[Path, str]] | None = None, timeout: float = 120,
                    heap: int = 4 * 1024 * 1024) -> bytes:
    """Execute code in MicroPython with local folders copied into its filesystem; return its stdout."""
    node = require_node()
    mounts = [PROTOCOL_MOUNT] if mounts is None else mounts
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(code)
        script = f.name
    try:
        cmd = [node, str(RUNNER), "--heap", str(heap)]
        for local, remote in mounts:
            cmd += ["--mount", f"{local}={remote}"]
        proc = subprocess.run(cmd + [script], capture_output=True, timeout=timeout, cwd=NODE_DIR)
    finally:
        os.unlink(script)
    if proc.returncode != 0:
        raise MicroPythonError(proc.stderr.decode("utf-8", "replace"))
    return proc.stdout
