#!/usr/bin/env python3
"""Range-error map sharing: tile sizes, codec time, and what a client's replica costs the thread that flushes it.

A 16 x 10 m floor of six beacons (the size of the issue-12 warehouse), every 0.2 m cell visited. Times are wall
time and CPU time of this process (all threads: BLAS may use several).

usage: PYTHONPATH=host:protocol .venv/bin/python bench/range_tiles.py [--json OUT]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host")]

from assistloc_host.fleet.range_sharing import RangeErrorReplica, RangeTiles  # noqa: E402
from assistloc_host.ranging.error_map import RangeErrorMap  # noqa: E402


def surveyed(seed: int = 0, pings: int = 20000) -> RangeErrorMap:
    """Random lead poses; each beacon's error a speed-of-sound-like gradient plus 3 cm noise."""
    rng = np.random.default_rng(seed)
    emap = RangeErrorMap()
    for i in range(pings):
        x, y = rng.uniform(0, 16), rng.uniform(0, 10)
        for b in "123456":
            emap.add_error(b, i * 0.08, x, y, 0.1 + 0.02 * x + rng.normal(0, 0.03), 0.03 ** 2)
    return emap


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    emap = surveyed()
    channel = RangeTiles(emap, "bench")
    msgs, enc_wall, _ = timed(lambda: [channel.message(k, emap.tile_version(k)) for k in emap.tiles()])
    sizes = [len(p) for _, p in msgs]
    res = {"tiles": len(msgs), "cells": sum(len(c) for c in emap.cells.values()),
           "payload_bytes_mean": float(np.mean(sizes)), "payload_bytes_max": max(sizes),
           "encode_ms_per_tile": 1e3 * enc_wall / len(msgs)}
    with tempfile.TemporaryDirectory() as d:
        sync = RangeErrorReplica.open(Path(d) / "sync.sqlite")
        _, dec_wall, _ = timed(lambda: [sync.apply(p) for _, p in msgs])
        res["apply_ms_per_tile"] = 1e3 * dec_wall / len(msgs)
        _, res["flush_sync_wall_s"], res["flush_sync_cpu_s"] = timed(sync.flush)
        sync.close()
        bg = RangeErrorReplica.open(Path(d) / "bg.sqlite")
        for _, p in msgs:
            bg.apply(p)
        _, res["flush_background_caller_wall_s"], _ = timed(lambda: bg.flush(background=True))
        w = time.perf_counter()
        while bg.fitting():
            time.sleep(0.01)
        res["background_fit_wall_s"] = time.perf_counter() - w
        _, res["adopt_prior_wall_s"], _ = timed(lambda: bg.flush(background=True))
        bg.close()
    for k, v in res.items():
        print(f"{k:34s} {v:.4g}" if isinstance(v, float) else f"{k:34s} {v}")
    if args.json:
        write_json(args.json, res)


if __name__ == "__main__":
    main()
