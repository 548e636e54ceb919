"""Figures of the measurement-domain assistance (issue 12) on a simulated run: the assisted tightly coupled client
against the client's best unassisted estimator, the range error the lead's map removes in the interference zones,
the filter's consistency (NEES) and how often it is worse than its best input."""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from assistloc_host.report.experiment_report import _on_route, interference_zone_mask
from assistloc_host.report.metrics import interpolate_truth

ASSISTED = "odom_mag_ranges_assisted"
TWIN = "odom_mag_ranges"  # the same filter without the lead's map: the baseline of its consistency figures
# The client's estimators that use no map of the lead's (the report-key rule: no "assisted"/"patched" in them).
UNASSISTED = ("odom_mag", "odom_mag_got", "odom_mag_ranges", "odom_mag_ranges_wheel_errors")
WORSE_MARGIN = 0.02  # m: the margin over the best input


def _errors(run, truth: np.ndarray, variant: str) -> tuple[np.ndarray, np.ndarray]:
    rows = _on_route(run, run.agent.bank.tracks[variant].array())
    if not len(rows):
        return rows[:, 0], rows[:, 0]
    xy = interpolate_truth(truth[:, 0], truth[:, 1:3], rows[:, 0])
    return rows[:, 0], np.hypot(*(rows[:, 1:3] - xy).T)


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err ** 2))) if len(err) else math.nan


def client_figures(result, scenario, run) -> dict:
    """The issue's keys for one client run."""
    truth = result.truth[run.cfg.id]
    rmse = {v: _rmse(_errors(run, truth, v)[1]) for v in (ASSISTED, *UNASSISTED)}
    best_v = min(UNASSISTED, key=lambda v: rmse[v] if math.isfinite(rmse[v]) else math.inf)
    out = {"client_assisted_rmse": round(rmse[ASSISTED], 4),
           "client_best_unassisted_rmse": round(rmse[best_v], 4), "best_unassisted": best_v,
           "ratio": round(rmse[ASSISTED] / rmse[best_v], 3),
           "rmse": {v: round(r, 4) for v, r in rmse.items()}}
    res = _range_residuals(scenario, run, truth)
    zone = zone_range_error(scenario, res)
    out["zone_range_err_reduction"], out["zone_ranges"], out["zone_range_err_raw_m"], out["zone_range_err_corrected_m"] = zone[0]
    out["all_range_err_reduction"], out["all_ranges"], out["all_range_err_raw_m"], out["all_range_err_corrected_m"] = zone[1]
    if res is not None:
        out["range_budget"] = range_error_budget(res["beacon"], res["raw"], res["correction"], res["correction_var"],
                                                 run.agent.cfg.range_sigma ** 2)
    t, err = _errors(run, truth, ASSISTED)
    if len(t):
        xy = interpolate_truth(truth[:, 0], truth[:, 1:3], t)
        out["worst_places"] = worst_places(t, err, xy)
    out["nees_mean"], out["nees_band"] = nees(run, truth)
    out["worse_than_best_input_fraction"] = worse_than_best_input(run, truth)
    out["unassisted_twin"] = {"variant": TWIN, "nees_mean": nees(run, truth, TWIN)[0],
                              "worse_than_best_input_fraction": worse_than_best_input(run, truth, TWIN)}
    return out


def _range_residuals(scenario, run, truth: np.ndarray) -> dict | None:
    """The assisted client's ranges on its route against the true geometric range from the true receiver position:
    arrays t, beacon, raw error, the map's correction and its variance, receiver x, y. None without ranges."""
    est = run.agent.bank.ranging[ASSISTED]
    rows = [r for r in est.ranges if run.t_start is not None and run.t_start <= r[0] <= run.t_end]
    if not rows:
        return None
    t = np.array([r[0] for r in rows])
    ox, oy, oz = run.cfg.receiver_offset
    x = np.interp(t, truth[:, 0], truth[:, 1])
    y = np.interp(t, truth[:, 0], truth[:, 2])
    yaw = np.interp(t, truth[:, 0], np.unwrap(truth[:, 3]))
    px, py = x + np.cos(yaw) * ox - np.sin(yaw) * oy, y + np.sin(yaw) * ox + np.cos(yaw) * oy
    beacons = {b.id: b for b in scenario.beacons}
    geo = np.array([math.sqrt((px[i] - beacons[r[1]].x) ** 2 + (py[i] - beacons[r[1]].y) ** 2
                              + (beacons[r[1]].z - oz) ** 2) for i, r in enumerate(rows)])
    return {"t": t, "beacon": np.array([r[1] for r in rows]), "raw": np.array([r[2] for r in rows]) - geo,
            "correction": np.array([r[3] for r in rows]), "correction_var": np.array([r[4] for r in rows]),
            "x": px, "y": py}


def zone_range_error(scenario, res: dict | None) -> tuple[tuple, tuple]:
    """1 - mean |corrected range error| / mean |raw range error| over the assisted client's ranges heard inside an
    interference zone (true receiver position), against the true geometric range; the same over every range. `res`:
    the client's range residuals (_range_residuals)."""
    none = (math.nan, 0, math.nan, math.nan)
    if res is None:
        return none, none
    raw = res["raw"]
    corrected = raw - res["correction"]
    inside = interference_zone_mask(scenario)(np.column_stack([res["x"], res["y"]]))

    def reduction(mask: np.ndarray) -> tuple:
        if not mask.any():
            return none
        a, b = float(np.mean(np.abs(raw[mask]))), float(np.mean(np.abs(corrected[mask])))
        return round(1.0 - b / a, 3), int(mask.sum()), round(a, 4), round(b, 4)
    return reduction(inside), reduction(np.ones(len(raw), bool))


def range_error_budget(beacon: np.ndarray, raw: np.ndarray, correction: np.ndarray, correction_var: np.ndarray,
                       range_var: float) -> dict:
    """Per beacon, the client's range errors (truth-based) before and after the lead's map, and whether the map's
    stated variance is the error's: `covered` the share of ranges the map corrected (variance > 0); over those,
    mean and mean |error| raw and corrected, and the z RMS of the corrected error on the stated variance (map's +
    the range's; 1 when honest: above 1 the map, or the range noise it assumes, is too sure)."""
    out = {}
    corrected = raw - correction
    for b in sorted(set(beacon.tolist())):
        k = beacon == b
        c = k & (correction_var > 0.0)
        row = {"ranges": int(k.sum()), "covered": round(float(c.sum() / k.sum()), 3),
               "raw_mean_m": round(float(raw[k].mean()), 4), "corrected_mean_m": round(float(corrected[k].mean()), 4)}
        if c.any():
            row.update({"covered_raw_abs_m": round(float(np.abs(raw[c]).mean()), 4),
                        "covered_corrected_abs_m": round(float(np.abs(corrected[c]).mean()), 4),
                        "map_sigma_median_m": round(float(np.median(np.sqrt(correction_var[c]))), 4),
                        "z_rms": round(float(np.sqrt(np.mean(corrected[c] ** 2 / (correction_var[c] + range_var)))), 3)})
        out[str(b)] = row
    return out


def worst_places(t: np.ndarray, err: np.ndarray, xy: np.ndarray, cell: float = 1.0, top: int = 3) -> dict:
    """Where the error's top 5 % happens: the `top` cells (cell m, by the true position) holding most of the samples
    above the p95, with their share of them and mean error, and the p95 itself."""
    if not len(err):
        return {}
    p95 = float(np.percentile(err, 95))
    bad = err >= p95
    keys = np.floor(xy[bad] / cell).astype(int)
    cells: dict[tuple[int, int], list[float]] = {}
    for k, e in zip(map(tuple, keys), err[bad]):
        cells.setdefault(k, []).append(float(e))
    ranked = sorted(cells.items(), key=lambda kv: -len(kv[1]))[:top]
    return {"p95_m": round(p95, 4), "cells": [
        {"x_m": [float(k[0] * cell), float((k[0] + 1) * cell)], "y_m": [float(k[1] * cell), float((k[1] + 1) * cell)],
         "share": round(len(v) / int(bad.sum()), 3), "mean_err_m": round(float(np.mean(v)), 4)} for k, v in ranked]}


def nees(run, truth: np.ndarray, variant: str = ASSISTED) -> tuple[float, tuple[float, float]]:
    """Mean position NEES of a tightly coupled filter over its route, and the 95 % chi-square band of the mean of
    that many independent 2-dof NEES values (consecutive values are correlated: the band is a lower bound on
    width)."""
    h = np.asarray(run.agent.bank.ranging[variant].history, float).reshape(-1, 7)
    h = _on_route(run, h)
    if not len(h):
        return math.nan, (math.nan, math.nan)
    xy = interpolate_truth(truth[:, 0], truth[:, 1:3], h[:, 0])
    d = h[:, 1:3] - xy
    det = h[:, 4] * h[:, 6] - h[:, 5] ** 2
    e = (h[:, 6] * d[:, 0] ** 2 - 2 * h[:, 5] * d[:, 0] * d[:, 1] + h[:, 4] * d[:, 1] ** 2) / det
    n = len(e)
    band = (chi2.ppf(0.025, 2 * n) / n, chi2.ppf(0.975, 2 * n) / n)
    return round(float(e.mean()), 3), (round(float(band[0]), 3), round(float(band[1]), 3))


def worse_than_best_input(run, truth: np.ndarray, variant: str = ASSISTED) -> float:
    """Share of the route's time the variant's error exceeds by WORSE_MARGIN the smaller of odometry +
    magnetometer's and the corrected GoT fix's (the fix nearest in time) stand-alone errors."""
    t, err = _errors(run, truth, variant)
    to, eo = _errors(run, truth, "odom_mag")
    tg, eg = _errors(run, truth, "got_patched")
    if not len(t) or not len(to):
        return math.nan
    best = np.interp(t, to, eo)
    if len(tg):
        i = np.clip(np.searchsorted(tg, t), 1, len(tg) - 1) if len(tg) > 1 else np.zeros(len(t), int)
        if len(tg) > 1:
            i = np.where(np.abs(tg[i - 1] - t) < np.abs(tg[i] - t), i - 1, i)
        best = np.minimum(best, eg[i])
    return round(float(np.mean(err > best + WORSE_MARGIN)), 4)


def assisted_figures(result, scenario) -> dict:
    """client id -> figures, for every client of the run that ran the assisted estimator."""
    return {rid: client_figures(result, scenario, run) for rid, run in result.robots.items()
            if run.cfg.role == "client" and ASSISTED in run.agent.bank.ranging}


# --- warehouse-long: the assisted client's error stays bounded while odometry + magnetometer grows ---------------
LONG_RUN_S = 1800.0  # s: the 30 minutes of driving
LONG_WINDOW_S = 600.0  # s: its "last 10 minutes"
LONG_P95_TARGET = 0.08  # m
STILL_DRIVING = 0.5  # a robot that drove less than this share of its first window's distance in the last one stopped


def _p95(err: np.ndarray) -> float:
    return round(float(np.percentile(err, 95)), 4) if len(err) else math.nan


def _window(t: np.ndarray, err: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return err[(t >= t0) & (t <= t1)]


def bounded_error_figures(tracks: dict[str, tuple[np.ndarray, np.ndarray]], t_start: float, t_end: float,
                          truth: np.ndarray | None = None, assisted: str = ASSISTED,
                          unassisted: tuple[str, ...] = UNASSISTED, dead_reckoning: str = "odom_mag") -> dict:
    """p95 position error over the first and the last LONG_WINDOW_S of a route, per estimator (`tracks`: variant ->
    (t, error)), and the dead-reckoning error's least-squares slope: whether the assisted error stays bounded
    (last-window p95 <= LONG_P95_TARGET after >= LONG_RUN_S of driving) while dead reckoning grows (its last-window
    p95 above its first-window p95 and a positive slope). With `truth` (rows t, x, y, ...): the distance driven in
    each window, and whether the robot still drove in the last one (an error that stays bounded while the robot
    stands still is not the target)."""
    route_s = t_end - t_start
    first, last = (t_start, t_start + LONG_WINDOW_S), (t_end - LONG_WINDOW_S, t_end)
    out: dict = {"route_s": round(route_s, 1), "long_enough": bool(route_s >= LONG_RUN_S)}
    if not out["long_enough"]:
        return {**out, "bounded": False, "target_met": False,
                "note": f"route shorter than {LONG_RUN_S / 60:.0f} min: not the long-run target"}
    p95 = {v: (_p95(_window(*tracks[v], *first)), _p95(_window(*tracks[v], *last)))
           for v in (assisted, *unassisted) if v in tracks}
    if assisted not in p95:
        return {**out, "note": f"no {assisted} track"}
    out["first10min_p95_m"], out["last10min_p95_m"] = p95[assisted]
    rest = [v for v in unassisted if v in p95 and math.isfinite(p95[v][1])]
    if rest:
        best = min(rest, key=lambda v: p95[v][1])
        out["best_unassisted_last10min"] = best
        out["best_unassisted_last10min_p95_m"] = p95[best][1]
        out["best_unassisted_first10min_p95_m"] = p95[best][0]
    out["unassisted_p95_m"] = {v: {"first10min": p95[v][0], "last10min": p95[v][1]} for v in rest}
    if dead_reckoning in p95:
        t, err = tracks[dead_reckoning]
        on = (t >= t_start) & (t <= t_end)
        out["odom_mag_first10min_p95_m"], out["odom_mag_last10min_p95_m"] = p95[dead_reckoning]
        slope = float(np.polyfit(t[on] - t_start, err[on], 1)[0]) * 60.0 if on.sum() > 1 else math.nan
        out["odom_mag_error_slope_m_per_min"] = round(slope, 5)
        out["odom_mag_grows"] = bool(p95[dead_reckoning][1] > p95[dead_reckoning][0] and slope > 0.0)
    if truth is not None:
        def driven(t0: float, t1: float) -> float:
            p = truth[(truth[:, 0] >= t0) & (truth[:, 0] <= t1), 1:3]
            return round(float(np.sum(np.hypot(*np.diff(p, axis=0).T))), 2) if len(p) > 1 else 0.0
        out["first10min_driven_m"], out["last10min_driven_m"] = driven(*first), driven(*last)
        out["still_driving"] = bool(out["last10min_driven_m"] >= STILL_DRIVING * out["first10min_driven_m"] > 0.0)
    out["bounded"] = bool(out["long_enough"] and out["last10min_p95_m"] <= LONG_P95_TARGET)
    out["target_met"] = bool(out["bounded"] and out.get("odom_mag_grows", False) and out.get("still_driving", True))
    return out


def long_run_figures(result, run) -> dict:
    """`bounded_error_figures` for one client run of a simulated experiment."""
    truth = result.truth[run.cfg.id]
    tracks = {v: _errors(run, truth, v) for v in (ASSISTED, *UNASSISTED) if v in run.agent.bank.tracks}
    t0 = run.t_start if run.t_start is not None else 0.0
    return bounded_error_figures(tracks, t0, run.t_end, np.asarray(truth, float))
