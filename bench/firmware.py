"""Firmware loop figures: heap allocated per iteration under the real MicroPython, loop time in the emulator.

    python bench/firmware.py --json bench/out/firmware.json

Both runtimes: main.py on hw.py (MicroPython) and code.py on hw_circuitpython.py (CircuitPython).
alloc_per_iter comes from the steady-state loop of tests/mp_device.py under MicroPython 1.27 (WebAssembly,
stand-in hardware; for CircuitPython the stand-ins of its modules): every task and command path runs
inside the measured window, goal 0. There is no CircuitPython interpreter here: its figure is the
firmware core plus the CircuitPython layer as MicroPython runs them.
loop_us_max / loop_us_mean are host CPU time per firmware iteration in the emulator (CPython, built-in
robot, a host sending CMD_WHEELS at 20 Hz): a relative figure for this machine, not the board's loop time.
frames_per_s is the telemetry the host received, per message type: both runtimes must match.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections import Counter
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "protocol"), str(ROOT / "tests")]

from assistloc_host.emulator.board import EmulatedBoard  # noqa: E402
from assistloc_host.emulator.robot_model import SimpleRobot  # noqa: E402
from emulator_host import Host  # noqa: E402
from mp_device import run_device, steady_state_loop  # noqa: E402


RUNTIMES = ("micropython", "circuitpython")


def micropython_alloc(iterations: int, runtime: str) -> dict:
    r = run_device(steady_state_loop(iterations, runtime))
    if r["errors"]:
        raise RuntimeError(f"firmware config errors under MicroPython: {r['errors']}")
    return {"alloc_bytes": r["alloc"], "iterations": iterations, "alloc_per_iter": r["alloc"] / iterations,
            "frames_sent": r["frames"]}


def emulator_loop(seconds: float, runtime: str) -> dict:
    host = Host(EmulatedBoard(SimpleRobot(), runtime=runtime), slice_s=0.01)
    try:
        host.run(0.5)
        host.board.reset_loop_stats()
        wall0 = time.perf_counter()
        msgs = host.run(seconds, every=0.05, name="CMD_WHEELS", left=5.0, right=4.0, timeout_ms=0)
        wall = time.perf_counter() - wall0
        stats = host.board.loop_stats()
        if host.board.crash:
            raise RuntimeError(f"emulated firmware crashed:\n{host.board.crash}")
        return {"loop_us_mean": stats["loop_us_mean"], "loop_us_max": stats["loop_us_max"],
                "iterations": stats["steps"], "emulated_s": seconds, "realtime_factor": seconds / wall,
                "host_rx_bad": host.decoder.rejected,
                "frames_per_s": {k: v / seconds for k, v in sorted(Counter(m.name for m in msgs).items())}}
    finally:
        host.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--iterations", type=int, default=5000, help="MicroPython loop iterations measured")
    ap.add_argument("--seconds", type=float, default=20.0, help="emulated seconds for the loop-time run")
    args = ap.parse_args(argv)
    out: dict = {"python": platform.python_version(), "machine": platform.machine()}
    for runtime in RUNTIMES:
        mp = micropython_alloc(args.iterations, runtime)
        emu = emulator_loop(args.seconds, runtime)
        out[runtime] = {"alloc_per_iter": mp["alloc_per_iter"], "loop_us_max": emu["loop_us_max"],
                        "loop_us_mean": emu["loop_us_mean"], "micropython": mp, "emulator": emu}
        print(f"{runtime:13s} alloc_per_iter {mp['alloc_per_iter']:.3f} B ({mp['alloc_bytes']} B in "
              f"{mp['iterations']} iterations, MicroPython 1.27 wasm)")
        print(f"{runtime:13s} emulator loop  mean {emu['loop_us_mean']:.1f} us, max {emu['loop_us_max']:.1f} us over "
              f"{emu['iterations']} iterations; {emu['realtime_factor']:.1f}x real time")
        print(f"{runtime:13s} frames/s " + ", ".join(f"{k} {v:.1f}" for k, v in emu["frames_per_s"].items()))
    # The MicroPython figures stay at the top level, as before this script measured both runtimes.
    for key in ("alloc_per_iter", "loop_us_max", "loop_us_mean"):
        out[key] = out["micropython"][key]
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
