"""Capture a simulated run's client range-estimator inputs once, then replay them offline through the current code.

A full warehouse-long run takes 11-19 min here. The filters' inputs (odometry twists, compass headings, field
samples, ranges, record times) do not depend on any filter but the one the client steers by
(`odom_mag_ranges_assisted`): a replay of a changed variant is exact for every other one, and for that one it
is the change on the captured route (a full run also moves the route). `capture` runs the lockstep experiment once and pickles those inputs with the lead's shared cells (range-error
and magnetic maps, as each client's replica received them), the tracks and the truth. `replay` feeds them through
a fresh `RangeEstimator` built by the current code: the maps rebuilt from the captured cells (so a change of the
map's fit or lookup is replayed too) and the filter from the current `RangeFilterConfig`. With the code of the
capture, `replay --check` reproduces the run's assisted and twin tracks to the last bit.

The capture also keeps the occupancy map each client received (and the lead's own at the end); replay gives the
assisted map the detour mean from it (ranging.detour_mean, as `RobotAgent.use_map` does), `--no-occupancy` replays
the code before it, and the assisted variant's figures add the cost of its `correction` lookups over the route
(first pass and cached), and of the map's slope as the filter would ask for it (`correction_gradient`,
`correction_spread` at the replayed covariance). `--map-gradient` / `--map-spread` replay the assisted filter with the
map's slope in its range model (`RangeFilterConfig.map_gradient`, `.map_spread`; measured mixed, off by default:
docs/localization.md, "The range-error map in the measurement model"); `--variants` replays only those range variants.
`--map-offset SIGMA|SX,SY|measured|measured-xy|map` replays it with the map's reference offset state
(`RangeFilterConfig.map_offset_sigma`, measured mixed, off by default; `measured`: the lead's mapped reference error
against the truth, its RMS per axis, the same for x and y, `measured-xy` the RMS along x and along y; the
counterfactual of a map that carried its reference's honest covariance; `reference_error` prints it, the path
length over which it decorrelates and, in a capture of a lead that gives it, the shared covariance it stated; `map`:
the variances the captured cells carry, `RangeFilterConfig.map_offset_from_map`, a capture of a lead whose cells
carry them). `--filter FIELD=VALUE ...` (replay, budget) sets numeric and flag fields of the assisted filter's
`RangeFilterConfig` (the bias states' `bias_prior_sigmas`, `bias_drift_time`, `heading_bias_from_start=1`, ...).
`budget --variants` also takes EXACT_VARIANTS: the true heading with the filter's heading-bias state held at 0.
`--fine-magnetic-lengths` (replay, budget) fits the magnetic map's length scale on a finer grid
(`localization.magnetic_map.FINE_PRIOR_LENGTHS`; measured mixed, off by default); the magnetic heading's options of the
assisted filter are `--filter heading_bias_from_map=1 heading_map_spread=1`.

`zone OUT.pkl [--json J]` is what limits the interference zones' range-error reduction (`zone_budget`): the floor
an exact map leaves, the cost of looking it up at the estimate, the map's error per beacon at a zone's edge and
deeper inside. `--level-steps` replays the range maps with a sharp-edged level where it fits (`RangeErrorMap.level_steps`,
off by default).

`budget OUT.pkl [--json J]` is the assisted client's error budget: the replay with one input at a time replaced by
its truth (the simulator's noise-free range error as the map, the true heading, both) and with a map made of every
ping the lead took (the capture keeps them, with or without the reference check's consent), against its SLAM-fused
or its true pose (docs/localization.md, thesis-maze's error budget), also with the map's pose rule off or at another
share (`RangeErrorMapConfig.max_pose_share`: `every lead ping, SLAM-fused pose, no pose rule` / `, pose share 4`); `--variants` picks replays, among them the
exact error only behind an obstacle or in line of sight, or for one beacon (`PART_VARIANTS`, `PartlyExact`). Its
JSON adds `map_error_at_client` (`map_error`): each map's correction at the client's true receiver position against
the exact error, per beacon, line of sight or shadow, distance to the lead's cells and 1 m square, with z = error over
the stated sigma. `--amplitudes 0.25 0.5 0.75 1 1.25` replays the detour mean with its amplitude fitted
(ranging.detour_mean.OPEN_AMPLITUDES, the replay of `FingerprintConfig.detour_open_amplitudes`; measured, not
the default). `--per-obstacle` (replay, budget, zone) rebuilds the
detour mean with each obstacle crossed passed on its own and the excesses added up (`FingerprintConfig.detour_per_obstacle`;
off by default). `--detour-variance` (replay, budget, zone) adds the detour mean's part the lead's cells do not observe to
the range map's variance (`FingerprintConfig.detour_variance`, `RangeErrorMapConfig.detour_variance`; off by default).

Run: PYTHONPATH=host:protocol nice -n 10 .venv/bin/python bench/range_replay.py capture warehouse-long 1 OUT.pkl \
         --max-sim-s 2400 [--no-occupancy]
     PYTHONPATH=host:protocol nice -n 10 .venv/bin/python bench/range_replay.py replay OUT.pkl [--check] [--json J]
         [--no-occupancy] [--detour-blur N] [--map-gradient off|jacobian|input] [--map-spread cells|sigma|detour]
         [--map-offset SIGMA|SX,SY|measured|measured-xy] [--map-offset-length L] [--variants V ...]
         [--filter FIELD=VALUE ...]
     PYTHONPATH=host:protocol nice -n 10 .venv/bin/python bench/range_replay.py budget OUT.pkl [--json J]
         [--clients C ...] [--variants V ...] [--no-map-error] [--amplitudes A ...]
         [--filter FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pickle
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from assistloc_host.agent import estimators as E  # noqa: E402
from assistloc_host.localization import Beacon, BeaconTable  # noqa: E402
from assistloc_host.localization.magnetic_map import FINE_PRIOR_LENGTHS, MagneticMap  # noqa: E402
from assistloc_host.nav.occupancy import OccupancyMap  # noqa: E402
from assistloc_host.ranging.detour_mean import AMPLITUDES as DETOUR_AMPLITUDES  # noqa: E402
from assistloc_host.ranging.detour_mean import BLUR_CELLS, DetourMean  # noqa: E402
from assistloc_host.ranging.error_map import CellGPMap, RangeErrorMap  # noqa: E402
from assistloc_host.ranging.range_filter import MAP_GRADIENTS, MAP_SPREADS, RangeFilterConfig  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402

REPLAYED = ("odom_mag_ranges_assisted", "odom_mag_ranges", "odom_mag_ranges_wheel_errors")  # `replay`'s variants
INPUTS = ("range_odometry", "range_heading", "range_field", "range", "record")


def _logged(name: str):
    """EstimatorBank.<name> that also appends its arguments to the bank's `_inputs`."""
    original = getattr(E.EstimatorBank, name)

    def method(self, *args):
        self.__dict__.setdefault("_inputs", []).append((name, args))
        return original(self, *args)
    return method


def _sampling(original):
    """RobotAgent._on_range that also keeps, for a lead, RangeErrorMap.add's arguments for every range its bank
    took (reference check or not) and whether its SLAM had a recent scan: a map of every lead ping, offline."""
    from assistloc_host.agent.core import REFERENCE_SCAN_AGE_S

    def on_range(self, t, beacon_id, time_us):
        log = self.bank.__dict__.setdefault("_inputs", [])
        n = len(log)
        original(self, t, beacon_id, time_us)
        if self.role == "lead" and self.ready and len(log) > n and log[-1][0] == "range":
            ts, b, r, var = log[-1][1]
            at, cov, shared = self._range_reference(ts)
            self.__dict__.setdefault("_samples", []).append(
                (self._sample_at((at.x, at.y, at.yaw), ts, b, r, var, cov, shared),
                 ts - self._last_scan_t <= REFERENCE_SCAN_AGE_S))
            self.__dict__.setdefault("_sample_refs", []).append(
                (self.slam.scans_processed - 1, (at.x, at.y, at.yaw), ts, b, r, var, cov, shared))
    return on_range


def _lead_samples(agent) -> list:
    """The lead's captured pings; with `FingerprintConfig.reference_optimised`, re-placed as its map's were
    (`RobotAgent.place_on_optimised_trajectory`), so that the lead's reference is the one the map was built on."""
    samples = agent.__dict__.get("_samples", [])
    refs = agent.__dict__.get("_sample_refs", [])
    if not samples or not agent.cfg.fingerprint.reference_optimised:
        return samples
    moved = agent.optimised_poses([p[0] for p in refs], [p[1] for p in refs])
    return [(agent._sample_at(tuple(pose), *ref[2:]), recent) for (_, recent), ref, pose in zip(samples, refs, moved)]


def _cells(emap: CellGPMap) -> dict:
    return {ch: {k: c.as_tuple() for k, c in cells.items()} for ch, cells in emap.cells.items()}


def _occupancy(omap) -> tuple | None:
    """An OccupancyMap as plain data (cells, resolution, origin), or None."""
    return None if omap is None else (np.array(omap.data), omap.resolution, tuple(omap.origin))


def capture(scenario_name: str, seed: int, out: str, max_sim_s: float | None, occupancy: bool = True) -> None:
    from assistloc_host.experiment.lockstep import LockstepExperiment

    from assistloc_host.agent.core import RobotAgent

    for name in INPUTS:
        setattr(E.EstimatorBank, name, _logged(name))
    RobotAgent._on_range = _sampling(RobotAgent._on_range)
    if not occupancy:  # the clients' range maps take no physical mean from the map they plan on: the code before it
        RangeErrorMap.use_physical_mean = lambda self, mean, refit=True: None
    scenario = load_scenario(scenario_name)
    t0 = time.time()
    kw = {} if max_sim_s is None else {"max_sim_s": max_sim_s}
    with LockstepExperiment(scenario, seed=seed, progress=lambda s: print(s, flush=True), **kw) as ex:
        res = ex.run()
        data = {"scenario": scenario_name, "seed": seed, "notes": res.notes, "sim_s": res.sim_s,
                "truth": res.truth, "robots": {}}
        for rid, run in res.robots.items():
            a, bank = run.agent, run.agent.bank
            if run.cfg.role != "client" or not bank.ranging:
                continue
            est = next(iter(bank.ranging.values()))
            data["robots"][rid] = {
                "t_start": run.t_start, "t_end": run.t_end, "receiver_offset": tuple(run.cfg.receiver_offset),
                "inputs": bank.__dict__.get("_inputs", []),
                "initial_state": bank.base.initial_state, "initial_cov": bank.base.initial_covariance,
                "range_sigma": a.cfg.range_sigma, "mag_reference": a.mag_reference, "heading_var": est.heading_var,
                "range_cells": _cells(a.range_map), "range_config": a.range_map.config,
                "magnetic_cells": _cells(a.magnetic_map), "magnetic_config": a.magnetic_map.config,
                "tracks": {v: tr.array() for v, tr in bank.tracks.items()},
                "histories": {v: np.asarray(e.history) for v, e in bank.ranging.items()},
                "occupancy": _occupancy(getattr(a, "shared_occupancy", None)),
                "speed_of_sound": a.window.speed_of_sound}
        lead = next((r for r in res.robots.values() if r.cfg.role == "lead"), None)
        data["lead_occupancy"] = _occupancy(lead.agent.occupancy_map()) if lead is not None else None
        if lead is not None:  # (RangeErrorMap.add arguments, a scan at most REFERENCE_SCAN_AGE_S old) per ping
            data["lead"] = {"id": lead.cfg.id, "t_end": lead.t_end, "samples": _lead_samples(lead.agent)}
    with open(out, "wb") as fh:
        pickle.dump(data, fh)
    print(f"captured {out}: wall {time.time() - t0:.0f} s, sim {res.sim_s:.0f} s, notes {res.notes}")


def _rebuild(kind: type[CellGPMap], config, cells: dict) -> CellGPMap:
    """A replica as the client's: the captured cells installed, each channel's prior fitted."""
    from assistloc_host.ranging.error_map import CellSums

    m = kind(config)
    for ch, cs in cells.items():
        for k, c in cs.items():
            m.put_cell(ch, k, CellSums(*c))
    if cells:
        m.fit_prior()
    return m


AMPLITUDES = tuple(DETOUR_AMPLITUDES)  # the default solid obstacle; `--amplitudes ...` fits a share of its detour
PER_OBSTACLE = False  # `--per-obstacle`: FingerprintConfig.detour_per_obstacle, the detours of the obstacles added up


def detour_mean(d: dict, scenario, blur: int = BLUR_CELLS) -> DetourMean | None:
    """The physical mean the client's agent takes from the occupancy map it received (`use_map`); None without."""
    if d.get("occupancy") is None:
        return None
    data, resolution, origin = d["occupancy"]
    beacons = {str(b.id): (b.x, b.y, b.z) for b in scenario.beacons}
    return DetourMean(OccupancyMap(data, resolution, origin), beacons, d["receiver_offset"][2],
                      d["range_config"].cell, blur=blur, amplitudes=AMPLITUDES, per_obstacle=PER_OBSTACLE)


def reference_error(data: dict, scenario) -> dict:
    """The lead's reference where it mapped (the pings the map took: a recent scan, the check passed) against its
    true receiver position: RMS per axis, the per-axis sigma of an isotropic 2-D error, the stated sqrt(tr P)
    median, and the lead path length at which the error's correlation falls to 1/e."""
    lead = data.get("lead")
    if lead is None:
        return {}
    truth = np.asarray(data["truth"][lead["id"]])
    yaw_true = np.unwrap(truth[:, 3])
    offset = scenario.robot(lead["id"]).receiver_offset
    s = [a for a, r in lead["samples"] if r]
    xy = np.array([(a[2], a[3]) for a in s])
    e = xy - np.array([_true_receiver(offset, truth, yaw_true, a[1]) for a in s])
    stated = [math.sqrt(a[8][0][0] + a[8][1][1]) for a in s if a[8] is not None]
    shared = np.array([(a[10][0][0], a[10][1][1]) for a in s if len(a) > 10])  # the drift with the stated
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    e0 = e - e.mean(axis=0)
    length = None
    for step in np.arange(0.25, 40.0, 0.25):
        j = np.searchsorted(path, path + step)
        ok = j < len(path)
        if ok.sum() < 10:
            break
        c = np.sum(e0[ok] * e0[j[ok]]) / math.sqrt(np.sum(e0[ok] ** 2) * np.sum(e0[j[ok]] ** 2))
        if c < math.exp(-1.0):
            length = float(step)
            break
    return {"rms_xy_m": [round(float(v), 4) for v in np.sqrt(np.mean(e ** 2, axis=0))],
            "sigma_per_axis_m": round(float(np.sqrt(np.mean(e ** 2))), 4),
            "stated_sqrt_trace_median_m": round(float(np.median(stated)), 4) if stated else None,
            "decorrelation_path_m": length, "pings": len(s),
            "shared_stated_rms_xy_m": [round(float(v), 4) for v in np.sqrt(np.mean(shared, axis=0))] if len(shared)
            else None}


def estimator(d: dict, scenario, variant: str, rid: str, occupancy: bool = True,
              blur: int = BLUR_CELLS, overrides: dict | None = None) -> E.RangeEstimator:
    """A fresh range variant of client `rid`, configured as its agent configures it (`range_config`); with the
    captured occupancy map's detour mean unless `occupancy` is False (the code before it); `overrides`: fields of
    the filter's `RangeFilterConfig` set otherwise (the map's gradient, `--map-gradient`, `--map-spread`, `--filter`)."""
    assisted = E.RANGE_VARIANTS[variant]
    beacons = BeaconTable(Beacon(b.id, b.x, b.y, b.z) for b in scenario.beacons)
    rmap = _rebuild(RangeErrorMap, d["range_config"], d["range_cells"]) if assisted else None
    if rmap is not None and occupancy and (detour := detour_mean(d, scenario, blur)) is not None:
        rmap.use_physical_mean(detour)
    mmap = _rebuild(MagneticMap, d["magnetic_config"], d["magnetic_cells"]) if assisted else None
    config = E.range_config(variant, RangeFilterConfig(stated_sigma=d["range_sigma"]),
                            scenario.robot(rid).drive.wheel_base)
    if overrides:
        config = dataclasses.replace(config, **overrides)
    est = E.RangeEstimator(beacons, d["receiver_offset"][2], tuple(d["receiver_offset"][:2]), config,
                           d["heading_var"], rmap, mmap)
    est.heading_reference = d["mag_reference"]
    if variant in E.TWIN and config.twin_gate > 0.0:  # its twin, replayed beside it (`replay`)
        est.twin = estimator(d, scenario, E.TWIN[variant], rid, occupancy, blur)
    return est


def replay(d: dict, est: E.RangeEstimator, hooks: dict | None = None) -> np.ndarray:
    """The captured inputs through `est`, as EstimatorBank feeds them; its history (t, x, y, yaw, Pxx, Pxy, Pyy).
    `hooks`: input name -> callable for inputs of other names (the budget's). An estimator with a twin
    (`RangeFilterConfig.twin_gate`) has each input after its twin (as EstimatorBank feeds them)."""
    for name, a in d["inputs"]:
        if hooks and name in hooks:
            hooks[name](*a)
            continue
        if est.twin is not None:
            _feed(d, est.twin, name, a)
        _feed(d, est, name, a)
    return np.asarray(est.history, float).reshape(-1, 7)


def _feed(d: dict, est: E.RangeEstimator, name: str, a: tuple) -> None:
    """One captured input to `est`."""
    if name == "range_odometry":
        if not est.started:
            est.start(a[0], np.asarray(d["initial_state"])[:3], np.diag(np.asarray(d["initial_cov"])[:3]))
        est.odometry(*a[1:])
    elif name == "range_heading":
        est.heading(*a)
    elif name == "range_field":
        est.field(*a)
    elif name == "range":
        est.range(*a)
    elif name == "record" and est.started:
        p = est.pose_at(a[0])
        est.history.append((a[0], p.x, p.y, p.yaw, p.cov[0, 0], p.cov[0, 1], p.cov[1, 1]))


def correction_cost(est: E.RangeEstimator, hist: np.ndarray) -> dict:
    """µs per `correction` of the assisted map over the replayed positions and every beacon: the first pass (the
    physical mean's path geometry computed as it is met) and a second one (cached); then per `correction_gradient`
    and per `correction_spread` (at the replayed covariance), cached."""
    emap = est.error_map
    beacons = sorted(emap.cells)
    pts = hist[:, 1:3].tolist()
    out = {}
    for name in ("correction_first_us", "correction_us"):
        t0 = time.perf_counter()
        for x, y in pts:
            for b in beacons:
                emap.correction(b, x, y)
        out[name] = round((time.perf_counter() - t0) / max(len(pts) * len(beacons), 1) * 1e6, 2)
    # the map's slope as the filter asks for it (cached cells): central differences, and the statistical
    # linearisation over the replayed position covariance
    t0 = time.perf_counter()
    for x, y in pts:
        for b in beacons:
            emap.correction_gradient(b, x, y)
    out["correction_gradient_us"] = round((time.perf_counter() - t0) / max(len(pts) * len(beacons), 1) * 1e6, 2)
    covs = [((pxx, pxy), (pxy, pyy)) for pxx, pxy, pyy in hist[:, 4:7].tolist()]
    t0 = time.perf_counter()
    for (x, y), cov in zip(pts, covs):
        for b in beacons:
            emap.correction_spread(b, x, y, cov)
    out["correction_spread_us"] = round((time.perf_counter() - t0) / max(len(pts) * len(beacons), 1) * 1e6, 2)
    return out


def figures(d: dict, truth: np.ndarray, hist: np.ndarray) -> dict:
    """RMSE, p95, last-10-minute p95, mean position NEES over the client's route."""
    h = hist[(hist[:, 0] >= d["t_start"]) & (hist[:, 0] <= d["t_end"])]
    x = np.interp(h[:, 0], truth[:, 0], truth[:, 1])
    y = np.interp(h[:, 0], truth[:, 0], truth[:, 2])
    dx, dy = h[:, 1] - x, h[:, 2] - y
    e = np.hypot(dx, dy)
    det = h[:, 4] * h[:, 6] - h[:, 5] ** 2
    nees = (h[:, 6] * dx ** 2 - 2 * h[:, 5] * dx * dy + h[:, 4] * dy ** 2) / det
    last = h[:, 0] >= d["t_end"] - 600.0
    return {"rmse": round(float(np.sqrt(np.mean(e ** 2))), 4), "p95": round(float(np.percentile(e, 95)), 4),
            "last10min_p95": round(float(np.percentile(e[last], 95)), 4) if d["t_end"] - d["t_start"] > 1200 else None,
            "nees_mean": round(float(np.mean(nees)), 2), "worse_than_best_input": worse_than_best(d, truth, hist)}


def worse_than_best(d: dict, truth: np.ndarray, hist: np.ndarray) -> float:
    """report/assisted.py's worse_than_best_input_fraction of the replayed track against the captured odom_mag and
    got_patched tracks."""
    from types import SimpleNamespace

    from assistloc_host.report.assisted import ASSISTED, worse_than_best_input

    tracks = {v: SimpleNamespace(array=lambda a=a: a) for v, a in d["tracks"].items()}
    tracks[ASSISTED] = SimpleNamespace(array=lambda: hist[:, :4])
    run = SimpleNamespace(t_start=d["t_start"], t_end=d["t_end"],
                          agent=SimpleNamespace(bank=SimpleNamespace(tracks=tracks)))
    return worse_than_best_input(run, truth)


class ExactRangeError:
    """The simulator's noise-free range error at a receiver position as a range-error map (`correction`): the path
    excess over the straight line (diffraction, wall reflection; sim/got.py), the beacon's interference zones and
    the receivers' conversion with an assumed speed of sound against the air's at the range's time (`at`, set per
    range). Not in it: the noise, late echoes (random phases) and multipath jumps, which no map can hold."""

    def __init__(self, scenario, receiver_z: float, assumed_speed: float, sigma: float, length: float = 1.0) -> None:
        from assistloc_host.sim.got import GotReceiver

        self.p = scenario.got
        self.beacons = {str(b.id): b for b in scenario.beacons}
        self.z = receiver_z
        self.assumed = assumed_speed
        self.var, self.length = sigma ** 2, length
        self.rx = GotReceiver(self.p, scenario.beacons, 0, np.random.default_rng(0),
                              scenario.tall_obstacles(receiver_z))
        self.t = 0.0

    def at(self, t: float) -> None:
        self.t = t

    def error(self, beacon: str, x: float, y: float, t: float) -> float:
        from assistloc_host.sim.got import air_speed

        b = self.beacons[beacon]
        r, bpos = np.array([x, y, self.z]), np.array([b.x, b.y, b.z])
        true_d = float(np.linalg.norm(bpos - r))
        d = true_d + self.rx.path_excess(r, bpos)
        for zone in b.zones:
            if zone.area.contains(x, y):
                d = d * zone.scale + zone.bias
        return d * self.assumed / air_speed(self.p, t) - true_d

    def correction(self, beacon: str, x: float, y: float) -> tuple[float, float, float]:
        return self.error(beacon, x, y, self.t), self.var, self.length

    def shadowed(self, beacon: str, x: float, y: float) -> bool:
        """Whether the straight path from the beacon to a receiver at (x, y) is blocked (an NLOS detour)."""
        b = self.beacons[beacon]
        return self.rx.path_excess(np.array([x, y, self.z]), np.array([b.x, b.y, b.z])) > 0.0


class PartlyExact:
    """A range map that is the exact error (`ExactRangeError`) where `where(beacon, x, y)` holds and `base`'s
    elsewhere: which part of the map costs what."""

    def __init__(self, exact: ExactRangeError, base, where) -> None:
        self.exact, self.base, self.where = exact, base, where

    def correction(self, beacon: str, x: float, y: float) -> tuple[float, float, float]:
        if self.where(beacon, x, y):
            return self.exact.correction(beacon, x, y)
        return self.base.correction(beacon, x, y)


def lead_map(data: dict, d: dict, scenario, against_truth: bool, honest_cov: bool = False,
             pose_share: float | None = None) -> RangeErrorMap | None:
    """A client's range map made of every ping the lead took on its route (a recent scan, no reference check),
    against its SLAM-fused pose or (`against_truth`) its true one; fitted as the client's replica is. `honest_cov`:
    each sample's pose covariance replaced by the reference's measured error covariance over the route (from the
    truth: what an honest reference covariance would give the map). `pose_share`: the map's max_pose_share instead
    of the capture's (`RangeErrorMapConfig`; inf: every ping, its pose variance added)."""
    lead = data.get("lead")
    if lead is None:
        return None
    config = d["range_config"]
    if pose_share is not None:
        config = dataclasses.replace(config, max_pose_share=pose_share)
    m = RangeErrorMap(config)
    truth = np.asarray(data["truth"][lead["id"]])
    yaw_true = np.unwrap(truth[:, 3])
    offset = scenario.robot(lead["id"]).receiver_offset
    samples = [(a, r) for a, r in lead["samples"] if r and (lead["t_end"] is None or a[1] <= lead["t_end"])]
    cov = None
    if honest_cov and samples:
        true_xy = np.array([_true_receiver(offset, truth, yaw_true, a[1]) for a, _ in samples])
        err = np.array([(a[2], a[3]) for a, _ in samples]) - true_xy
        cov = err.T @ err / len(err)
    for args, _ in samples:
        t = args[1]
        if against_truth:
            args = (args[0], t, *_true_receiver(offset, truth, yaw_true, t), *args[4:8], None, args[9])
        elif cov is not None:
            args = (*args[:8], cov, args[9])
        m.add(*args)
    m.fit_prior()
    if (detour := detour_mean(d, scenario)) is not None:
        m.use_physical_mean(detour)
    return m


def _true_receiver(offset, truth: np.ndarray, yaw_true: np.ndarray, t: float) -> tuple[float, float]:
    """A robot's receiver position at t (its offset (x, y, z) in the base frame) from its true pose."""
    ox, oy = offset[0], offset[1]
    x, y = np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2])
    yaw = float(np.interp(t, truth[:, 0], yaw_true))
    c, s = math.cos(yaw), math.sin(yaw)
    return float(x + c * ox - s * oy), float(y + s * ox + c * oy)


BUDGET_VARIANTS = ("as run", "no map (odom_mag_ranges)", "true heading", "exact range error",
                   "exact range error + true heading", "every lead ping, SLAM-fused pose", "every lead ping, true pose")
PART_VARIANTS = ("exact in line of sight only", "exact in shelf shadow only")  # + "exact for beacon B only"
# The true heading as the filter should take it: "true heading" keeps the heading-bias state (a random walk from
# RangeFilterConfig.heading_bias_sigma, 0.2 rad), which reads the first true headings after the magnetometer's
# calibration spin as a compass bias and leaves the yaw the spin's odometry gave (thesis-maze seed 2 `client`: 4.4 deg
# off, docs/localization.md "What holds the exact-input client off"); with "unbiased" the state is held at 0.
UNBIASED_HEADING = {"heading_bias_sigma": 0.0, "heading_bias_rate": 0.0}
EXACT_VARIANTS = ("true heading, no heading bias", "exact range error + true heading, no heading bias")


def budget(data: dict, scenario, rid: str, sigma: float = 0.01, names=BUDGET_VARIANTS,
           overrides: dict | None = None) -> dict:
    """The assisted filter with one input at a time replaced by its truth: the exact range error as the map
    (σ `sigma`), the true heading (σ 1°) instead of the magnetic map's, both, and a map of every lead ping; with
    `names` from PART_VARIANTS (or "exact for beacon B only"), the exact error in a part of the map, the lead's
    elsewhere, or from EXACT_VARIANTS, the true heading with the filter's heading-bias state held at 0; `overrides` (`--filter`) fields of the assisted filter's
    `RangeFilterConfig`."""
    d = data["robots"][rid]
    truth = np.asarray(data["truth"][rid])
    yaw_true = np.unwrap(truth[:, 3])
    speed = _speed(d)
    out = {}
    variants = {"as run": {}, "no map (odom_mag_ranges)": {"variant": "odom_mag_ranges"},
                "true heading": {"heading": True}, "exact range error": {"exact": True},
                "exact range error + true heading": {"exact": True, "heading": True},
                "true heading, no heading bias": {"heading": True, "unbiased": True},
                "exact range error + true heading, no heading bias": {"exact": True, "heading": True,
                                                                      "unbiased": True},
                "every lead ping, SLAM-fused pose": {"lead": False},
                "every lead ping, true pose": {"lead": True},
                "every lead ping, SLAM-fused pose, its measured error covariance": {"lead": False, "honest": True},
                "every lead ping, SLAM-fused pose, no pose rule": {"lead": False, "share": math.inf},
                "every lead ping, SLAM-fused pose, pose share 4": {"lead": False, "share": 4.0},
                "exact in line of sight only": {"part": lambda ex: lambda b, x, y: not ex.shadowed(b, x, y)},
                "exact in shelf shadow only": {"part": lambda ex: lambda b, x, y: ex.shadowed(b, x, y)}}
    for b in scenario.beacons:
        variants[f"exact for beacon {b.id} only"] = {"part": lambda ex, only=str(b.id): lambda bb, x, y: bb == only}
    for name in names:
        v = variants[name]
        variant = v.get("variant", "odom_mag_ranges_assisted")
        over = overrides if E.RANGE_VARIANTS[variant] else None
        if v.get("unbiased"):
            over = {**(over or {}), **UNBIASED_HEADING}
        est = estimator(d, scenario, variant, rid, overrides=over)
        exact = None
        if v.get("exact") or "part" in v:
            exact = ExactRangeError(scenario, d["receiver_offset"][2], speed, sigma)
            est.error_map = exact if "part" not in v else PartlyExact(exact, est.error_map, v["part"](exact))
        if "lead" in v:
            est.error_map = lead_map(data, d, scenario, v["lead"], v.get("honest", False), v.get("share"))
            if est.error_map is None:
                continue
        inputs = d["inputs"]
        if v.get("heading"):
            est.magnetic_map, est.heading_var = None, math.radians(1.0) ** 2
            inputs = [(n, (a[0], float(np.interp(a[0], truth[:, 0], yaw_true))) if n == "range_heading" else a)
                      for n, a in inputs]
        if exact is not None:
            inputs = [x for n, a in inputs for x in ((("_at", (a[0],)),) if n == "range" else ()) + ((n, a),)]
        hist = replay({**d, "inputs": inputs}, est, {"_at": exact.at} if exact is not None else None)
        out[name] = figures(d, truth, hist)
        print(rid, name, out[name], flush=True)
    return out


def _speed(d: dict) -> float:
    speed = d.get("speed_of_sound")
    if speed is None:
        from assistloc_host.localization import speed_of_sound
        speed = speed_of_sound()
    return speed


def map_error(data: dict, scenario, rid: str, maps: dict | None = None, place_cell: float = 1.0) -> dict:
    """A map's error at the client: per range the client heard, the map's correction at its TRUE receiver
    position against the simulator's noise-free error there (`ExactRangeError`), per beacon and per place (line
    of sight or shelf shadow, the distance to the beacon's nearest lead cell, `place_cell` squares), with z the
    error over the map's stated σ (1 if the variance is honest). `maps`: name -> map (default: as run, and every
    lead ping against the SLAM-fused and the true pose). Also the noise left: measured - geometric - exact."""
    d = data["robots"][rid]
    truth = np.asarray(data["truth"][rid])
    yaw_true = np.unwrap(truth[:, 3])
    exact = ExactRangeError(scenario, d["receiver_offset"][2], _speed(d), 0.01)
    if maps is None:
        maps = {"as run": estimator(d, scenario, "odom_mag_ranges_assisted", rid).error_map,
                "every lead ping, SLAM-fused pose": lead_map(data, d, scenario, False),
                "every lead ping, true pose": lead_map(data, d, scenario, True)}
        maps = {k: m for k, m in maps.items() if m is not None}
    beacons = {b.id: b for b in scenario.beacons}
    dz = {b.id: b.z - d["receiver_offset"][2] for b in scenario.beacons}
    rows = []  # (t, beacon, x, y, exact, noise, shadowed)
    for name, a in d["inputs"]:
        if name != "range" or not d["t_start"] <= a[0] <= d["t_end"] or a[1] not in beacons:
            continue
        t, bid, r = a[0], a[1], a[2]
        x, y = _true_receiver(d["receiver_offset"], truth, yaw_true, t)
        b = beacons[bid]
        e = exact.error(str(bid), x, y, t)
        geo = math.sqrt((x - b.x) ** 2 + (y - b.y) ** 2 + dz[bid] ** 2)
        rows.append((t, bid, x, y, e, r - geo - e, exact.shadowed(str(bid), x, y)))
    t_, bid_, x_, y_, e_, noise_, shadow_ = (np.array(c) for c in zip(*rows))
    out: dict = {"noise": {}}
    for bid in sorted(beacons):
        n = noise_[bid_ == bid]
        if len(n):
            med = float(np.median(n))
            out["noise"][str(bid)] = {"median_m": round(med, 4),
                                      "core_sigma_m": round(1.4826 * float(np.median(np.abs(n - med))), 4),
                                      "late_share": round(float(np.mean(n > 0.2)), 4)}
    for mname, m in maps.items():
        corr = np.array([m.correction(str(b), x, y) for b, x, y in zip(bid_, x_, y_)])
        mean, var = corr[:, 0], corr[:, 1]
        covered = var > 0.0
        err = mean - e_
        z = np.where(covered, err / np.sqrt(np.where(covered, var, 1.0)), np.nan)
        near = _nearest_cell(m, bid_, x_, y_)

        def stats(sel: np.ndarray) -> dict:
            sel = sel & covered
            if not sel.any():
                return {"ranges": 0}
            return {"ranges": int(sel.sum()), "err_rms_m": round(float(np.sqrt(np.mean(err[sel] ** 2))), 4),
                    "err_mean_m": round(float(np.mean(err[sel])), 4),
                    "sigma_median_m": round(float(np.median(np.sqrt(var[sel]))), 4),
                    "z_rms": round(float(np.sqrt(np.mean(z[sel] ** 2))), 2),
                    "exact_rms_m": round(float(np.sqrt(np.mean(e_[sel] ** 2))), 4)}

        res = {"all": stats(np.ones(len(err), bool)), "covered_share": round(float(covered.mean()), 3),
               "line_of_sight": stats(~shadow_), "shelf_shadow": stats(shadow_), "beacons": {}, "from_lead_cells": {},
               "places": []}
        for bid in sorted(beacons):
            sb = bid_ == bid
            res["beacons"][str(bid)] = {"all": stats(sb), "line_of_sight": stats(sb & ~shadow_),
                                        "shelf_shadow": stats(sb & shadow_), "shadow_share": round(float(
                                            shadow_[sb].mean()), 3) if sb.any() else None}
        for lo, hi in ((0.0, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, math.inf)):
            res["from_lead_cells"][f"{lo}-{hi} m"] = stats((near >= lo) & (near < hi))
        # the squares holding most of the squared map error (covered ranges), and each one's worst beacon
        keys = np.floor(np.column_stack([x_, y_]) / place_cell).astype(int)
        sq = np.where(covered, err ** 2, 0.0)
        total = float(sq.sum())
        places: dict = {}
        for i, (kx, ky) in enumerate(map(tuple, keys)):
            p = places.setdefault((kx, ky), {})
            p[int(bid_[i])] = p.get(int(bid_[i]), 0.0) + sq[i]
        ranked = sorted(places.items(), key=lambda kv: -sum(kv[1].values()))[:8]
        for (kx, ky), per in ranked:
            sel = (keys[:, 0] == kx) & (keys[:, 1] == ky)
            worst = max(per, key=per.get)
            res["places"].append({"x": [kx * place_cell, (kx + 1) * place_cell],
                                  "y": [ky * place_cell, (ky + 1) * place_cell],
                                  "share_of_sq_err": round(sum(per.values()) / total, 3) if total else 0.0,
                                  "worst_beacon": worst, "worst_beacon_share": round(per[worst] / total, 3),
                                  "all": stats(sel), "worst": stats(sel & (bid_ == worst))})
        # how slowly the map error changes along the route: correlation of one beacon's error 5 s apart
        lag = []
        for bid in sorted(beacons):
            sb = (bid_ == bid) & covered
            if sb.sum() > 50:
                tt, ee = t_[sb], err[sb] - err[sb].mean()
                shifted = np.interp(tt + 5.0, tt, ee)
                ok = tt + 5.0 <= tt[-1]
                lag.append(float(np.corrcoef(ee[ok], shifted[ok])[0, 1]))
        res["corr_5s_median"] = round(float(np.median(lag)), 2) if lag else None
        out[mname] = res
        print(rid, mname, json.dumps({k: res[k] for k in ("all", "line_of_sight", "shelf_shadow")}), flush=True)
    return out


def zone_budget(data: dict, scenario, rid: str, edge: float = 0.5) -> dict:
    """What limits `zone_range_err_reduction` (report/assisted.py: 1 - mean |raw - correction| / mean |raw| over the
    assisted client's ranges heard inside an interference zone at its true receiver position): the replayed
    reduction as run, and with the correction replaced by the simulator's noise-free error (`ExactRangeError`) at
    the true receiver position (the floor the white noise, late echoes and multipath leave: no map does better), by
    it at the filter's estimated position, and by the map at the true position; per beacon, within `edge` m of a
    zone's boundary or deeper inside, the share of the raw error each correction leaves beyond the noise
    (mean |raw - correction| - |raw - exact| over the zone's mean |raw| sum), the map's RMS error against the exact
    one and the ranges the map does not cover; `reduction_zone_beacon_only`: the reductions over the ranges of the
    beacon whose zone it is alone."""
    d = data["robots"][rid]
    truth = np.asarray(data["truth"][rid])
    yaw_true = np.unwrap(truth[:, 3])
    est = estimator(d, scenario, "odom_mag_ranges_assisted", rid)
    hist = replay(d, est)
    exact = ExactRangeError(scenario, d["receiver_offset"][2], _speed(d), 0.01)
    beacons = {b.id: b for b in scenario.beacons}
    areas = [z.area for b in scenario.beacons for z in b.zones]
    rows = [r for r in est.ranges if d["t_start"] <= r[0] <= d["t_end"] and r[1] in beacons]
    t = np.array([r[0] for r in rows])
    bid = np.array([r[1] for r in rows])
    applied = np.array([r[3] for r in rows])
    covered = np.array([r[4] for r in rows]) > 0.0
    true_xy = np.array([_true_receiver(d["receiver_offset"], truth, yaw_true, tt) for tt in t])
    (ox, oy), oz = d["receiver_offset"][:2], d["receiver_offset"][2]
    hx, hy = (np.interp(t, hist[:, 0], hist[:, k]) for k in (1, 2))
    hyaw = np.interp(t, hist[:, 0], np.unwrap(hist[:, 3]))
    est_xy = np.column_stack([hx + np.cos(hyaw) * ox - np.sin(hyaw) * oy, hy + np.sin(hyaw) * ox + np.cos(hyaw) * oy])
    geo = np.array([math.sqrt((x - beacons[b].x) ** 2 + (y - beacons[b].y) ** 2 + (beacons[b].z - oz) ** 2)
                    for (x, y), b in zip(true_xy, bid)])
    raw = np.array([r[2] for r in rows]) - geo
    corrections = {"as run": applied,
                   "exact at the true position (floor)": np.array(
                       [exact.error(str(b), x, y, tt) for (x, y), b, tt in zip(true_xy, bid, t)]),
                   "exact at the estimate": np.array(
                       [exact.error(str(b), x, y, tt) for (x, y), b, tt in zip(est_xy, bid, t)]),
                   "map at the true position": np.array(
                       [est.error_map.correction(str(b), x, y)[0] for (x, y), b in zip(true_xy, bid)])}
    inside = np.array([any(a.contains(x, y) for a in areas) for x, y in true_xy], bool)
    if not inside.any():
        return {"zone_ranges": 0}
    # distance to the nearest zone boundary (circles: |r - radius|; other shapes: not split)
    circles = [((z.area.cx, z.area.cy), z.area.radius) for b in scenario.beacons for z in b.zones
               if hasattr(z.area, "radius")]
    to_edge = np.full(len(t), math.inf)
    for (cx, cy), rad in circles:
        to_edge = np.minimum(to_edge, np.abs(np.hypot(true_xy[:, 0] - cx, true_xy[:, 1] - cy) - rad))
    floor = corrections["exact at the true position (floor)"]
    noise = raw - floor
    total = float(np.sum(np.abs(raw[inside])))
    out: dict = {"figures": figures(d, truth, hist), "zone_ranges": int(inside.sum()),
                 "raw_mean_abs_m": round(total / inside.sum(), 4),
                 "noise_mean_abs_m": round(float(np.mean(np.abs(noise[inside]))), 4),
                 "noise_late_share": round(float(np.mean(noise[inside] > 0.2)), 4), "reduction": {}, "parts": {}}
    # the same over the ranges of the beacon whose zone it is only (the metric counts every beacon heard there)
    own = np.array([any(z.area.contains(x, y) for z in beacons[b].zones) for (x, y), b in zip(true_xy, bid)], bool)
    out["reduction_zone_beacon_only"] = {}
    for name, c in corrections.items():
        out["reduction"][name] = round(1.0 - float(np.sum(np.abs(raw[inside] - c[inside]))) / total, 4)
        if own.any():
            out["reduction_zone_beacon_only"][name] = round(
                1.0 - float(np.sum(np.abs(raw[own] - c[own])) / np.sum(np.abs(raw[own]))), 4)
    for b in sorted(beacons):
        for part, sel in ((f"within {edge} m of the edge", to_edge < edge), ("deeper inside", to_edge >= edge)):
            m = inside & (bid == b) & sel
            if not m.any():
                continue
            row = {"ranges": int(m.sum()), "uncovered": int((m & ~covered).sum())}
            for name in ("as run", "map at the true position", "exact at the estimate"):
                row[f"{name}: left beyond the noise"] = round(
                    float(np.sum(np.abs(raw[m] - corrections[name][m]) - np.abs(noise[m]))) / total, 4)
            row["map_err_rms_m"] = round(float(np.sqrt(np.mean((applied[m] - floor[m]) ** 2))), 4)
            out["parts"][f"{b} {part}"] = row
    return out


def _nearest_cell(m, bid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance (m) from each point to the nearest cell centre of its beacon in map `m` (inf: none)."""
    cells = getattr(m, "cells", {})
    out = np.full(len(x), math.inf)
    cs = getattr(getattr(m, "config", None), "cell", 0.2)
    for b in np.unique(bid):
        keys = list(cells.get(str(b), {}))
        if not keys:
            continue
        c = (np.array(keys, float) + 0.5) * cs
        sel = bid == b
        p = np.column_stack([x[sel], y[sel]])
        best = np.full(len(p), math.inf)
        for i in range(0, len(c), 500):
            dd = np.min(np.hypot(p[:, None, 0] - c[None, i:i + 500, 0], p[:, None, 1] - c[None, i:i + 500, 1]), 1)
            best = np.minimum(best, dd)
        out[sel] = best
    return out


def _flag(text: str) -> bool:
    if text.lower() not in ("0", "1", "true", "false"):
        raise ValueError(text)
    return text.lower() in ("1", "true")


NUMERIC_FIELDS = {f.name: {"float": float, "int": int, "bool": _flag}[f.type] for f in dataclasses.fields(RangeFilterConfig)
                  if f.type in ("float", "int", "bool")}


def filter_field(text: str) -> tuple[str, float]:
    """`--filter FIELD=VALUE`: a numeric or flag field of RangeFilterConfig and its value."""
    name, _, value = text.partition("=")
    kind = NUMERIC_FIELDS.get(name)
    if kind is None:
        raise argparse.ArgumentTypeError(f"{name!r} is not a numeric RangeFilterConfig field "
                                         f"({', '.join(NUMERIC_FIELDS)})")
    try:
        return name, kind(value)
    except ValueError:
        what = {int: "n integer", _flag: " flag (0, 1, true, false)"}.get(kind, " number")
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a{what}") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("scenario")
    c.add_argument("seed", type=int)
    c.add_argument("out")
    c.add_argument("--max-sim-s", type=float, default=None,
                   help="sim-time limit (the experiment's default is 900 s; warehouse-long needs its 2,400 s)")
    c.add_argument("--no-occupancy", action="store_true",
                   help="run without the occupancy map's detour mean (the route of the code before it)")
    b = sub.add_parser("budget", help="the assisted client's error budget: one input at a time as its truth")
    b.add_argument("capture")
    b.add_argument("--json", default=None)
    b.add_argument("--clients", nargs="*", default=None)
    b.add_argument("--variants", nargs="*", default=None,
                   help=f"which replays (default: {', '.join(BUDGET_VARIANTS)}); also {', '.join(PART_VARIANTS)}, "
                        "'exact for beacon B only'; 'none': only the map's error at the clients")
    b.add_argument("--no-map-error", action="store_true", help="skip the map's error at the clients' positions")
    z = sub.add_parser("zone", help="what limits the interference zones' range-error reduction (zone_budget)")
    z.add_argument("capture")
    z.add_argument("--json", default=None)
    z.add_argument("--clients", nargs="*", default=None)
    r = sub.add_parser("replay")
    r.add_argument("capture")
    r.add_argument("--check", action="store_true", help="compare with the captured tracks (same code: equal)")
    r.add_argument("--clients", nargs="*", default=None)
    r.add_argument("--json", default=None)
    r.add_argument("--detour-blur", type=int, default=BLUR_CELLS, help="the detour mean's averaging, cells each side")
    r.add_argument("--map-gradient", choices=MAP_GRADIENTS, default=None,
                   help="how the map's gradient enters the range model (RangeFilterConfig.map_gradient; default: its "
                        "default)")
    r.add_argument("--map-spread", choices=MAP_SPREADS, default=None,
                   help="where the map's slope comes from (RangeFilterConfig.map_spread; default: its default)")
    r.add_argument("--variants", nargs="*", default=None, help=f"which range variants (default: {', '.join(REPLAYED)})")
    r.add_argument("--map-offset", default=None,
                   help="the map's reference offset state's sigma (m; SIGMA or SX,SY along the map's x, y), or "
                        "'measured' / 'measured-xy' (the lead's reference error against the truth, the same on both "
                        "axes / per axis; RangeFilterConfig.map_offset_sigma, default off), or 'map' (the reference "
                        "covariance the captured cells carry; RangeFilterConfig.map_offset_from_map)")
    r.add_argument("--map-offset-length", type=float, default=None,
                   help="its decorrelation length along the path (m; default RangeFilterConfig's)")
    r.add_argument("--no-occupancy", action="store_true",
                   help="replay without the captured occupancy map's detour mean (the code before it)")
    for p in (b, r):
        p.add_argument("--filter", nargs="*", type=filter_field, default=[], metavar="FIELD=VALUE",
                       help="numeric fields of the assisted filter's RangeFilterConfig set otherwise, e.g. "
                            "bias_prior_sigmas=0.01 bias_drift_time=1e9")
        p.add_argument("--fine-magnetic-lengths", action="store_true",
                       help="fit the magnetic map's length scale on localization.magnetic_map.FINE_PRIOR_LENGTHS "
                            "(measured mixed, off by default)")
    for p in (b, r, z):
        p.add_argument("--level-steps", action="store_true",
                       help="fit the range maps with a sharp-edged level where it fits better (RangeErrorMap.level_steps;"
                            " measured mixed, off by default)")
        p.add_argument("--amplitudes", nargs="*", type=float, default=None,
                       help="the detour mean's amplitudes the fit chooses from (default: ranging.detour_mean's, 1 "
                            "only, a solid obstacle)")
        p.add_argument("--per-obstacle", action="store_true",
                       help="the detour mean per obstacle crossed, added up (FingerprintConfig.detour_per_obstacle, "
                            "DetourMean's per_obstacle; off by default)")
        p.add_argument("--detour-variance", action="store_true",
                       help="the detour mean's part the lead's cells do not observe as the range map's variance "
                            "(FingerprintConfig.detour_variance, RangeErrorMapConfig's; off by default)")
    args = ap.parse_args()
    if hasattr(args, "filter"):
        args.filter = dict(args.filter)
    if getattr(args, "amplitudes", None):
        global AMPLITUDES
        AMPLITUDES = tuple(args.amplitudes)
    if getattr(args, "per_obstacle", False):
        global PER_OBSTACLE
        PER_OBSTACLE = True
    if getattr(args, "fine_magnetic_lengths", False):
        MagneticMap.prior_lengths = FINE_PRIOR_LENGTHS
    if getattr(args, "level_steps", False):
        RangeErrorMap.level_steps = True
    if args.cmd == "capture":
        capture(args.scenario, args.seed, args.out, args.max_sim_s, not args.no_occupancy)
        return
    with open(args.capture, "rb") as fh:
        data = pickle.load(fh)
    scenario = load_scenario(data["scenario"])
    if getattr(args, "detour_variance", False):  # every client's range map as its agent configures it with the option
        for d in data["robots"].values():
            d["range_config"] = dataclasses.replace(d["range_config"], detour_variance=True)
    out = {}
    if args.cmd == "zone":
        for rid in data["robots"]:
            if not args.clients or rid in args.clients:
                out[rid] = zone_budget(data, scenario, rid)
                print(rid, json.dumps(out[rid], indent=1), flush=True)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1)
        return
    if args.cmd == "budget":
        for rid in data["robots"]:
            if not args.clients or rid in args.clients:
                names = BUDGET_VARIANTS if args.variants is None else [v for v in args.variants if v != "none"]
                out[rid] = budget(data, scenario, rid, names=names, overrides=args.filter)
                if not args.no_map_error:
                    out[rid]["map_error_at_client"] = map_error(data, scenario, rid)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1)
        return
    reference = reference_error(data, scenario)
    print("lead reference", reference, flush=True)
    out["lead_reference"] = reference
    offset = None
    if args.map_offset == "measured":
        offset = (reference["sigma_per_axis_m"],) * 2
    elif args.map_offset == "measured-xy":
        offset = tuple(reference["rms_xy_m"])
    elif args.map_offset is not None and args.map_offset != "map":
        sx, _, sy = args.map_offset.partition(",")
        offset = (float(sx), float(sy or sx))
    for rid, d in data["robots"].items():
        if args.clients and rid not in args.clients:
            continue
        truth = np.asarray(data["truth"][rid])
        out[rid] = {}
        for variant in args.variants or REPLAYED:
            t0 = time.perf_counter()
            overrides = {k: v for k, v in (("map_gradient", args.map_gradient), ("map_spread", args.map_spread),
                                           ("map_offset_length", args.map_offset_length))
                         if v is not None}
            if offset is not None and E.RANGE_VARIANTS[variant]:
                overrides["map_offset_sigma"] = offset
            if args.map_offset == "map" and E.RANGE_VARIANTS[variant]:
                overrides["map_offset_from_map"] = True
            if E.RANGE_VARIANTS[variant]:
                overrides.update(args.filter)
            est = estimator(d, scenario, variant, rid, not args.no_occupancy, args.detour_blur, overrides)
            hist = replay(d, est)
            f = figures(d, truth, hist)
            if est.error_map is not None:
                est.error_map.clear_caches()  # the first pass as a client meets it
                f.update(correction_cost(est, hist))
                f["detour_heights"] = {b: h[3] for b, h in est.error_map.hyper.items()}
            f["replay_s"] = round(time.perf_counter() - t0, 1)
            if args.check and variant in d["histories"]:  # a variant new since the capture has no run to match
                rec = np.asarray(d["histories"][variant], float).reshape(-1, 7)
                n = min(len(rec), len(hist))
                f["max_diff_to_run"] = float(np.max(np.abs(rec[:n] - hist[:n]))) if n else math.nan
                f["rows_run_replay"] = (len(rec), len(hist))
            out[rid][variant] = f
            print(rid, variant, f, flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
