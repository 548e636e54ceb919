"""SLAM in the warehouse aisles: the warehouse-long scenario's lead route with the RPLidar A1 model, ATE and map IoU.

    PYTHONPATH=host:protocol .venv/bin/python bench/slam_warehouse.py [--seed 1 --seed 2 ...] [--json OUT]

The scenario's world, the lead's start, route and lidar parameters; the drive and its odometry errors are
`slam/evaluation.py`'s (the same as the maze bench). ATE is the online estimate against the ground truth without
alignment (map and world share the start pose), as in the maze bench; `seed` is the lidar noise seed.

The stated covariance against the online error, per scan, for the match covariance (`SlamResult.covariance`, what
the lead's fusion takes) and the propagated one (`SlamResult.propagated_covariance`): the position NEES mean (2 if
honest), and along x (the aisles' direction) the error's RMS over the stated sigma's (z RMS, 1 if honest) and the
share of scans beyond 2 sigma (5 % if honest).
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from dataclasses import asdict
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.scenario import load_scenario
from assistloc_host.slam.evaluation import ate_rmse, map_iou, simulate
from assistloc_host.slam.mapper import Slam, SlamConfig


def run(seed: int) -> dict:
    sc = load_scenario("warehouse-long")
    lead = sc.robot("lead")
    lidar = RPLidarA1Model(sc.world, np.random.default_rng(seed), **asdict(lead.lidar))
    sim = simulate(sc.world, lead.route.waypoints, lidar, start=lead.start)
    slam = Slam(SlamConfig(laser_pose=lead.lidar.mount))
    ms, next_odom, rows = [], 0.0, []
    for rev in sim.revolutions:
        t_scan = float(rev.times[-1])
        while next_odom < t_scan:
            slam.add_odometry(next_odom, sim.odom_at(next_odom)[0])
            next_odom += 0.05
        c0 = time.process_time()
        res = slam.process(t_scan, rev, sim.odom_at(t_scan)[0])
        ms.append((time.process_time() - c0) * 1e3)
        rows.append((t_scan, res.pose[:2], res.covariance[:2, :2], res.propagated_covariance[:2, :2]))
    truth = sim.truth_at(np.array([r[0] for r in rows]))[:, :2]
    err = np.array([r[1] for r in rows]) - truth
    stated = {}
    for name, k in (("match", 2), ("propagated", 3)):
        cov = np.array([r[k] for r in rows]) + 1e-12 * np.eye(2)
        nees = np.einsum("ki,kij,kj->k", err, np.linalg.inv(cov), err)
        zx = err[:, 0] / np.sqrt(cov[:, 0, 0])
        stated[name] = {"nees_mean": round(float(nees.mean()), 2), "x_sigma_median_m": round(float(np.median(
            np.sqrt(cov[:, 0, 0]))), 4), "x_z_rms": round(float(np.sqrt(np.mean(zx ** 2))), 2),
            "x_beyond_2sigma": round(float(np.mean(np.abs(zx) > 2)), 3)}
    ate, yaw = ate_rmse(slam.trajectory(corrected=False), sim)
    return {"seed": seed, "scans": len(ms), "ate_m": round(ate, 4), "yaw_rmse_deg": round(math.degrees(yaw), 3),
            "ate_corrected_m": round(ate_rmse(slam.trajectory(corrected=True), sim)[0], 4),
            "map_iou": round(float(map_iou(slam.grid, sc.world, sim)), 4), "loop_closures": slam.loop_closures,
            "cpu_ms_per_scan_median": round(float(np.median(ms)), 2),
            "x_err_rms_m": round(float(np.sqrt(np.mean(err[:, 0] ** 2))), 4), "stated": stated}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, action="append", help="lidar noise seed (repeatable; default 1, 2, 3)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    results = []
    for seed in args.seed or [1, 2, 3]:
        results.append(run(seed))
        print(results[-1])
    if args.json:
        write_json(args.json, {"machine": platform.processor() or platform.machine(), "runs": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
