"""SLAM benchmark: milliseconds per scan (360 and 1,450 points, map updates included) and the simulated ATE.

    PYTHONPATH=host:protocol .venv/bin/python bench/slam.py --json OUT

Runs the lead robot's thesis-maze route (square twice, then the maze) with drifting odometry and the RPLidar A1
model at 5.5 Hz; every scan goes through Slam.process, which updates the map and closes loops when due.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import MAZE_CSV, MAZE_LEAD_ROUTE, MAZE_LEAD_SQUARE, World
from assistloc_host.slam.evaluation import ate_rmse, map_iou, simulate
from assistloc_host.slam.mapper import Slam, SlamConfig



def timed_run(world: World, route, points: int, seed: int) -> tuple[Slam, object, np.ndarray, np.ndarray]:
    run = simulate(world, route, RPLidarA1Model(world, np.random.default_rng(seed), points_per_rev=points))
    slam = Slam(SlamConfig())
    ms, updated = [], []
    next_odom = 0.0
    for rev in run.revolutions:
        t_scan = float(rev.times[-1])
        while next_odom < t_scan:
            slam.add_odometry(next_odom, run.odom_at(next_odom)[0])
            next_odom += 0.05
        odom = run.odom_at(t_scan)[0]
        t0 = time.perf_counter()
        res = slam.process(t_scan, rev, odom)
        ms.append((time.perf_counter() - t0) * 1e3)
        updated.append(res.map_updated)
    return slam, run, np.array(ms), np.array(updated)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    world = World.from_csv(MAZE_CSV)

    slam, run, ms, upd = timed_run(world, MAZE_LEAD_ROUTE, 360, args.seed)
    ate, yaw = ate_rmse(slam.trajectory(corrected=False), run)
    out = {
        "machine": platform.processor() or platform.machine(),
        "scans": int(len(ms)),
        "scan_ms_median": float(np.median(ms)),
        "scan_ms_p95": float(np.percentile(ms, 95)),
        "scan_ms_mean": float(ms.mean()),
        "update_scan_ms_median": float(np.median(ms[upd])) if upd.any() else None,
        "match_only_scan_ms_median": float(np.median(ms[~upd])) if (~upd).any() else None,
        "map_updates": int(upd.sum()),
        "loop_closures": slam.loop_closures,
        "map_rebuilds": slam.rebuilds,
        "ate_rmse_m": ate,
        "yaw_rmse_deg": math.degrees(yaw),
        "map_iou": map_iou(slam.grid, world, run),
    }
    slam, run, ms, upd = timed_run(world, MAZE_LEAD_SQUARE, 1450, args.seed)
    out.update({
        "scans1450": int(len(ms)),
        "scan1450_ms_median": float(np.median(ms)),
        "scan1450_ms_p95": float(np.percentile(ms, 95)),
        "ate1450_rmse_m": ate_rmse(slam.trajectory(corrected=False), run)[0],
    })
    for k, v in out.items():
        print(f"{k:26s} {v:.4g}" if isinstance(v, float) else f"{k:26s} {v}")
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
