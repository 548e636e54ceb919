"""SLAM on real lidar logs: every Radish log in ../shared/data/carmen/, its poses replaced by a drifting odometry.

    PYTHONPATH=host:protocol .venv/bin/python bench/slam_real.py [--json bench/out/slam_real.json] [--only intel]
        [--judge]

Per log: `../shared/tools/carmen_bench.py degrade` (seed 7) writes the degraded log and the reference poses, the log
goes through the same path as `assistloc slam --carmen` (run_log), and `carmen_bench.py score` scores the corrected
trajectory (by timestamp; a log whose stamps cannot order its scans, `carmen.check_stamps`, by scan order: the t
of the reference, the trajectory and the odometry rewritten to the scan index first, "scored_by": "scan_index").
Also scored: the degraded odometry itself (the floor any SLAM must beat), and how wrong the map is
against the reference, independent of the SLAM's own verdict (map_error: the worst relative pose error of a 10 m
stretch and of a revisit, evaluation.map_error). Milliseconds per scan are wall
time of Slam.process on this machine (inflated when other work shares the CPU) and, as cpu_ms_*, the process's CPU
time for it (the fairer figure on a shared machine). With --judge, the reference's and the SLAM's relative poses are
also compared with pairwise ICP of the raw scans (bench/slam_judge.py: how much of the error is the reference's).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from assistloc_host.commands.slam import run_log
from assistloc_host.slam.carmen import check_stamps
from assistloc_host.slam.evaluation import map_error
from slam_judge import judge

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / ".." / "shared" / "data" / "carmen"
TOOL = ROOT / ".." / "shared" / "tools" / "carmen_bench.py"


def score(ref: Path, traj: Path) -> dict:
    out = subprocess.run([sys.executable, str(TOOL), "score", str(ref), str(traj)], capture_output=True, text=True)
    return json.loads(out.stdout)


def write_csv(path: Path, rows) -> None:
    with path.open("w") as f:
        f.write("t,x,y,yaw\n")
        for t, x, y, yaw in rows:
            f.write(f"{t:.6f},{x:.6f},{y:.6f},{yaw:.6f}\n")


def by_scan_index(rows: np.ndarray) -> np.ndarray:
    """The (t, x, y, yaw) rows with t replaced by the row's index: scan order in place of unusable stamps."""
    out = np.array(rows, float)
    out[:, 0] = np.arange(len(out))
    return out


def bench_log(gz: Path, work: Path, seed: int, with_judge: bool = False, refine_closures: bool = False) -> dict:
    name = gz.name.removesuffix(".log.gz").removesuffix("-corrected")
    log, ref = work / f"{name}.log", work / f"{name}.ref.csv"
    subprocess.run([sys.executable, str(TOOL), "degrade", str(gz), str(log), str(ref), "--seed", str(seed)],
                   check=True)
    slam, ms, cpu, _, refine_cpu = run_log(log, refine_closures=refine_closures)
    ref_rows = np.loadtxt(ref, delimiter=",", skiprows=1, ndmin=2)
    traj_rows = slam.trajectory(corrected=True)
    odo_rows = np.array([[float(v) for v in ln.split()[1:4]] + [float(ln.split()[7])]
                         for ln in log.read_text().splitlines() if ln.startswith("ODOM")])[:, [3, 0, 1, 2]]
    by_index = not check_stamps(ref_rows[:, 0]).usable
    if by_index:  # degrade writes one ODOM line per scan; the SLAM one trajectory row per scan
        if not len(ref_rows) == len(traj_rows) == len(odo_rows):
            raise SystemExit(f"{name}: cannot score by scan order: {len(ref_rows)} reference poses, "
                             f"{len(traj_rows)} trajectory rows, {len(odo_rows)} odometry poses")
        ref = work / f"{name}.ref-index.csv"
        write_csv(ref, by_scan_index(ref_rows))
        traj_rows, odo_rows = by_scan_index(traj_rows), by_scan_index(odo_rows)
    traj, odo = work / f"{name}.traj.csv", work / f"{name}.odom.csv"
    write_csv(traj, traj_rows)
    write_csv(odo, odo_rows)
    s, o = score(ref, traj), score(ref, odo)
    truth = map_error(np.loadtxt(ref, delimiter=",", skiprows=1, ndmin=2), traj_rows)
    slam.finish()
    c0 = time.process_time()
    verified = slam.verification().verified  # the graph vouches for every place a revisit may be (once, cached)
    verification_cpu = time.process_time() - c0
    consistent, detail = slam.consistency()
    ms_a, cpu_a = np.array(ms), np.array(cpu)
    extra = judge(log, ref_rows, slam.trajectory()) if with_judge else {}
    return {
        "log": name,
        "scans": len(ms),
        "ate_m": s["ate_m"], "rel_trans_m": s["rel_trans_m"], "rel_rot_deg": s["rel_rot_deg"],
        "odometry_ate_m": o["ate_m"],
        "scored_by": "scan_index" if by_index else "timestamp",
        "ms_per_scan_median": round(float(np.median(ms_a)), 2),
        "ms_per_scan_p95": round(float(np.percentile(ms_a, 95)), 2),
        "ms_per_scan_max": round(float(ms_a.max()), 1),
        "cpu_ms_per_scan_median": round(float(np.median(cpu_a)), 2),
        "cpu_ms_per_scan_p95": round(float(np.percentile(cpu_a, 95)), 2),
        "cpu_ms_per_scan_max": round(float(cpu_a.max()), 1),
        # once, after the last scan (Slam.refine_closures, Slam.refine_final_submaps where the config asks for it)
        "closure_refinement_cpu_s": round(refine_cpu, 2),
        "final_map_edges": slam.final_map_edges, "final_map_edges_kept": slam.final_map_edges_kept,
        "loop_closures_accepted": slam.loop_closures_accepted,
        "loop_closures_rejected": slam.loop_closures_rejected,
        "matches_rejected": slam.rejections,
        "map_rebuilds": slam.rebuilds,
        "consistent": consistent,
        "consistency_detail": slam.consistency_statistics(),
        "verified": verified,  # its reason and worst pair: consistency_detail["verification"]
        "verification_cpu_s": round(verification_cpu, 3),
        "map_error": truth,  # the worst local and revisit relative pose error against the reference (the truth)
        **extra,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "out" / "slam_real.json")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--only", action="append", help="log name prefix to run (default: every log)")
    ap.add_argument("--judge", action="store_true", help="also compare with pairwise ICP (minutes per log)")
    ap.add_argument("--refine-closures", action="store_true",
                    help="refine the closures on the optimised graph after the last scan (assistloc slam's option)")
    ap.add_argument("--data", type=Path, default=DATA,
                    help="folder of corrected CARMEN logs (*.log.gz) to run (default: ../shared/data/carmen)")
    args = ap.parse_args()
    logs = sorted(args.data.glob("*.log.gz"))
    if not logs:
        ap.error(f"no *.log.gz in {args.data}")
    if args.only:
        logs = [g for g in logs if any(g.name.startswith(o) for o in args.only)]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for gz in logs:
            r = bench_log(gz, Path(tmp), args.seed, args.judge, args.refine_closures)
            results.append(r)
            print(json.dumps(r))
    out = {"machine": platform.processor() or platform.machine(), "seed": args.seed, "logs": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
