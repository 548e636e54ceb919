"""Measurement-domain assistance figures (issue 12, item 4): the client range estimator on the real Labyrinth UWB
set against its Gaussian baseline and dead reckoning, on generated non-Gaussian libRSF-format logs (seeded), and
the online path's range update rate.

In the simulator (`--scenarios`, `--seeds`): per scenario, seed and client, the assisted tightly coupled client
(`odom_mag_ranges_assisted`) against its best unassisted estimator on the same run, the interference-zone range
error removed by the lead's map, NEES and the worse-than-best-input share (host/assistloc_host/report/assisted.py).

Scenarios without a client robot (aau-lab, empty) are listed as not run, with the reason. warehouse-long: per
client, the p95 error of the first and last 10 minutes of its 30-minute shift (`long_run`).

Run: PYTHONPATH=host:protocol:tests nice -n 10 .venv/bin/python bench/assisted.py [--json OUT [--merge]]
         [--merge-from JSON ...] [--quick] [--scenarios thesis-maze warehouse-long] [--seeds 1 2 3 4 5] [--jobs 2]
         [--no-real]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

# one core, as the cost targets say (and threaded BLAS only contends on this shared machine)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the seeded log generator lives with the tests

from range_log_synth import ERRORS, grid_log, room_error_map, room_log  # noqa: E402
from test_range_error_map import field, lead_survey  # noqa: E402

from assistloc_host.experiment.lockstep import LockstepExperiment  # noqa: E402
from assistloc_host.ranging.error_map import RangeErrorMap  # noqa: E402
from assistloc_host.report.assisted import assisted_figures, long_run_figures  # noqa: E402
from assistloc_host.report.magnetic import magnetic_figures  # noqa: E402
from assistloc_host.sim.scenario import BUILTIN_DIR, load_scenario  # noqa: E402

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


BUILTINS = sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))
KEYS = ("client_assisted_rmse", "client_best_unassisted_rmse", "ratio", "zone_range_err_reduction", "nees_mean",
        "worse_than_best_input_fraction")
TARGETS = {"client_assisted_rmse": "<= 0.05 m", "ratio": "<= 0.5", "zone_range_err_reduction": ">= 0.7",
           "nees_mean": "inside nees_band", "worse_than_best_input_fraction": "<= 0.05",
           "last10min_p95_m": "<= 0.08 m after >= 30 min of driving while odom_mag grows (long_run.target_met)",
           "heading_p95_ratio": "<= 0.5 (heading_err_deg_p95 with / without the magnetic map)"}


def fleet_run(name: str, seed: int) -> dict:
    """One lockstep run (lead maps, clients assisted): the issue's keys per client, and the long-run figures."""
    scenario = load_scenario(name)
    t0 = time.perf_counter()
    # the sim-time limit as `assistloc sim` sets it: warehouse-long lasts 2,400 s
    with LockstepExperiment(scenario, seed=seed, max_sim_s=max(900.0, scenario.run.duration)) as ex:
        result = ex.run()
    clients = assisted_figures(result, scenario)
    for rid, figures in clients.items():
        figures["long_run"] = long_run_figures(result, result.robots[rid])
    return {"clients": clients, "notes": result.notes, "magnetic": magnetic_figures(result),
            "sim_s": round(result.sim_s, 1), "wall_s": round(time.perf_counter() - t0, 1)}


def _met(key: str, c: dict) -> bool:
    v = c[key]
    if key == "nees_mean":
        return c["nees_band"][0] <= v <= c["nees_band"][1]
    return {"client_assisted_rmse": v <= 0.05, "ratio": v <= 0.5, "zone_range_err_reduction": v >= 0.7,
            "worse_than_best_input_fraction": v <= 0.05}.get(key, True)


def fleet_summary(runs: dict) -> dict | str:
    """Worst and median over the seeds and clients of a scenario, and how many of them meet each target."""
    flat = [c for r in runs.values() for c in r["clients"].values()]
    if not flat:
        return "no client in any run: nothing to assist"
    worst = {"client_assisted_rmse": max, "client_best_unassisted_rmse": max, "ratio": max,
             "zone_range_err_reduction": min, "worse_than_best_input_fraction": max}
    out: dict = {"seeds": sorted(int(s) for s in runs), "clients_runs": len(flat)}
    for key in KEYS:
        have = [c for c in flat if isinstance(c[key], (int, float)) and math.isfinite(c[key])]
        if not have:  # e.g. no interference zone on any client's route: the target does not apply
            out[key] = {"worst": None, "median": None, "met": f"not measurable in any of {len(flat)}"}
            continue
        vals = [c[key] for c in have]
        # NEES off either side of its band is inconsistent: a range, no one worst
        spread = {"range": [min(vals), max(vals)]} if key == "nees_mean" else {"worst": worst[key](vals)}
        out[key] = {**spread, "median": round(float(np.median(vals)), 4)}
        if key in TARGETS:
            out[key]["target"] = TARGETS[key]
            out[key]["met"] = f"{sum(_met(key, c) for c in have)} of {len(have)}" + (
                f" ({len(flat) - len(have)} not measurable)" if len(have) < len(flat) else "")
    long = [c["long_run"] for c in flat if c.get("long_run", {}).get("long_enough")]
    if long:
        out["last10min_p95_m"] = {"worst": max(x["last10min_p95_m"] for x in long), "target": TARGETS["last10min_p95_m"],
                                  "met": f"{sum(x['target_met'] for x in long)} of {len(long)}",
                                  "still_driving": f"{sum(x.get('still_driving', False) for x in long)} of {len(long)}"}
    heading = [m["heading_p95_ratio"] for r in runs.values() for m in r.get("magnetic", {}).values()
               if math.isfinite(m.get("heading_p95_ratio", math.nan))]
    if heading:
        out["heading_p95_ratio"] = {"worst": max(heading), "median": round(float(np.median(heading)), 4),
                                    "target": TARGETS["heading_p95_ratio"],
                                    "met": f"{sum(h <= 0.5 for h in heading)} of {len(heading)}"}
    return out


def fleet(scenarios: list[str], seeds: list[int], jobs: int = 1, previous: dict | None = None,
          save=None) -> dict:
    """Scenario x seed runs in `jobs` worker processes, merged into `previous` (an earlier JSON's "fleet") run by
    run; `save(fleet)` after each run, so a long batch leaves its finished runs behind."""
    out: dict = {k: v for k, v in (previous or {}).items() if isinstance(v, dict)}
    todo = []
    for name in scenarios:
        scenario = load_scenario(name)
        if not any(r.role == "client" for r in scenario.robots):
            out[name] = {"runs": {}, "summary": f"not run: no client robot in this scenario (robots: "
                         f"{', '.join(f'{r.id} ({r.role})' for r in scenario.robots)}), nothing to assist"}
            continue
        out.setdefault(name, {}).setdefault("runs", {})
        todo += [(name, seed) for seed in seeds]

    def finish(name: str, seed: int, figures: dict) -> None:
        out[name]["runs"][str(seed)] = figures
        out[name]["summary"] = fleet_summary(out[name]["runs"])
        print(f"[assisted] {name} seed {seed}: {figures.get('wall_s', '?')} s wall", file=sys.stderr, flush=True)
        if save is not None:
            save(_fleet_meta(out))

    if jobs <= 1:
        for name, seed in todo:
            finish(name, seed, fleet_run(name, seed))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(fleet_run, name, seed): (name, seed) for name, seed in todo}
            for fut in as_completed(futures):
                name, seed = futures[fut]
                try:
                    figures = fut.result()
                except Exception as exc:  # one failed run must not lose the others' figures
                    figures = {"clients": {}, "error": f"{type(exc).__name__}: {exc}"}
                finish(name, seed, figures)
    return _fleet_meta(out)


def _fleet_meta(out: dict) -> dict:
    return {**out, "targets": TARGETS, "note": "wall_s on a 2-core machine shared with other jobs: inflated"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", metavar="OUT", help="write the figures to this JSON file")
    parser.add_argument("--merge", action="store_true",
                        help="keep what --json OUT already holds; this invocation's figures and runs replace theirs")
    parser.add_argument("--merge-from", nargs="+", default=[], metavar="JSON",
                        help="fold the fleet runs of these earlier outputs in, run by run (e.g. batches run apart)")
    parser.add_argument("--quick", action="store_true", help="fewer seeds and shorter generated logs")
    parser.add_argument("--scenarios", nargs="*", default=None,
                        help="built-in scenarios to run in the simulator (default every built-in, with --quick those"
                             " of at most 900 s; none: skip)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="simulator seeds (default 1-5, quick 1)")
    parser.add_argument("--jobs", type=int, default=1, help="scenario x seed runs in this many worker processes")
    parser.add_argument("--no-real", action="store_true", help="skip the real, generated-log and map figures")
    args = parser.parse_args()
    if args.scenarios is None:
        args.scenarios = [n for n in BUILTINS if not args.quick or load_scenario(n).run.duration <= 900.0]
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    unknown = [n for n in args.scenarios if n not in BUILTINS]
    if unknown:
        parser.error(f"not a built-in scenario: {', '.join(unknown)} (built-ins: {', '.join(BUILTINS)})")
    out = {}
    if args.merge and args.json and Path(args.json).is_file():
        out = json.loads(Path(args.json).read_text())
    for other in args.merge_from:
        for name, scen in json.loads(Path(other).read_text()).get("fleet", {}).items():
            if isinstance(scen, dict) and scen.get("runs"):
                runs = out.setdefault("fleet", {}).setdefault(name, {}).setdefault("runs", {})
                runs.update(scen["runs"])
                out["fleet"][name]["summary"] = fleet_summary(runs)

    def save(figures: dict) -> None:
        if args.json:
            write_json(args.json, figures)

    if not args.no_real:
        out.update(real_set())
        seeds = [1, 2] if args.quick else [1, 2, 3, 4, 5]
        out["synthetic"] = synthetic(seeds, 300 if args.quick else 600, 45.0 if args.quick else 90.0)
        out["map_assisted"] = map_assisted([11, 12, 13], 60.0)
        out.update(update_rate())
        out.update(error_map_figures())
        save(out)
    if args.scenarios:
        out["fleet"] = fleet(args.scenarios, args.seeds or ([1] if args.quick else [1, 2, 3, 4, 5]), args.jobs,
                             out.get("fleet"), lambda f: save({**out, "fleet": f}))
    elif "fleet" in out:
        out["fleet"] = _fleet_meta(out["fleet"])
    out["not_measured"] = "fleet runs not listed under fleet.<scenario>.runs"
    print(json.dumps(out, indent=2))
    save(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
