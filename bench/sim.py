"""Simulator figures: lidar scans per second (360 beams, thesis-maze) and lockstep speed-up over real time.

    PYTHONPATH=host:protocol .venv/bin/python bench/sim.py --json OUT

lidar_scans_per_s: whole revolutions produced by the emulated RPLidar (ray casting, noise, node encoding) for a
robot moving through the maze. speedup: sim seconds per wall second of a lockstep thesis-maze run with both
robots, their emulated boards (when the emulator is installed), the route drivers and the lead's lidar scanning
into an in-process line (emulator://lead-lidar, as the lockstep experiment reads it) that a consumer drains.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np
import serial

ROOT = Path(__file__).resolve().parent.parent
for sub in ("host", "protocol"):
    sys.path.insert(0, str(ROOT / sub))

from assistloc_host.sim.lidar_device import RPLidarA1Device  # noqa: E402
from assistloc_host.sim.lidar_model import RPLidarA1Model  # noqa: E402
from assistloc_host.sim.runner import Simulation  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402


def lidar_scans_per_s(seconds: float) -> tuple[float, float]:
    """(per wall second, per CPU second of this process)."""
    sc = load_scenario("thesis-maze")
    model = RPLidarA1Model(sc.world, np.random.default_rng(1), points_per_rev=360)

    def pose_at(t):
        t = np.asarray(t, float)
        return 0.25 * np.mod(t, 8.0), 0.5 * np.sin(t), 0.4 * t

    device = RPLidarA1Device(model, pose_at, spin_up=0.0)
    device.receive(b"\xa5\x20", 0.0)
    t, wall0, cpu0 = 0.0, time.perf_counter(), time.process_time()
    nbytes = 0
    while time.perf_counter() - wall0 < seconds:
        t += 0.1
        nbytes += len(device.produce(t))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    assert nbytes > 0
    return (device.revolutions - 1) / wall, (device.revolutions - 1) / cpu


def lockstep_speedup(sim_seconds: float) -> tuple[float, float, bool]:
    """(sim s per wall s, sim s per CPU s of this process, with boards). Everything runs in this one thread, so
    the CPU figure is what an unloaded machine would give; the wall figure includes other processes' load."""
    try:
        sim = Simulation.from_name("thesis-maze", boards=True, transport="inprocess", lidar="inprocess",
                                   skip_idle=True)  # as the lockstep experiment runs its boards
        boards = True
    except RuntimeError:
        sim = Simulation.from_name("thesis-maze", boards=False, lidar="inprocess")
        boards = False
    with sim:
        lidar = serial.serial_for_url(sim.paths()["lead"]["lidar"], 115200, timeout=0)
        lidar.write(b"\xa5\x20")  # the lead's lidar scans and a consumer drains it, as the lead agent would
        received = [0]

        def drain(t: float) -> None:
            received[0] += len(lidar.read(lidar.in_waiting or 1))

        sim.add_consumer(drain)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        sim.run_for(sim_seconds)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        lidar.close()
        assert received[0] > 5 * 1900 * sim_seconds * 0.9, received
    return sim_seconds / wall, sim_seconds / cpu, boards


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--lidar-seconds", type=float, default=3.0, help="wall time for the lidar figure")
    ap.add_argument("--sim-seconds", type=float, default=30.0, help="sim time for the speed-up figure")
    args = ap.parse_args(argv)
    scans, scans_cpu = lidar_scans_per_s(args.lidar_seconds)
    speedup, speedup_cpu, boards = lockstep_speedup(args.sim_seconds)
    out = {"lidar_scans_per_s": round(scans, 1), "lidar_scans_per_cpu_s": round(scans_cpu, 1),
           "lidar_scans_goal": 200,
           "speedup": round(speedup, 2), "speedup_cpu": round(speedup_cpu, 2), "speedup_goal": 10,
           "speedup_with_emulated_boards": boards, "robots": 2, "sim_seconds": args.sim_seconds,
           "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(json.dumps(out, indent=2))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
