"""Localization core figures: GoT fix rate and accuracy against the Cramer-Rao bound, NLOS exclusion, the thesis
sphere-projection baseline, magnetometer heading error by calibration method, EKF update rate (in order and
with late messages).

Run: PYTHONPATH=host:protocol .venv/bin/python bench/localization.py [--json OUT] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

from assistloc_host.localization import (
    THESIS_SIM_BEACONS,
    FusionEKF,
    MagCalibration,
    Multilaterator,
    RangeWindow,
    ThesisSphereProjection,
    position_crlb,
)

RECEIVER_Z = 0.2
SIGMA = 0.05
BEACONS = np.array([[b.x, b.y, b.z] for b in THESIS_SIM_BEACONS.values()])
IDS = list(THESIS_SIM_BEACONS)


def ranges_at(p):
    return np.linalg.norm(BEACONS - np.array([p[0], p[1], RECEIVER_Z]), axis=1)


def solver(max_range=12.0, **kw):
    return Multilaterator(THESIS_SIM_BEACONS, receiver_z=RECEIVER_Z, range_sigma=SIGMA, max_range=max_range, **kw)


def best_rate(run, count, repeats=3):
    """Items per second of the fastest of `repeats` runs (the machine is shared)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return count / best


def fix_rate(rng, n):
    m = solver()
    packets = []
    for p in rng.uniform([-1.0, -3.0], [5.0, 3.0], (n, 2)):
        d = ranges_at(p) + rng.normal(0.0, SIGMA, len(IDS))
        packets.append(list(zip(IDS, d.tolist())))
    solve = m.solve
    return best_rate(lambda: [solve(0.0, r) for r in packets], n)


def rmse_over_crlb(rng, n):
    m = solver()
    ratios = {}
    for p in [(0.0, 0.0), (2.0, 2.0), (4.5, -3.0), (-1.0, 3.0)]:
        d = ranges_at(p)
        err = []
        for noise in rng.normal(0.0, SIGMA, (n, len(IDS))):
            fix = m.solve(0.0, list(zip(IDS, d + noise)))
            if fix:
                err.append((fix.x - p[0], fix.y - p[1]))
        rmse = math.sqrt(np.mean(np.sum(np.square(err), axis=1)))
        crlb = math.sqrt(np.trace(position_crlb(BEACONS, (p[0], p[1], RECEIVER_Z), SIGMA)))
        ratios[f"{p[0]:g},{p[1]:g}"] = rmse / crlb
    return ratios


def nlos_rate(rng, n, fault_memory):
    """Faulty beacon 0 (x 1.1), independent positions over the thesis world, thesis gate 1..10 m."""
    m = solver(max_range=10.0, fault_memory=fault_memory)
    fixes = hits = 0
    for p in rng.uniform([-3.0, -5.0], [6.95, 5.0], (n, 2)):
        d = ranges_at(p) + rng.normal(0.0, SIGMA, len(IDS))
        d[0] *= 1.1
        visible = [(i, d[i]) for i in IDS if 1.0 <= d[i] <= 10.0]
        if len(visible) < 4 or visible[0][0] != 0:
            continue
        fix = m.solve(0.0, visible)
        fixes += 1
        hits += bool(fix and fix.excluded == (0,))
    return hits / fixes


def baseline_comparison(rng, n, faulty):
    """Robot on a 0.125 m/s circle, one beacon per 80 ms: least squares over the window vs the thesis'
    sphere projection, RMSE in metres."""
    m = solver(max_range=10.0)
    sphere = ThesisSphereProjection(THESIS_SIM_BEACONS, start=(-1.0, -1.0, RECEIVER_Z))
    window = RangeWindow(window_s=0.45, fresh_only=False)
    ls_err, sp_err = [], []
    for k in range(n):
        t = 0.08 * k
        p = (1.5 + 2.5 * math.cos(0.05 * t), 2.5 * math.sin(0.05 * t))
        i = IDS[k % len(IDS)]
        d = float(ranges_at(p)[i] + rng.normal(0.0, SIGMA)) * (1.1 if faulty and i == 0 else 1.0)
        window.add_range(t, i, d)
        sx, sy, _ = sphere.update(i, d)
        fix = m.solve(t, window.collect(t))
        if k > 50 and fix:
            ls_err.append(math.hypot(fix.x - p[0], fix.y - p[1]))
            sp_err.append(math.hypot(sx - p[0], sy - p[1]))
    return float(np.sqrt(np.mean(np.square(ls_err)))), float(np.sqrt(np.mean(np.square(sp_err))))


def heading_rmse_deg(rng):
    """Level robot, HMC5883L with hard and soft iron (0.17 G horizontal, 2 LSB noise): heading RMSE uncalibrated,
    with the thesis' per-axis min/max calibration, and with the ellipse fit."""
    soft, hard = np.array([[1.18, 0.09], [0.09, 0.86]]), np.array([0.08, -0.11])

    def raw(yaw):
        a = math.pi / 2 - yaw
        m = (soft @ (0.17 * np.array([math.cos(a), math.sin(a)])) + hard) * 1090 + rng.normal(0, 2.0, 2)
        return int(round(m[0])), int(round(m[1])), -512

    spin = np.array([raw(a) for a in np.linspace(0.0, 2.2 * math.pi, 200)], float)
    fit = MagCalibration.fit(spin)
    lo, hi = spin[:, :2].min(axis=0), spin[:, :2].max(axis=0)
    centre, scale = (hi + lo) / 2, 2 / (hi - lo)
    methods = {
        "uncalibrated": lambda r: math.pi / 2 - math.atan2(r[1], r[0]),
        "thesis_min_max": lambda r: math.pi / 2 - math.atan2((r[1] - centre[1]) * scale[1],
                                                             (r[0] - centre[0]) * scale[0]),
        "ellipse_fit": fit.heading,
    }
    yaws = rng.uniform(-math.pi, math.pi, 2000)
    out = {}
    for name, heading in methods.items():
        err = [math.remainder(heading(raw(y)) - y, 2 * math.pi) for y in yaws]
        out[name] = math.degrees(math.sqrt(np.mean(np.square(err))))
    return out


def ekf_stream(rng, seconds):
    """Messages of a 0.4 m/s, 0.2 rad/s circle: odometry 50 Hz, magnetometer 15 Hz, GoT fixes 2.5 Hz."""
    msgs = []
    v, w = 0.4, 0.2
    twist_r = np.diag([1e-4, 1e-3])
    got_r = np.eye(2) * 0.004
    for k in range(int(seconds * 150)):
        t = k / 150.0
        yaw = w * t
        if k % 3 == 0:
            msgs.append((t, "odometry", (v + rng.normal(0, 0.01), w + rng.normal(0, 0.03)), twist_r))
        if k % 10 == 5:
            msgs.append((t, "magnetometer", (math.atan2(math.sin(yaw), math.cos(yaw)) + rng.normal(0, 0.03),), None))
        if k % 60 == 7:
            x, y = v / w * math.sin(yaw), v / w * (1 - math.cos(yaw))
            msgs.append((t, "got", (x + rng.normal(0, 0.06), y + rng.normal(0, 0.06)), got_r))
    return msgs


def ekf_rate(msgs):
    def run():
        ekf = FusionEKF()
        process = ekf.process
        for t, sensor, z, r in msgs:
            process(t, sensor, z, r)

    return best_rate(run, len(msgs))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="OUT", help="write the figures to this JSON file")
    parser.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    scale = 0.1 if args.quick else 1.0
    rng = np.random.default_rng(args.seed)

    ratios = rmse_over_crlb(rng, int(3000 * scale))
    ls_faulty, sp_faulty = baseline_comparison(rng, int(3000 * scale), faulty=True)
    ls_clean, sp_clean = baseline_comparison(rng, int(3000 * scale), faulty=False)
    msgs = ekf_stream(rng, 120 * scale)
    late = sorted(msgs, key=lambda m: m[0] + rng.uniform(0.0, 0.2))
    out = {
        "fixes_per_s": fix_rate(rng, int(20000 * scale)),
        "ekf_updates_per_s": ekf_rate(msgs),
        "ekf_updates_per_s_late_within_200ms": ekf_rate(late),
        "multilat_rmse_over_crlb": float(np.mean(list(ratios.values()))),
        "multilat_rmse_over_crlb_by_position": ratios,
        "nlos_exclusion_rate": nlos_rate(rng, int(8000 * scale), fault_memory=0.05),
        "nlos_exclusion_rate_without_fault_memory": nlos_rate(rng, int(8000 * scale), fault_memory=0.0),
        "moving_faulty_beacon_rmse_m": {"least_squares": ls_faulty, "thesis_sphere_projection": sp_faulty},
        "moving_clean_rmse_m": {"least_squares": ls_clean, "thesis_sphere_projection": sp_clean},
        "sphere_projection_rmse_m": sp_faulty,
        "heading_rmse_deg": heading_rmse_deg(rng),
        "range_sigma_m": SIGMA,
    }
    print(json.dumps(out, indent=2))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
