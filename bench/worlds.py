"""How honest the built-in worlds are: per scenario and seed, the drift a client suffers alone, the magnetometer
heading error, and GoT's static and along-route errors, beside the thesis' real GoT figures (FACTS §2).

    PYTHONPATH=host:protocol nice -n 10 .venv/bin/python bench/worlds.py --json bench/out/worlds.json \
        [--scenarios thesis-maze aau-lab empty warehouse-long] [--seeds 1 2 3 4 5] [--update]

Keys per scenario and seed (means over the seeds under "mean"):
- unassisted_drift_per_100m: the clients' odometry + magnetometer estimate, least-squares slope of its position
  error against distance travelled (m per 100 m); client_odom_mag_rmse: its RMSE over the route (mean over clients).
- mag_heading_err_deg_p50 / _p95: |calibrated magnetometer heading - true yaw| of every sample every robot's
  agent took after its calibration (the agent's own calibration, no magnitude gate).
- got_static_offset_m / got_static_std_m: a receiver standing still at the robots' starts and at random free
  points: |mean fix - truth| and the fix scatter (the agents' multilateration on the receiver's ranges).
- got_route_err_mean_x_m / _y_m, got_route_err_std_x_m / _y_m, got_route_err_std_m (their mean),
  got_route_err_extreme_m (largest |x| or |y| error), got_route_err_p99_m (2-D error): every robot's raw GoT fixes
  along its route against ground truth. FACTS §2's real figures are raw GoT minus the *fused* pose (the thesis had
  no ground truth), so the real std also holds the fused pose's own error.
- got_lost_fraction: pings not heard along the routes (dropout, range gate, receiver fades).
- wall_s: wall time of the lockstep run (inflated when the machine is shared: see load_avg_1m).
A scenario whose robots have no route (`empty`) gets the static GoT figures only.
At the end each scenario's means are printed beside FACTS §2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for sub in ("host", "protocol"):
    sys.path.insert(0, str(ROOT / sub))

from assistloc_host.experiment.lockstep import LockstepExperiment, agent_config  # noqa: E402
from assistloc_host.localization import Multilaterator  # noqa: E402
from assistloc_host.localization.multilateration import Range  # noqa: E402
from assistloc_host.report.experiment_report import _on_route, robot_metrics  # noqa: E402
from assistloc_host.report.metrics import drift_per_100m, interpolate_truth  # noqa: E402
from assistloc_host.sim.got import GotReceiver  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402

FACTS_GOT = {"static_offset_m": 0.23, "static_std_m": 0.1, "route_mean_x_m": -0.10, "route_mean_y_m": 0.01,
             "route_std_x_m": 0.17, "route_std_y_m": 0.19, "route_extremes_m": 0.84}
STATIC_POINTS = 12  # random free points besides the robots' starts
STATIC_CYCLES = 20  # full beacon cycles per point
RECEIVER_C = 343.0  # m/s the receivers and agents convert with (FACTS 2)


def static_got(scenario, seed: int) -> tuple[float, float]:
    """Mean over rest points of |mean fix - truth| and of the fix std (m)."""
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = scenario.world.bounds
    points = [r.start[:2] for r in scenario.robots]
    while len(points) < len(scenario.robots) + STATIC_POINTS:
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        if scenario.world.clearance(x, y) > 0.3:
            points.append((float(x), float(y)))
    z = scenario.robots[0].receiver_offset[2]
    obstacles = scenario.tall_obstacles(z)
    solver = Multilaterator(agent_config(scenario, scenario.robots[0], Path(tempfile.gettempdir())).beacons,
                            receiver_z=z, max_range=scenario.got.range_gate[1] * 1.02)
    offsets, spreads = [], []
    n = len(scenario.beacons)
    for k, (x, y) in enumerate(points):
        t0 = float(rng.uniform(0.0, scenario.run.duration))
        rx = GotReceiver(scenario.got, scenario.beacons, 1, np.random.default_rng([seed, k]), obstacles, first_poll=t0)
        fixes = []
        for _ in range(STATIC_CYCLES):
            ranges = []
            for _ in range(n):
                rx.ping(x, y, z)
                ping = rx.pings[-1]
                if math.isfinite(ping.range):
                    # What the receiver reports is a time; the agent converts it with 343 m/s.
                    ranges.append(Range(ping.beacon_id, ping.range / _true_speed(rx, ping.t) * RECEIVER_C, ping.t))
            fix = solver.solve(rx.next_poll, ranges)
            if fix:
                fixes.append((fix.x, fix.y))
        if len(fixes) >= 3:
            f = np.array(fixes)
            offsets.append(float(np.hypot(*(f.mean(axis=0) - (x, y)))))
            spreads.append(float(np.sqrt(f.var(axis=0).sum())))
    return float(np.mean(offsets)), float(np.mean(spreads))


def _true_speed(rx: GotReceiver, t: float) -> float:
    from assistloc_host.sim.got import air_speed
    return air_speed(rx.p, t)


def lockstep_figures(scenario, seed: int) -> dict:
    if not any(r.route.waypoints for r in scenario.robots):
        return {}
    samples: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp, LockstepExperiment(scenario, tmp, seed=seed,
                                                                  max_sim_s=max(900.0, scenario.run.duration)) as exp:
        for rid, run in exp.runs.items():
            agent, seen = run.agent, samples.setdefault(rid, [])
            original = agent.on_magnetometer

            def tap(t, x, y, z, flags, agent=agent, seen=seen, original=original):
                if not flags and agent.mag is not None:
                    seen.append((t, x, y, agent.mag))
                original(t, x, y, z, flags)
            agent.on_magnetometer = tap
        result = exp.run()
        pings = {rid: [(p.t, p.range) for p in rows] for rid, rows in exp.sim.truth.pings.items()}
    metrics = robot_metrics(result)
    out: dict = {"wall_s": round(result.wall_s, 1), "sim_s": round(result.sim_s, 1), "notes": result.notes}
    drifts, rmses = [], []
    for rid, run in result.robots.items():
        if run.cfg.role != "client" or "odom_mag" not in metrics[rid]:
            continue
        track = _on_route(run, run.agent.bank.tracks["odom_mag"].array())
        drifts.append(drift_per_100m(track[:, 0], track[:, 1:3], result.truth[rid]))
        rmses.append(metrics[rid]["odom_mag"].rmse)
    out["unassisted_drift_per_100m"] = float(np.mean(drifts)) if drifts else math.nan
    out["client_odom_mag_rmse"] = float(np.mean(rmses)) if rmses else math.nan
    heading = []
    for rid, rows in samples.items():
        truth = result.truth[rid]
        yaw_true = np.unwrap(truth[:, 3])
        for t, x, y, cal in rows:
            cx, cy = cal.corrected(x, y)
            h = cal.north_yaw - cal.declination - math.atan2(cy, cx) - cal.mounting_yaw
            d = h - float(np.interp(t, truth[:, 0], yaw_true))
            heading.append(abs(math.degrees(math.atan2(math.sin(d), math.cos(d)))))
    out["mag_heading_err_deg_p50"] = float(np.percentile(heading, 50)) if heading else math.nan
    out["mag_heading_err_deg_p95"] = float(np.percentile(heading, 95)) if heading else math.nan
    errs = []
    for rid, run in result.robots.items():
        fixes = _on_route(run, run.agent.bank.tracks["got_raw"].array())
        if len(fixes):
            truth = result.truth[rid]
            errs.append(fixes[:, 1:3] - interpolate_truth(truth[:, 0], truth[:, 1:3], fixes[:, 0]))
    e = np.vstack(errs) if errs else np.zeros((0, 2))
    nan = len(e) == 0
    out["got_route_err_mean_x_m"] = math.nan if nan else float(e[:, 0].mean())
    out["got_route_err_mean_y_m"] = math.nan if nan else float(e[:, 1].mean())
    out["got_route_err_std_x_m"] = math.nan if nan else float(e[:, 0].std())
    out["got_route_err_std_y_m"] = math.nan if nan else float(e[:, 1].std())
    out["got_route_err_std_m"] = math.nan if nan else 0.5 * (out["got_route_err_std_x_m"] + out["got_route_err_std_y_m"])
    out["got_route_err_extreme_m"] = math.nan if nan else float(np.abs(e).max())
    out["got_route_err_p99_m"] = math.nan if nan else float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 99))
    heard = [math.isfinite(d) for rid, run in result.robots.items() for t, d in pings.get(rid, [])
             if (run.t_start or 0.0) <= t <= run.t_end]
    out["got_lost_fraction"] = 1.0 - float(np.mean(heard)) if heard else math.nan
    return out


def side_by_side(report: dict) -> str:
    """FACTS §2's real GoT figures beside each scenario's means over its seeds."""
    rows = [("static offset of a fix at rest (m)", "static_offset_m", "got_static_offset_m"),
            ("static fix std (m)", "static_std_m", "got_static_std_m"),
            ("route error mean x (m)", "route_mean_x_m", "got_route_err_mean_x_m"),
            ("route error mean y (m)", "route_mean_y_m", "got_route_err_mean_y_m"),
            ("route error std x (m)", "route_std_x_m", "got_route_err_std_x_m"),
            ("route error std y (m)", "route_std_y_m", "got_route_err_std_y_m"),
            ("route error extremes |x|,|y| (m)", "route_extremes_m", "got_route_err_extreme_m"),
            ("route error p99, 2-D (m)", None, "got_route_err_p99_m")]
    names = list(report["scenarios"])
    out = [f"{'GoT':36s} {'real (FACTS 2)':>14s} " + " ".join(f"{n:>14s}" for n in names)]
    for label, fact, key in rows:
        real = f"{report['facts_got'][fact]:14.2f}" if fact else f"{'-':>14s}"
        sims = " ".join(f"{report['scenarios'][n]['mean'].get(key, math.nan):14.3f}" for n in names)
        out.append(f"{label:36s} {real} {sims}")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    ap.add_argument("--scenarios", nargs="+", default=["thesis-maze", "aau-lab", "empty", "warehouse-long"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    ap.add_argument("--update", action="store_true", help="keep what the JSON file already holds: other scenarios, and other seeds of these")
    args = ap.parse_args()
    report: dict = {"facts_got": FACTS_GOT, "scenarios": {}}
    if args.update and args.json and Path(args.json).is_file():
        report["scenarios"] = json.loads(Path(args.json).read_text()).get("scenarios", {})
    for name in args.scenarios:
        scenario = load_scenario(name)
        per_seed = {int(k): v for k, v in report["scenarios"].get(name, {}).get("seeds", {}).items()}
        for seed in args.seeds:
            wall0 = time.monotonic()
            figures = lockstep_figures(scenario, seed)
            figures["got_static_offset_m"], figures["got_static_std_m"] = static_got(scenario, seed)
            figures["load_avg_1m"] = os.getloadavg()[0]
            figures["seed_wall_s"] = round(time.monotonic() - wall0, 1)
            per_seed[seed] = figures
            print(f"{name} seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items()
                                                        if isinstance(v, float)), flush=True)
            keys = sorted({k for f in per_seed.values() for k, v in f.items() if isinstance(v, float)})
            mean = {k: float(np.nanmean([f.get(k, math.nan) for f in per_seed.values()])) for k in keys}
            report["scenarios"][name] = {"seeds": dict(sorted(per_seed.items())), "mean": mean}
            if args.json:  # after every seed, so a long run keeps what it has measured
                write_json(args.json, report)
        print(f"{name} mean over seeds {sorted(per_seed)}: "
              + ", ".join(f"{k} {v:.3f}" for k, v in report["scenarios"][name]["mean"].items()), flush=True)
    print(side_by_side(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
