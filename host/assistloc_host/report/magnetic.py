"""Figures of the magnetic map (issue 12 item 2) on a simulated run: a client's heading error with the lead's map
(the assisted range filter's heading, angle of the mapped field minus angle of the measured one) and without it
(the calibrated compass, north - angle of the same measured field), where the map covers, on the same run. Also
the compass as the unassisted twin takes it: its magnitude gate drops the most disturbed samples, so that stream
is a subset (`..._gated`)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.report.assisted import ASSISTED, TWIN

# The map covers a place when its own heading uncertainty there is below this: a few times the 2 degree the
# compass is fused with, well under the building's 17-45 degree p95 (docs/localization.md).
COVER_STD_DEG = 5.0


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _p95_deg(e: np.ndarray, centred: bool) -> float:
    if not len(e):
        return math.nan
    if centred:  # the magnetometer's own constant offset out: that is the filter's heading-bias state's job
        e = _wrap(e - math.atan2(np.mean(np.sin(e)), np.mean(np.cos(e))))
    return round(float(np.degrees(np.percentile(np.abs(e), 95))), 2)


def _mean_deg(e: np.ndarray) -> float:
    """Circular mean (deg): the constant offset a heading-bias state has to learn."""
    return round(math.degrees(math.atan2(np.mean(np.sin(e)), np.mean(np.cos(e)))), 2) if len(e) else math.nan


def heading_figures(run, truth: np.ndarray, cover_std_deg: float = COVER_STD_DEG) -> dict:
    """heading_err_deg_p95 without and with the map over the route's covered places (true position), each
    magnetometer's constant offset removed (and, as `..._raw`, not removed); the filters' own yaw error too."""
    bank = run.agent.bank
    mmap = run.agent.magnetic_map
    if ASSISTED not in bank.ranging or TWIN not in bank.ranging:
        return {}
    t0, t1 = run.t_start, run.t_end if run.t_end is not None else math.inf
    if t0 is None or not mmap.ready:
        return {"note": "no magnetic map in use"}
    yaw_true = np.unwrap(truth[:, 3])
    max_std = math.radians(cover_std_deg)

    def on_route(rows, columns: int = 3) -> np.ndarray:
        a = np.asarray(rows, float).reshape(-1, columns)
        return a[(a[:, 0] >= t0) & (a[:, 0] <= t1)]

    def covered(t: np.ndarray) -> np.ndarray:
        x, y = np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2])
        return np.array([mmap.covers(a, b, max_std) for a, b in zip(x, y)], bool)

    def heading_err(rows: np.ndarray) -> np.ndarray:
        return _wrap(rows[:, 1] - np.interp(rows[:, 0], truth[:, 0], yaw_true))

    everything = on_route(bank.ranging[ASSISTED].mapped, 5)
    mapped = everything[covered(everything[:, 0])]
    north = run.agent.mag.north_yaw - run.agent.mag.declination
    compass = np.column_stack([mapped[:, 0], north - np.arctan2(mapped[:, 4], mapped[:, 3])])
    gated = on_route(bank.ranging[TWIN].headings)
    gated = gated[covered(gated[:, 0])]
    e_map, e_raw, e_gated = heading_err(mapped), heading_err(compass), heading_err(gated)
    z = e_map - math.atan2(np.mean(np.sin(e_map)), np.mean(np.cos(e_map))) if len(e_map) else e_map
    out = {"heading_err_deg_p95": {"without_map": _p95_deg(e_raw, True), "with_map": _p95_deg(e_map, True)},
           "heading_err_deg_p95_offset_kept": {"without_map": _p95_deg(e_raw, False),
                                               "with_map": _p95_deg(e_map, False)},
           "heading_err_deg_p95_gated": {"compass_as_the_twin_takes_it": _p95_deg(e_gated, True),
                                         "samples": len(e_gated)},
           "heading_offset_deg": {"without_map": _mean_deg(e_raw), "with_map": _mean_deg(e_map)},
           "heading_samples_covered": len(e_map),
           "covered_fraction": round(len(mapped) / max(len(everything), 1), 3),
           "cover_std_deg": cover_std_deg,
           "heading_z_rms": round(float(np.sqrt(np.mean(_wrap(z) ** 2 / mapped[:, 2]))), 3) if len(z) else math.nan}
    w, m = out["heading_err_deg_p95"]["without_map"], out["heading_err_deg_p95"]["with_map"]
    out["heading_p95_ratio"] = round(m / w, 3) if w and math.isfinite(w) and math.isfinite(m) else math.nan
    out["filter_yaw_err_deg_p95"] = {v: _track_yaw_p95(run, truth, v, yaw_true) for v in (TWIN, ASSISTED)}
    earth = mmap.earth_field()
    out["earth_field_fitted_gauss"] = [round(earth[0], 4), round(earth[1], 4)]
    return out


def _track_yaw_p95(run, truth: np.ndarray, variant: str, yaw_true: np.ndarray) -> float:
    """p95 |yaw error| (deg) of a filter's track over the route (its heading-bias state takes constants)."""
    rows = run.agent.bank.tracks[variant].array()
    t1 = run.t_end if run.t_end is not None else math.inf
    rows = rows[(rows[:, 0] >= run.t_start) & (rows[:, 0] <= t1)]
    if not len(rows):
        return math.nan
    e = _wrap(rows[:, 3] - np.interp(rows[:, 0], truth[:, 0], yaw_true))
    return _p95_deg(e, False)


def magnetic_figures(result) -> dict:
    """client id -> heading figures, for every client of the run that ran the assisted estimator."""
    return {rid: heading_figures(run, result.truth[rid]) for rid, run in result.robots.items()
            if run.cfg.role == "client" and ASSISTED in run.agent.bank.ranging}
