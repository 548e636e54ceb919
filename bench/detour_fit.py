#!/usr/bin/env python3
"""What the range-error map's detour mean (ranging.detour_mean) costs a client: the prior's fit when an occupancy
map arrives, and the first and the cached lookup of a (beacon, cell).

The case is warehouse-long's: a capture of bench/range_replay.py (`--capture FILE`: a client's received cells and
occupancy map), or by default the scenario's world rasterised at the lidar map's 0.05 m and the lead's route
driven once, each beacon's error the detour over 2.5 m obstacles plus 0.06 m noise, one sample per beacon every
0.12 m (0.25 m/s, six beacons at 80 ms) within the 12 m range gate. Figures:
- fit_plain_cpu_s: `fit_prior` without a physical mean (what a client refits when tiles arrive);
- fit_detour_cpu_s: `use_physical_mean(DetourMean(...))` (what `RobotAgent.use_map` does with a map version);
- refit_same_cpu_s / refit_changed_cpu_s: the next version of the map, unchanged / with one new 0.4 m obstacle at
  --box (default warehouse-long's upper-middle aisle; the lead offers its map every 10 s while it maps), the
  previous mean handed on where the code takes it; each the least over --repeat runs;
- first_lookup_ms: `values` and `variances` of one (beacon, cell) with cold caches (random floor cells, every
  beacon); cached_lookup_us: the same again; correction_first_us / correction_cached_us: `correction` at 20,000 random
  floor points after the fit (tiles built), first pass and again.
CPU time of this process (BLAS pinned to one thread). Prints the figures; --json OUT writes them.

usage: PYTHONPATH=host:protocol nice -n 10 .venv/bin/python bench/detour_fit.py [--capture FILE [--robot ID]]
       [--box X Y] [--repeat N] [--json OUT] [--dump NPZ]
"""
from __future__ import annotations

import argparse
import inspect
import math
import os
import pickle
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _json_out import write_json  # noqa: E402

from assistloc_host.nav.occupancy import OccupancyMap  # noqa: E402
from assistloc_host.ranging.detour_mean import DetourMean  # noqa: E402
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402

LIDAR_RES = 0.05  # m: the lead's SLAM grid
RANGE_SIGMA = 0.06  # m: warehouse-long's [got] sigma
RANGE_GATE = 12.0  # m: its range gate's far end
SAMPLE_STEP = 0.12  # m between two pings of one beacon: 0.25 m/s x 6 beacons x 80 ms
TRUE_HEIGHT = 2.5  # m: its shelves


def synthetic_case(seed: int = 1) -> tuple[OccupancyMap, dict, float, dict]:
    """warehouse-long's occupancy grid, beacons, receiver height and the lead's cells from one drive of its route."""
    sc = load_scenario("warehouse-long")
    occupied, origin = sc.world.rasterize(LIDAR_RES)
    occ = OccupancyMap.from_occupied(occupied, LIDAR_RES, origin)
    beacons = {str(b.id): (b.x, b.y, b.z) for b in sc.beacons}
    lead = sc.robot("lead")
    zr = lead.receiver_offset[2]
    truth = DetourMean(occ, beacons, zr)
    route = [tuple(lead.start[:2])] + [tuple(p) for p in lead.route.waypoints]
    rng = np.random.default_rng(seed)
    emap = RangeErrorMap()
    t = 0.0
    for (x0, y0), (x1, y1) in zip(route, route[1:]):
        n = max(1, round(math.hypot(x1 - x0, y1 - y0) / SAMPLE_STEP))
        for k in range(n):
            x, y = x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n
            for b, (bx, by, bz) in beacons.items():
                if math.hypot(math.hypot(bx - x, by - y), bz - zr) > RANGE_GATE:
                    continue
                e = truth.excess(b, x, y, TRUE_HEIGHT) + rng.normal(0.0, RANGE_SIGMA)
                emap.add_error(b, t, x, y, e, RANGE_SIGMA ** 2)
            t += 0.48
    cells = {b: {k: c.as_tuple() for k, c in cs.items()} for b, cs in emap.cells.items()}
    return occ, beacons, zr, cells


def captured_case(path: str, robot: str) -> tuple[OccupancyMap, dict, float, dict]:
    with open(path, "rb") as fh:
        d = pickle.load(fh)
    r = d["robots"][robot]
    if r.get("occupancy") is None:
        raise SystemExit(f"{path}: client {robot} received no occupancy map (captured with --no-occupancy?)")
    data, res, origin = r["occupancy"]
    sc = load_scenario(d["scenario"])
    beacons = {str(b.id): (b.x, b.y, b.z) for b in sc.beacons}
    return OccupancyMap(np.asarray(data), res, tuple(origin)), beacons, r["receiver_offset"][2], r["range_cells"]


def cpu(fn) -> tuple[float, object]:
    t0 = time.process_time()
    out = fn()
    return time.process_time() - t0, out


def new_mean(occ: OccupancyMap, beacons: dict, zr: float, previous: DetourMean | None) -> DetourMean:
    """A DetourMean as `RobotAgent.use_map` builds it, handed the previous one where the code takes it."""
    if previous is not None and "previous" in inspect.signature(DetourMean).parameters:
        return DetourMean(occ, beacons, zr, previous=previous)
    return DetourMean(occ, beacons, zr)


def fitted(rmap: RangeErrorMap, occ: OccupancyMap, beacons: dict, zr: float, previous: DetourMean | None
           ) -> DetourMean:
    """What `RobotAgent.use_map` does with a version of the map: the mean built and the prior refitted to it."""
    detour = new_mean(occ, beacons, zr, previous)
    rmap.use_physical_mean(detour)
    return detour


def with_box(occ: OccupancyMap, x: float, y: float, size: float = 0.4) -> OccupancyMap:
    """The map with a new occupied square (a pallet the lead has just seen)."""
    data = np.array(occ.data)
    r0, c0 = occ.world_to_cell(np.array([x - size / 2]), np.array([y - size / 2]))
    n = round(size / occ.resolution)
    r, c = int(r0[0]), int(c0[0])
    if not (0 <= r and r + n <= occ.shape[0] and 0 <= c and c + n <= occ.shape[1]):
        raise SystemExit(f"the changed map's box at ({x}, {y}) lies off this occupancy map")
    data[r:r + n, c:c + n] = 100
    return OccupancyMap(data, occ.resolution, tuple(occ.origin))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", help="a bench/range_replay.py capture (default: the synthetic warehouse-long case)")
    ap.add_argument("--robot", default="client", help="the captured client whose cells and map are used")
    ap.add_argument("--points", type=int, default=20000, help="random floor points of the correction pass")
    ap.add_argument("--box", type=float, nargs=2, default=(12.0, 7.5), metavar=("X", "Y"),
                    help="where the changed map's new 0.4 m box stands (default: warehouse-long's upper-middle aisle)")
    ap.add_argument("--repeat", type=int, default=3, help="fits timed; the least CPU time is reported")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--dump", help="write the fitted prior, every correction and first lookup here (.npz), to compare "
                                   "two versions of the code")
    args = ap.parse_args()
    occ, beacons, zr, cells = (captured_case(args.capture, args.robot) if args.capture else synthetic_case())

    moved = with_box(occ, *args.box)
    runs = []
    for _ in range(args.repeat):  # each figure the least CPU time over the repeats (the machine is shared)
        rmap = RangeErrorMap()
        for b, cs in cells.items():
            for k, c in cs.items():
                rmap.put_cell(b, k, CellSums(*c))
        fit_plain, _ = cpu(rmap.fit_prior)
        fit_detour, detour = cpu(lambda: fitted(rmap, occ, beacons, zr, None))
        refit_same, same = cpu(lambda: fitted(rmap, occ, beacons, zr, detour))
        refit_changed, _ = cpu(lambda: fitted(rmap, moved, beacons, zr, same))
        runs.append((fit_plain, fit_detour, refit_same, refit_changed))
    fit_plain, fit_detour, refit_same, refit_changed = np.min(runs, axis=0).tolist()
    rmap.use_physical_mean(detour)
    hyper = {b: [list(h[0]), h[1], h[2], h[3]] for b, h in sorted(rmap.hyper.items())}
    height = next(iter(rmap.hyper.values()))[3]

    # one (beacon, cell) at a time, cold then cached, at random floor cells
    rng = np.random.default_rng(2)
    xmin, ymin = occ.origin
    xmax, ymax = xmin + occ.shape[1] * occ.resolution, ymin + occ.shape[0] * occ.resolution
    names = sorted(beacons)
    probe = [(names[i % len(names)], np.array([[rng.uniform(xmin + 0.5, xmax - 0.5),
                                                rng.uniform(ymin + 0.5, ymax - 0.5)]])) for i in range(600)]
    fresh = DetourMean(occ, beacons, zr)
    h = height or TRUE_HEIGHT
    look = lambda: [(fresh.values(b, p, h)[0], fresh.variances(b, p, h)[0]) for b, p in probe]  # noqa: E731
    first, looked = cpu(look)
    again, _ = cpu(look)

    rmap.rebuild()
    rmap.clear_caches()
    pts = np.column_stack([rng.uniform(xmin + 0.5, xmax - 0.5, args.points),
                           rng.uniform(ymin + 0.5, ymax - 0.5, args.points)]).tolist()
    corr = lambda: [rmap.correction(names[i % len(names)], x, y) for i, (x, y) in enumerate(pts)]  # noqa: E731
    corr_first, out = cpu(corr)
    corr_again, _ = cpu(corr)
    figures = {
        "case": args.capture or "synthetic warehouse-long", "robot": args.robot if args.capture else "lead route",
        "cells": {b: len(cs) for b, cs in sorted(cells.items())}, "fitted_height": height, "hyper": hyper,
        "fit_plain_cpu_s": fit_plain, "fit_detour_cpu_s": fit_detour,
        "refit_same_cpu_s": refit_same, "refit_changed_cpu_s": refit_changed,
        "first_lookup_ms": first / len(probe) * 1e3, "cached_lookup_us": again / len(probe) * 1e6,
        "correction_first_us": corr_first / len(pts) * 1e6, "correction_cached_us": corr_again / len(pts) * 1e6,
        "correction_checksum": float(np.sum(np.nan_to_num(np.array(out), posinf=0.0))),
    }
    for k, v in figures.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
    if args.json:
        write_json(args.json, figures)
    if args.dump:
        np.savez(args.dump, corrections=np.array(out), lookups=np.array(looked).reshape(len(probe), 2),
                 hyper=np.array([[*h[0], h[1], h[2], h[3] or 0.0] for _, h in sorted(rmap.hyper.items())]))


if __name__ == "__main__":
    main()
