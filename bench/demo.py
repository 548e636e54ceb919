"""The main job as a benchmark: the thesis-maze lead + client experiment, its wall time and headline figures.

    PYTHONPATH=host:protocol .venv/bin/python bench/demo.py --json OUT [--scenario thesis-maze]

wall_s / sim_s: the whole lockstep run (emulated boards, links, lidar, SLAM, fingerprint sharing, estimators).
Headline figures: client with patched GoT fused (RMSE, std x/y), lead SLAM + fused RMSE, and the client's mean
GoT error raw vs patched over its route and inside the interference zone.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads: what the assistloc command runs with

ROOT = Path(__file__).resolve().parent.parent
for sub in ("host", "protocol"):
    sys.path.insert(0, str(ROOT / sub))

from assistloc_host.experiment.lockstep import LockstepExperiment  # noqa: E402
from assistloc_host.report.experiment_report import (interference_zone_mask, robot_metrics,  # noqa: E402
                                                     zone_error)
from assistloc_host.sim.scenario import load_scenario  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    ap.add_argument("--scenario", default="thesis-maze")
    args = ap.parse_args()
    scenario = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp, LockstepExperiment(scenario, tmp) as exp:
        result = exp.run()
    metrics = robot_metrics(result)
    figures = {"scenario": args.scenario, "wall_s": round(result.wall_s, 2), "sim_s": round(result.sim_s, 2),
               "speedup": round(result.sim_s / result.wall_s, 2), "load_avg_1m": os.getloadavg()[0]}
    for rid, per in metrics.items():
        for variant, m in per.items():
            figures[f"{rid}.{variant}.rmse"] = round(m.rmse, 4)
            figures[f"{rid}.{variant}.std_x"] = round(m.std_x, 4)
            figures[f"{rid}.{variant}.std_y"] = round(m.std_y, 4)
    figures.update({f"client_got.{k}": (round(v, 4) if isinstance(v, float) else v)
                    for k, v in zone_error(result, interference_zone_mask(scenario)).items()})
    for key, value in figures.items():
        print(f"{key:45} {value}")
    if args.json:
        write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
