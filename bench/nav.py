"""Navigation figures on the thesis maze: planner time per query, path quality, controller cost per step.

    python bench/nav.py --json bench/out/nav.json

plan_ms: A* + line-of-sight shortcutting on the maze rasterised at each resolution, inflated by a 0.15 m robot
radius + 0.1 m padding, for the thesis client legs and two long cross-maze queries (median and max over repeats).
costmap_ms: building the inflated costmap. run_*: the thesis client waypoints driven by the Navigator on a
unicycle (50 Hz, no lidar) with each controller: sim time to finish, max path curvature, wall time per step.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "protocol")]

from assistloc_host.nav.costmap import Costmap  # noqa: E402
from assistloc_host.nav.go_to_point import GoToPoint  # noqa: E402
from assistloc_host.nav.navigator import Navigator, NavigatorConfig  # noqa: E402
from assistloc_host.nav.occupancy import OccupancyMap  # noqa: E402
from assistloc_host.nav.planner import GlobalPlanner  # noqa: E402
from assistloc_host.nav.pure_pursuit import PurePursuit  # noqa: E402
from assistloc_host.sim.world import MAZE_CSV, World  # noqa: E402

MAZE = MAZE_CSV  # the copy shipped with the simulator
CLIENT = [(-1.0, -1.0), (0, 0), (0, 3), (2, 3), (4, 4), (6, 3), (6, -2), (4.5, -3)]
LONG = [((-2.5, -4.5), (6.5, 4.5)), ((0.0, 0.0), (6.2, -3.5))]


def planner_figures(world: World, resolution: float, repeats: int) -> dict:
    occupied, origin = world.rasterize(resolution)
    occupancy = OccupancyMap.from_occupied(occupied, resolution, origin)
    cfg = NavigatorConfig()
    t0 = time.perf_counter()
    costmap = Costmap(occupancy, cfg.robot_radius, cfg.padding)
    costmap_ms = (time.perf_counter() - t0) * 1e3
    planner = GlobalPlanner(costmap)
    queries = list(zip(CLIENT, CLIENT[1:])) + LONG
    times, lengths, vertices = [], [], []
    for a, b in queries:
        best = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            path = planner.plan(a, b)
            best.append((time.perf_counter() - t0) * 1e3)
        times.append(statistics.median(best))
        lengths.append(sum(math.dist(p, q) for p, q in zip(path, path[1:])))
        vertices.append(len(path))
    return {"resolution": resolution, "grid": list(occupied.shape), "costmap_ms": round(costmap_ms, 2),
            "plan_ms_median": round(statistics.median(times), 2), "plan_ms_max": round(max(times), 2),
            "plan_ms_long": [round(t, 2) for t in times[-len(LONG):]],
            "path_length_m": round(sum(lengths[:len(CLIENT) - 1]), 3), "vertices_max": max(vertices)}


def drive(world: World, controller, dt: float = 0.02) -> dict:
    occupied, origin = world.rasterize(0.05)
    nav = Navigator(controller=controller, occupancy=OccupancyMap.from_occupied(occupied, 0.05, origin))
    nav.set_goals(CLIENT[1:])
    x, y, yaw = -1.0, -1.0, 0.0
    xy, t, steps = [(x, y)], 0.0, 0
    t0 = time.perf_counter()
    while t < 200.0 and not (nav.progress.state == "done" and controller.done):
        v, w = nav.update(t, (x, y, yaw))
        x, y, yaw = x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw + w * dt
        xy.append((x, y))
        t += dt
        steps += 1
    wall = time.perf_counter() - t0
    p = np.array(xy)
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(s) > 0])
    grid = np.arange(0.0, s[-1], 0.02)
    rx, ry = np.interp(grid, s[keep], p[keep, 0]), np.interp(grid, s[keep], p[keep, 1])
    heading = np.arctan2(np.diff(ry), np.diff(rx))
    curvature = np.abs((np.diff(heading) + math.pi) % (2 * math.pi) - math.pi) / 0.02
    return {"state": nav.progress.state, "sim_s": round(t, 2), "max_curvature": round(float(curvature.max()), 2),
            "min_clearance_m": round(float(world.clearance(p[:, 0], p[:, 1]).min()), 3),
            "us_per_step": round(wall / max(steps, 1) * 1e6, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    world = World.from_csv(MAZE)
    out = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
           "planner": [planner_figures(world, r, args.repeats) for r in (0.05, 0.025)],
           "run_pure_pursuit": drive(world, PurePursuit()),
           "run_go_to_point": drive(world, GoToPoint.client())}
    print(json.dumps(out, indent=2))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
