"""`assistloc slam --carmen LOG --out DIR`: offline SLAM on a CARMEN log -> map.pgm, map.yaml, trajectory.csv."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from assistloc_host.slam.carmen import CarmenFormatError, CarmenOdometry, read_log
from assistloc_host.slam.map_io import save_map
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.scan import Scan

HELP = "offline SLAM on a CARMEN log (ODOM + FLASER/ROBOTLASER1): writes map.pgm, map.yaml, trajectory.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--carmen", type=Path, required=True, metavar="LOG", help="CARMEN log file")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (created)")
    parser.add_argument("--resolution", type=float, default=0.05, help="map cell size in metres (default 0.05)")
    parser.add_argument("--max-range", type=float, default=20.0,
                        help="readings at or beyond this are no returns (m, default 20)")
    parser.add_argument("--no-loop-closure", action="store_true", help="scan-to-map matching only")


def run(args: argparse.Namespace) -> int:
    if args.resolution <= 0 or args.max_range <= 0:
        print("assistloc slam: --resolution and --max-range must be > 0", file=sys.stderr)
        return 2
    slam: Slam | None = None
    scans = 0
    try:
        for rec in read_log(args.carmen, args.max_range):
            if isinstance(rec, CarmenOdometry):
                if slam is not None:
                    slam.add_odometry(rec.t, rec.pose)
                continue
            if slam is None:
                slam = Slam(SlamConfig(resolution=args.resolution, max_range=args.max_range,
                                       map_max_range=min(6.0, args.max_range),
                                       match_max_range=min(5.0, args.max_range),
                                       laser_pose=tuple(float(v) for v in rec.laser_pose),
                                       loop_closure=not args.no_loop_closure))
            slam.process(Scan(rec.angles, rec.ranges), rec.odom_pose, rec.t)
            scans += 1
    except CarmenFormatError as exc:
        print(f"assistloc slam: {exc}", file=sys.stderr)
        return 2
    if slam is None:
        print(f"assistloc slam: {args.carmen}: no FLASER or ROBOTLASER1 lines", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    save_map(slam.grid, args.out / "map.yaml")
    traj = slam.trajectory(corrected=True)
    with (args.out / "trajectory.csv").open("w") as f:
        f.write("t,x,y,yaw\n")
        for t, x, y, yaw in traj:
            f.write(f"{t:.6f},{x:.4f},{y:.4f},{yaw:.5f}\n")
    print(f"{scans} scans, {len(slam.keyframes)} keyframes, {slam.loop_closures} loop closures -> {args.out}")
    return 0
