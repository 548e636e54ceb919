"""The flash sequence: board, config, compile, port, raw REPL, file copy, reset, HELLO."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from assistloc_host.flashing import boards, config, manifest
from assistloc_host.flashing.errors import FlashError
from assistloc_host.flashing.hello import check_protocol, wait_for_hello
from assistloc_host.flashing.session import BoardSession


@dataclass
class FlashOptions:
    port: str
    device_dir: Path
    protocol_dir: Path
    board: str | None = None  # None: ask the board what it is
    config_file: Path | None = None
    mpy: bool = False
    hello: bool = True  # False for a board without the firmware's USB data link (the virtual board)
    timeout: float = 10.0


def flash(opts: FlashOptions, say: Callable[[str], None] = print) -> list[manifest.FileCopy]:
    """Flash the board; returns the files written. Raises FlashError naming the failed step."""
    override = config.read_override(opts.config_file) if opts.config_file else {}
    named = config.board_from(override, opts.board)
    kind = boards.board_kind(named) if named else None
    if kind is not None:
        cfg = config.board_config(opts.device_dir, kind.name, override)
    files = [f for f in manifest.firmware_files(opts.device_dir, opts.protocol_dir) if f.remote != config.REMOTE]

    with BoardSession(opts.port, opts.timeout) as board, tempfile.TemporaryDirectory() as tmp:
        say(f"port: {opts.port} open")
        board.enter_raw_repl()
        say("raw REPL: entered (soft reset)")
        if kind is None:
            machine = str(board.eval("__import__('sys').implementation._machine", "board"))
            kind = boards.detect(machine)
            say(f"board: {machine} -> {kind.name}")
            cfg = config.board_config(opts.device_dir, kind.name, override)
        if opts.mpy:
            files = manifest.compile_mpy(files, kind.mpy_arch, Path(tmp))
            say(f"compile: {sum(f.remote.endswith('.mpy') for f in files)} modules for {kind.mpy_arch}")

        board.make_dirs(manifest.remote_dirs(files))
        board.remove(manifest.shadowed(files))
        total = 0
        for f in files:
            data = f.local.read_bytes()
            board.write_file(f.remote, data)
            total += len(data)
        config_bytes = json.dumps(cfg, sort_keys=True, separators=(",", ":")).encode()
        board.write_file(config.REMOTE, config_bytes, step="config")
        expected = [f.local.stat().st_size for f in files] + [len(config_bytes)]
        remotes = [f.remote for f in files] + [config.REMOTE]
        for remote, want, got in zip(remotes, expected, board.sizes(remotes)):
            if want != got:
                raise FlashError("file copy", f"{remote} is {got} bytes on the board, {want} expected")
        say(f"file copy: {len(files)} files, {total} bytes, {config.REMOTE} for {kind.name}")

        after_reset = board.soft_reset_to_main()
        say("reset: soft reboot, main.py starting")
        if opts.hello:
            hello = wait_for_hello(board.serial, opts.timeout, after_reset)
            say("HELLO: " + check_protocol(hello))
    return files
