"""Firmware loop figures: heap allocated per iteration under the real MicroPython, loop time in the emulator.

    python bench/firmware.py --json bench/out/firmware.json

alloc_per_iter comes from the steady-state loop of tests/mp_device.py under MicroPython 1.27 (WebAssembly,
stand-in hardware): every task and command path runs inside the measured window, goal 0.
loop_us_max / loop_us_mean are host CPU time per firmware iteration in the emulator (CPython, built-in
robot, a host sending CMD_WHEELS at 20 Hz): a relative figure for this machine, not the board's loop time.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "protocol"), str(ROOT / "tests")]

from assistloc_host.emulator.board import EmulatedBoard  # noqa: E402
from assistloc_host.emulator.robot_model import SimpleRobot  # noqa: E402
from emulator_host import Host  # noqa: E402
from mp_device import run_device, steady_state_loop  # noqa: E402


def micropython_alloc(iterations: int) -> dict:
    r = run_device(steady_state_loop(iterations))
    if r["errors"]:
        raise RuntimeError(f"firmware config errors under MicroPython: {r['errors']}")
    return {"alloc_bytes": r["alloc"], "iterations": iterations, "alloc_per_iter": r["alloc"] / iterations,
            "frames_sent": r["frames"]}


def emulator_loop(seconds: float) -> dict:
    host = Host(EmulatedBoard(SimpleRobot()), slice_s=0.01)
    try:
        host.run(0.5)
        host.board.reset_loop_stats()
        wall0 = time.perf_counter()
        host.run(seconds, every=0.05, name="CMD_WHEELS", left=5.0, right=4.0, timeout_ms=0)
        wall = time.perf_counter() - wall0
        stats = host.board.loop_stats()
        if host.board.crash:
            raise RuntimeError(f"emulated firmware crashed:\n{host.board.crash}")
        return {"loop_us_mean": stats["loop_us_mean"], "loop_us_max": stats["loop_us_max"],
                "iterations": stats["steps"], "emulated_s": seconds, "realtime_factor": seconds / wall,
                "host_rx_bad": host.decoder.rejected}
    finally:
        host.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--iterations", type=int, default=5000, help="MicroPython loop iterations measured")
    ap.add_argument("--seconds", type=float, default=20.0, help="emulated seconds for the loop-time run")
    args = ap.parse_args(argv)
    mp = micropython_alloc(args.iterations)
    emu = emulator_loop(args.seconds)
    out = {"alloc_per_iter": mp["alloc_per_iter"], "loop_us_max": emu["loop_us_max"],
           "loop_us_mean": emu["loop_us_mean"], "micropython": mp, "emulator": emu,
           "python": platform.python_version(), "machine": platform.machine()}
    print(f"alloc_per_iter {out['alloc_per_iter']:.3f} B ({mp['alloc_bytes']} B in {mp['iterations']} iterations, "
          f"MicroPython 1.27 wasm)")
    print(f"emulator loop  mean {emu['loop_us_mean']:.1f} us, max {emu['loop_us_max']:.1f} us over "
          f"{emu['iterations']} iterations; {emu['realtime_factor']:.1f}x real time")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
