"""`assistloc slam --carmen LOG --out DIR`: offline SLAM on a CARMEN log -> map.pgm, map.yaml, trajectory.csv,
trajectory.tum (TUM format, read by evo_ape / evo_rpe) and slam.log (the run's summary and warnings)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from assistloc_host.slam.carmen import CarmenFormatError, CarmenLog, CarmenOdometry, carmen_config, load_log
from assistloc_host.slam.grid import MapTooLargeError
from assistloc_host.slam.map_io import save_map
from assistloc_host.slam.mapper import Slam
from assistloc_host.slam.scan import Scan

HELP = ("offline SLAM on a CARMEN log (ODOM + FLASER/ROBOTLASER1): writes map.pgm, map.yaml, trajectory.csv, "
        "trajectory.tum, slam.log")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--carmen", type=Path, required=True, metavar="LOG", help="CARMEN log file")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output folder (created; an existing folder's map and trajectory files are replaced)")
    parser.add_argument("--resolution", type=float, default=0.05, help="map cell size in metres (default 0.05)")
    parser.add_argument("--max-range", type=float, default=20.0,
                        help="readings at or beyond this are no returns (m, default 20)")
    parser.add_argument("--no-loop-closure", action="store_true", help="scan-to-map matching only")
    parser.add_argument("--refine-closures", action="store_true",
                        help="re-match every closure on the optimised graph after the last scan (measured mixed on "
                             "the validation logs, docs/slam.md: off by default)")


def write_tum(path: Path, traj: np.ndarray, comment: str | None = None) -> None:
    """TUM trajectory: `t x y z qx qy qz qw` per pose, z = 0 and the yaw as a rotation about z ('#' comment first)."""
    with path.open("w") as f:
        if comment:
            f.write(f"# {comment}\n")
        for t, x, y, yaw in traj:
            f.write(f"{t:.6f} {x:.4f} {y:.4f} 0 0 0 {math.sin(yaw / 2):.6f} {math.cos(yaw / 2):.6f}\n")


def _out_dir(out: Path) -> str | None:
    """An error message if `out` cannot be the output folder."""
    if out.exists() and not out.is_dir():
        return f"--out {out} exists and is not a folder"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"--out {out}: cannot create ({exc.strerror})"
    return None


def run_log(path: Path, resolution: float = 0.05, max_range: float = 20.0, loop_closure: bool = True,
            refine_closures: bool = False) -> tuple[Slam | None, list[float], list[float], CarmenLog, float]:
    """SLAM over a CARMEN log; returns the Slam (None without laser lines), the wall and CPU milliseconds each
    scan took (on a shared machine the CPU time is the fairer figure), the log as read (its stamp check) and the
    CPU seconds of the refinements after the last scan (Slam.refine_closures, then, where the config asks for it,
    Slam.refine_final_submaps; 0 when neither runs)."""
    slam: Slam | None = None
    ms: list[float] = []
    cpu: list[float] = []
    log = load_log(path, max_range)
    for rec in log.records:
        if isinstance(rec, CarmenOdometry):
            if slam is not None and not log.by_index:  # a retimed log's ODOM stamps order nothing
                slam.add_odometry(rec.t, rec.pose)
            continue
        if slam is None:
            slam = Slam(carmen_config(max_range, resolution, rec.laser_pose, loop_closure))
        t0, c0 = time.perf_counter(), time.process_time()
        slam.process(rec.t, Scan(rec.angles, rec.ranges), rec.odom_pose)
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    refine_cpu = 0.0
    c0 = time.process_time()
    if slam is not None and loop_closure and refine_closures:
        slam.refine_closures()
    if slam is not None and slam.config.final_submap_nodes:
        slam.refine_final_submaps()
    refine_cpu = time.process_time() - c0
    return slam, ms, cpu, log, refine_cpu


def run(args: argparse.Namespace) -> int:
    if not (args.resolution > 0 and args.max_range > 0):
        print("assistloc slam: --resolution and --max-range must be > 0", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():  # before the run, not after minutes of SLAM
        print(f"assistloc slam: --out {args.out} exists and is not a folder", file=sys.stderr)
        return 2
    try:
        slam, ms, _, log, refine_cpu = run_log(args.carmen, args.resolution, args.max_range, not args.no_loop_closure,
                                               args.refine_closures)
    except (CarmenFormatError, MapTooLargeError) as exc:
        print(f"assistloc slam: {exc}", file=sys.stderr)
        return 2
    scans = len(ms)
    if slam is None:
        print(f"assistloc slam: {args.carmen}: no FLASER or ROBOTLASER1 lines", file=sys.stderr)
        return 2
    err = _out_dir(args.out)
    if err:
        print(f"assistloc slam: {err}", file=sys.stderr)
        return 2
    save_map(slam.grid, args.out / "map.yaml")
    traj = slam.trajectory(corrected=True)
    retimed = "t is the scan index: the log's timestamps are unusable" if log.by_index else None
    with (args.out / "trajectory.csv").open("w") as f:
        if retimed:
            f.write(f"# {retimed}\n")
        f.write("t,x,y,yaw\n")
        for t, x, y, yaw in traj:
            f.write(f"{t:.6f},{x:.4f},{y:.4f},{yaw:.5f}\n")
    write_tum(args.out / "trajectory.tum", traj, retimed)
    consistent, detail = slam.consistency()
    verification = slam.verification()
    refined = f" (refined after the last scan in {refine_cpu:.1f} s CPU)" if args.refine_closures else ""
    summary = (f"{scans} scans, {len(slam.keyframes)} keyframes, {slam.loop_closures_accepted} loop closures"
               f"{refined}, {slam.rejections} matches rejected against odometry -> {args.out}")
    lines = [f"log: {args.carmen}", summary, detail, verification.message()]
    stamps = log.stamp_warning()
    if stamps:
        lines.append(f"WARNING: {stamps}")
        print(f"assistloc slam: {lines[-1]}", file=sys.stderr)
    warnings = []
    if not consistent:
        warnings.append("WARNING: the pose graph is inconsistent (its loop closures disagree); the map may be wrong "
                        "(bent or rotated) and should not be used as a reference")
    if not verification.verified:
        warnings.append(f"WARNING: the map is unverified where the pose graph cannot vouch for it: "
                        f"{verification.message().removeprefix('map unverified: ')}; overlapping or duplicated "
                        f"parts there cannot be trusted")
    (args.out / "slam.log").write_text("\n".join(lines + warnings) + "\n")
    print(summary)
    print(detail)
    print(verification.message())
    for w in warnings:
        print(f"assistloc slam: {w}", file=sys.stderr)
    return 0
