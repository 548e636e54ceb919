"""Measurement-domain assistance figures (issue 12, item 4): the client range estimator on the real Labyrinth UWB
set against its Gaussian baseline and dead reckoning, on generated non-Gaussian libRSF-format logs (seeded), and
the online path's range update rate.

In the simulator (`--scenarios`, `--seeds`): per scenario, seed and client, the assisted tightly coupled client
(`odom_mag_ranges_assisted`) against its best unassisted estimator on the same run, the interference-zone range
error removed by the lead's map, NEES and the worse-than-best-input share (host/assistloc_host/report/assisted.py).

Run: PYTHONPATH=host:protocol:tests .venv/bin/python bench/assisted.py [--json OUT] [--quick]
         [--scenarios thesis-maze aau-lab] [--seeds 1 2 3 4 5] [--no-real]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

# one core, as the cost targets say (and threaded BLAS only contends on this shared machine)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the seeded log generator lives with the tests

from range_log_synth import ERRORS, grid_log, room_error_map, room_log  # noqa: E402
from test_range_error_map import field, lead_survey  # noqa: E402

from assistloc_host.experiment.lockstep import LockstepExperiment  # noqa: E402
from assistloc_host.ranging.error_map import RangeErrorMap  # noqa: E402
from assistloc_host.report.assisted import assisted_figures  # noqa: E402
from assistloc_host.report.magnetic import magnetic_figures  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402

from assistloc_host.ranging.librsf_log import read_range_log, read_truth  # noqa: E402
from assistloc_host.ranging.locate import ate, dead_reckoning_best_heading, locate, run_filter  # noqa: E402
from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer  # noqa: E402

UWB = ROOT / ".." / "shared" / "data" / "indoor-uwb"


def _ate(traj, truth) -> float:
    return round(ate(traj.position_at(truth[:, 0]), truth), 4)


def real_set() -> dict:
    log, truth = read_range_log(UWB / "Indoor_UWB_Input.txt"), read_truth(UWB / "Indoor_UWB_GT.txt")
    t0 = time.perf_counter()
    robust = locate(log)
    elapsed = time.perf_counter() - t0
    return {
        "uwb_ate_m": _ate(robust, truth),
        "uwb_gaussian_ate_m": _ate(locate(log, robust=False, per_beacon_bias=False), truth),
        "uwb_gaussian_bias_ate_m": _ate(locate(log, robust=False, per_beacon_bias=True), truth),
        "uwb_robust_no_bias_ate_m": _ate(locate(log, per_beacon_bias=False), truth),
        "uwb_robust_bias_ate_m": _ate(locate(log, per_beacon_bias=True), truth),
        "uwb_forward_filter_ate_m": _ate(run_filter(log), truth),
        "uwb_dead_reckoning_true_start_best_heading_ate_m": round(dead_reckoning_best_heading(log, truth), 4),
        "uwb_bias_states_chosen": bool(np.any(robust.bias != 0.0)),
        "uwb_mixture": robust.mixture.to_dict(),
        "uwb_locate_s": round(elapsed, 3),
        "librsf_best_ate_m": {"ICRA19_Ranging": 0.125, "App_Ranging_2D": 0.115, "gaussian": [0.163, 0.185]},
    }


def synthetic(seeds: list[int], grid_steps: int, room_s: float) -> dict:
    out = {}
    for name, make in (("grid", lambda e, s: grid_log(e, s, steps=grid_steps)),
                       ("room", lambda e, s: room_log(e, s, duration=room_s))):
        for error in ERRORS:
            rows = []
            for seed in seeds:
                log, truth = make(error, seed)
                rows.append({"seed": seed, "robust_ate_m": _ate(locate(log), truth),
                             "gaussian_ate_m": _ate(locate(log, robust=False, per_beacon_bias=False), truth),
                             "forward_filter_ate_m": _ate(run_filter(log), truth)})
            r = [x["robust_ate_m"] for x in rows]
            g = [x["gaussian_ate_m"] for x in rows]
            out[f"{name}_{error}"] = {"runs": rows, "robust_median_m": float(np.median(r)),
                                      "robust_max_m": max(r), "gaussian_median_m": float(np.median(g)),
                                      "robust_over_gaussian_max": round(max(a / b for a, b in zip(r, g)), 3)}
    return out


def map_assisted(seeds: list[int], room_s: float) -> dict:
    """Client logs of the room with NLOS walls, localised without and with the lead's range-error map (a 25 min
    walk of its own, pose known to 0.02 m)."""
    out = {}
    for error in ERRORS:
        emap = room_error_map(error, seed=100)
        rows = []
        for seed in seeds:
            log, truth = room_log(error, seed, duration=room_s)
            rows.append({"seed": seed, "raw_ate_m": _ate(locate(log), truth),
                         "assisted_ate_m": _ate(locate(log, error_map=emap), truth),
                         "forward_raw_ate_m": _ate(run_filter(log), truth),
                         "forward_assisted_ate_m": _ate(run_filter(log, error_map=emap), truth)})
        out[f"room_{error}"] = rows
    return out


def update_rate(n: int = 4000) -> dict:
    """Range updates per second of the online filter once one hypothesis is left (8 beacons, 1 odometry each)."""
    log, _ = grid_log("heavy-tailed", 1, steps=n // 8 + 20)
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.5))
    ids = log.beacon_ids
    warm = 160
    k_odom = 0
    t0 = None
    for i in range(log.n_ranges):
        if i == warm:
            t0 = time.perf_counter()
        t = log.range_t[i]
        while k_odom < len(log.odom_t) and log.odom_t[k_odom] <= t:
            f.odometry(log.odom_t[k_odom], log.odom[k_odom], log.odom_var[k_odom])
            k_odom += 1
        f.range(t, ids[log.beacon_index[i]], log.beacon_xy[i, 0], log.beacon_xy[i, 1], log.range_r[i],
                log.range_var[i])
    dt = time.perf_counter() - t0
    return {"range_updates_per_s": round((log.n_ranges - warm) / dt), "hypotheses_left": f.hypotheses,
            "note": "wall time on a 2-core machine shared with other jobs: inflated"}


def error_map_figures(lookups: int = 200_000) -> dict:
    """Range-error map from a lead survey (6 x 1.5 m lawnmower, 5 % blunders of 0.5-2.5 m, a +0.3 m zone)."""
    emap = RangeErrorMap()
    t0 = time.perf_counter()
    lead_survey(emap)
    t_add = time.perf_counter() - t0
    samples = 1800
    ell = emap.fit_prior()["A"][2]
    t0 = time.perf_counter()
    emap.rebuild()
    t_build = time.perf_counter() - t0
    pts = [(x, y) for x in np.linspace(0.2, 5.8, 40) for y in (0.1, 0.75, 1.4) if abs(x - 2) > 0.3 and abs(x - 4) > 0.3]
    got = np.array([emap.lookup("A", x, y) for x, y in pts])
    err = got[:, 0] - np.array([field(x, y) for x, y in pts])
    far = [math.sqrt(emap.lookup("A", 3.0, y)[1]) for y in (0.75, 1.9, 2.5, 3.2, 5.0)]
    rng = np.random.default_rng(0)
    qx, qy = rng.uniform(0, 6, lookups).tolist(), rng.uniform(0, 1.5, lookups).tolist()
    lookup = emap.lookup
    t0 = time.perf_counter()
    for x, y in zip(qx, qy):
        lookup("A", x, y)
    t_lookup = time.perf_counter() - t0
    return {"map_rmse_on_path_m": round(float(np.sqrt(np.mean(err ** 2))), 4),
            "map_z_rms": round(float(np.sqrt(np.mean((err / np.sqrt(got[:, 1])) ** 2))), 3),
            "map_sd_at_0_1_2_2_5_m_off_path": [round(v, 4) for v in far],
            "map_length_scale_ml_m": ell, "map_adds_per_s": round(samples / t_add),
            "map_rebuild_s": round(t_build, 3), "lookup_us": round(t_lookup / lookups * 1e6, 2)}


def fleet(scenarios: list[str], seeds: list[int]) -> dict:
    """Lockstep runs (lead maps, clients assisted): the issue's keys per scenario, seed and client."""
    out: dict = {}
    for name in scenarios:
        scenario = load_scenario(name)
        if not any(r.role == "client" for r in scenario.robots):
            out[name] = {"summary": "no client robot in this scenario: nothing to assist"}
            continue
        runs = {}
        for seed in seeds:
            t0 = time.perf_counter()
            with LockstepExperiment(scenario, seed=seed) as ex:
                result = ex.run()
            if not any(r.cfg.role == "client" for r in result.robots.values()):
                runs[str(seed)] = {"clients": {}, "notes": ["no client in this scenario"]}
                continue
            runs[str(seed)] = {"clients": assisted_figures(result, scenario), "notes": result.notes,
                               "magnetic": magnetic_figures(result), "wall_s": round(time.perf_counter() - t0, 1)}
        flat = [c for r in runs.values() for c in r["clients"].values()]
        if not flat:
            out[name] = {"runs": runs, "summary": "no client: nothing to assist"}
            continue
        out[name] = {"runs": runs, "summary": {
            "client_assisted_rmse_max": max(c["client_assisted_rmse"] for c in flat),
            "ratio_max": max(c["ratio"] for c in flat),
            "zone_range_err_reduction_min": min((c["zone_range_err_reduction"] for c in flat
                                                 if math.isfinite(c["zone_range_err_reduction"])), default=math.nan),
            "nees_mean_range": [min(c["nees_mean"] for c in flat), max(c["nees_mean"] for c in flat)],
            "worse_than_best_input_fraction_max": max(c["worse_than_best_input_fraction"] for c in flat),
            "heading_p95_ratio_max": max((m["heading_p95_ratio"] for r in runs.values()
                                          for m in r.get("magnetic", {}).values()
                                          if math.isfinite(m.get("heading_p95_ratio", math.nan))), default=math.nan)}}
    out["targets"] = {"client_assisted_rmse": "<= 0.05 m", "ratio": "<= 0.5", "zone_range_err_reduction": ">= 0.7",
                      "nees_mean": "inside nees_band", "worse_than_best_input_fraction": "<= 0.05",
                      "heading_p95_ratio": "<= 0.5 (heading_err_deg_p95 with / without the magnetic map)"}
    out["note"] = "wall_s on a 2-core machine shared with other jobs: inflated"
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", metavar="OUT", help="write the figures to this JSON file")
    parser.add_argument("--quick", action="store_true", help="fewer seeds and shorter generated logs")
    parser.add_argument("--scenarios", nargs="*", default=["thesis-maze", "aau-lab"],
                        help="built-in scenarios to run in the simulator (none: skip)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="simulator seeds (default 1-5, quick 1)")
    parser.add_argument("--no-real", action="store_true", help="skip the real, generated-log and map figures")
    args = parser.parse_args()
    out = {}
    if not args.no_real:
        out = real_set()
        seeds = [1, 2] if args.quick else [1, 2, 3, 4, 5]
        out["synthetic"] = synthetic(seeds, 300 if args.quick else 600, 45.0 if args.quick else 90.0)
        out["map_assisted"] = map_assisted([11, 12, 13], 60.0)
        out.update(update_rate())
        out.update(error_map_figures())
    if args.scenarios:
        out["fleet"] = fleet(args.scenarios, args.seeds or ([1] if args.quick else [1, 2, 3, 4, 5]))
    out["not_measured"] = "warehouse-long unless asked for with --scenarios"
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
