"""Client range estimator: the real Labyrinth UWB set, generated non-Gaussian logs, the online filter, the CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from assistloc_host.cli import main
from assistloc_host.ranging.librsf_log import read_range_log, read_truth, write_range_log, write_truth
from assistloc_host.ranging.locate import ate, dead_reckoning_best_heading, locate, run_filter
from assistloc_host.ranging.mixture import SelfTuningMixture
from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer
from range_log_synth import ERRORS, grid_log, room_error_map, room_log

UWB = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "indoor-uwb"
UWB_INPUT, UWB_GT = UWB / "Indoor_UWB_Input.txt", UWB / "Indoor_UWB_GT.txt"
needs_uwb = pytest.mark.skipif(not UWB_INPUT.exists(), reason="../shared/data/indoor-uwb not present")


def _ate(traj, truth) -> float:
    return ate(traj.position_at(truth[:, 0]), truth)


@needs_uwb
def test_labyrinth_ate_beats_threshold_dead_reckoning_and_gaussian():
    log, truth = read_range_log(UWB_INPUT), read_truth(UWB_GT)
    robust = _ate(locate(log), truth)
    gaussian = _ate(locate(log, robust=False, per_beacon_bias=False), truth)
    dead_reckoning = dead_reckoning_best_heading(log, truth)
    assert robust <= 0.06, f"ATE {robust:.4f} m above the issue's 0.06 m"
    assert robust < dead_reckoning < gaussian
    # every pose counts, the first one too: the start comes from the ranges, not from a guess
    first = locate(log).position_at(truth[:1, 0])[0]
    assert math.hypot(*(first - truth[0, 1:3])) < 0.15


@pytest.mark.slow
@pytest.mark.parametrize("error", ERRORS)
def test_robust_model_holds_on_generated_grid_logs(error):
    log, truth = grid_log(error, seed=11, steps=400)
    robust = _ate(locate(log), truth)
    gaussian = _ate(locate(log, robust=False, per_beacon_bias=False), truth)
    assert robust <= 0.2, f"{error}: robust ATE {robust:.3f} m"
    assert robust <= 0.5 * gaussian, f"{error}: robust {robust:.3f} m against Gaussian {gaussian:.3f} m"


@pytest.mark.slow
@pytest.mark.parametrize("error", [
    pytest.param("heavy-tailed", marks=pytest.mark.xfail(
        strict=True, reason="known weakness: with Student-t errors on top of position-dependent NLOS walls the "
                            "i.i.d. mixture prefers a shifted trajectory (its cost is lower than at the truth) on 2 "
                            "of 3 seeds (0.17 m); a range-error map (item 1) is the fix")),
    "multimodal", "skewed"])
def test_robust_model_holds_on_generated_room_logs_with_nlos_walls(error):
    """Three seeds: the median run within 0.05 m and at most half the Gaussian baseline's median (one skewed seed
    of three, 12, ends at 0.16 m: the same weakness as the heavy-tailed case)."""
    robust, gaussian = [], []
    for seed in (11, 12, 13):
        log, truth = room_log(error, seed=seed, duration=60.0)
        robust.append(_ate(locate(log), truth))
        gaussian.append(_ate(locate(log, robust=False, per_beacon_bias=False), truth))
    assert np.median(robust) <= 0.05, f"{error}: robust ATE {robust}"
    assert np.median(robust) <= 0.5 * np.median(gaussian), f"{error}: robust {robust}, Gaussian {gaussian}"


@pytest.mark.slow
def test_lead_range_error_map_removes_the_place_dependent_nlos_failure():
    """The heavy-tailed room case the i.i.d. mixture gets wrong, corrected per range by the lead's map (built on
    another walk through the same room)."""
    emap = room_error_map("heavy-tailed", seed=100)
    log, truth = room_log("heavy-tailed", seed=12, duration=60.0)
    raw = _ate(locate(log), truth)
    mapped = _ate(locate(log, error_map=emap), truth)
    assert mapped <= 0.05 and mapped <= 0.5 * raw, (raw, mapped)
    assert _ate(run_filter(log, error_map=emap), truth) < _ate(run_filter(log), truth)


def test_generated_log_round_trips_through_the_libRSF_text_format(tmp_path):
    log, truth = room_log("skewed", seed=3, duration=5.0)
    write_range_log(tmp_path / "in.txt", log)
    write_truth(tmp_path / "gt.txt", truth)
    back = read_range_log(tmp_path / "in.txt")
    assert np.allclose(back.range_r, log.range_r) and np.allclose(back.odom, log.odom)
    assert [back.beacon_ids[i] for i in back.beacon_index] == [log.beacon_ids[i] for i in log.beacon_index]
    assert np.allclose(read_truth(tmp_path / "gt.txt"), truth)


def test_odom2diff_follows_libRSF_differential_model(tmp_path):
    # wheel_0 = v - B w, wheel_1 = v + B w with B the log's value: 0.3 and 0.5 m/s, B = 0.1 -> v 0.4, w 1.0
    p = tmp_path / "log.txt"
    p.write_text("odom2diff 1.0 0.3 0.5 0.0 0.1 0.0001 0.0001 0.0001\nrange2 1.0 2.0 0.01 0 0 7 0\n")
    log = read_range_log(p)
    assert np.allclose(log.odom[0], [0.4, 0.0, 1.0])
    assert np.allclose(log.odom_var[0], [0.5e-4, 1e-4, 0.5e-4 / 0.01])


def test_negative_pseudorange_and_zero_covariance_are_measurements(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("range2 1.0 -0.5 0 0 0 7 0\nodom2 1.0 1 0 0 0 0 0\n")
    log = read_range_log(p)
    assert log.range_r[0] == -0.5 and 0.0 < log.range_var[0] < 1e-6 and np.all(log.odom_var > 0.0)


def test_mixture_em_recovers_a_core_and_an_nlos_mode():
    rng = np.random.default_rng(5)
    e = np.concatenate([rng.normal(0.0, 0.05, 8000), rng.normal(0.6, 0.2, 2000)])
    m = SelfTuningMixture(stated_sigma=0.05)
    m.fit(e, iterations=200)
    core = (np.abs(m.mu) < 0.02) & (m.sigma < 0.08)  # EM may split a mode in two: count what lies on it
    assert abs(m.pi[core].sum() - 0.8) < 0.05
    nlos = np.abs(m.mu - 0.6) < 0.15
    assert abs(m.pi[nlos].sum() - 0.2) < 0.05
    far = m.weights(np.array([0.0, 0.6]))[0]
    assert far[1] < 0.1 * far[0]  # a range in the NLOS mode weighs a tenth of a line-of-sight one or less


def test_online_filter_starts_from_ranges_and_tracks_each_range():
    log, truth = room_log("heavy-tailed", seed=4, duration=40.0, nlos=0.0)
    fwd = run_filter(log)
    assert fwd.ranges_used == log.n_ranges
    err = np.hypot(*(fwd.position_at(truth[:, 0]) - truth[:, 1:3]).T)
    assert np.median(err[len(err) // 2:]) < 0.1


def test_first_fix_waits_for_every_range_of_its_epoch():
    """Eight beacons ranged at one time stamp, the first one 10 m long (NLOS): the start uses all eight."""
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.5))
    ang = np.arange(8) * math.pi / 4
    for k, a in enumerate(ang):
        bx, by = 45 * math.cos(a), 45 * math.sin(a)
        f.range(0.0, str(k), bx, by, math.hypot(bx - 1.0, by - 2.0) + (10.0 if k == 0 else 0.0), 0.25)
    assert f.pose() is None  # the epoch may not be complete yet
    f.odometry(1.0, (0.0, 0.0, 0.0), (1e-4, 1e-4, 1e-4))
    (x, y, _), _ = f.pose()
    assert math.hypot(x - 1.0, y - 2.0) < 1.0


def test_range_error_map_correction_with_its_variance_reduces_the_error():
    """A per-range correction e_b(p) (what the lead's range-error map gives) removes a known detour."""
    log, truth = room_log("gaussian", seed=6, duration=40.0, nlos=0.0)
    detour = np.where(truth[:, 1] > 3.0, 0.4, 0.0)  # beacon-independent zone: +0.4 m east of x = 3
    ranges = log.range_r + detour
    results = []
    for corrected in (False, True):
        f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.05))
        errs = []
        for k, t in enumerate(log.range_t):
            if k > 0:
                f.odometry(log.odom_t[k - 1], log.odom[k - 1], log.odom_var[k - 1])
            corr = detour[k] if corrected else 0.0
            f.range(t, log.beacon_ids[log.beacon_index[k]], *log.beacon_xy[k], ranges[k], log.range_var[k],
                    correction=corr, correction_var=0.02 ** 2 if corrected else 0.0)
            p = f.pose()
            if p is not None and t > 10.0:
                errs.append(math.hypot(p[0][0] - truth[k, 1], p[0][1] - truth[k, 2]))
        results.append(float(np.sqrt(np.mean(np.square(errs)))))
    assert results[1] < 0.6 * results[0], results


def _standing_receiver_nees(correction_length: float) -> tuple[float, float]:
    """A receiver standing 2 minutes at (5, 4) among four beacons, each range corrected by a map that states 0.1 m
    of uncertainty and is wrong as a map made from a lead pose 0.15 m off in x would be (the same shift seen by
    every beacon, so no range residual shows it): (position error, NEES) at the end."""
    beacons = {"0": (0.0, 0.0), "1": (10.0, 0.0), "2": (10.0, 10.0), "3": (0.0, 10.0)}
    truth = np.array([5.0, 4.0])
    rng = np.random.default_rng(2)
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.05))
    f.start_at(0.0, (5.0, 4.0, 0.0), np.diag([0.05 ** 2, 0.05 ** 2, 0.01]))
    for k in range(1500):
        t = 0.08 * (k + 1)
        f.odometry(t, (0.0, 0.0, 0.0), (1e-4, 1e-4, 1e-6))
        b = str(k % 4)
        r = float(np.hypot(*(truth - beacons[b]))) + rng.normal(0.0, 0.05)
        wrong = float(np.hypot(*(truth + (0.15, 0.0) - beacons[b])) - np.hypot(*(truth - beacons[b])))
        f.range(t, b, *beacons[b], r, 0.05 ** 2, correction=-wrong, correction_var=0.1 ** 2,
                correction_length=correction_length)
    (x, y, _), P = f.pose()
    d = np.array([x, y]) - truth
    return float(np.hypot(*d)), float(d @ np.linalg.solve(P[:2, :2], d))


def test_map_residual_is_a_state_so_a_standing_receiver_stays_consistent():
    """The map's error is the same for every range heard at one place: carried as a state it is not averaged
    away, and the filter's covariance still covers its error after 1,500 ranges; fused as white noise in R (a
    residual that decorrelates over no distance at all) the filter grows confident in the map's error."""
    err, nees = _standing_receiver_nees(correction_length=1.0)
    assert nees < 5.99, (err, nees)  # chi-square 95 %, 2 dof
    white_err, white_nees = _standing_receiver_nees(correction_length=1e-9)
    assert white_nees > 5.99 and white_nees > 3.0 * nees and white_err > err, (white_err, white_nees)


def _run(capsys, *argv) -> tuple[int, str]:
    rc = main(["locate", *argv])
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("text, what", [
    ("range2 0.1 2.0 0.01 0 0\n", "module ID"),
    ("range2 0.1 abc 0.01 0 0 5 0\n", "'abc' is not a number"),
    ("range2 0.1 2.0 -0.01 0 0 5 0\n", "covariance must not be negative"),
    ("odom2 0.1 1 0 0 0.1\nrange2 0.1 2.0 0.01 0 0 5 0\n", "odom2 needs 7 numbers"),
    ("odom2diff 0.1 1 1 0 0.1 0.1 0.1 0.1\nodom2diff 0.1 1 1 0 0.1 0.1 0.1 0.1\nrange2 0.1 2 0.01 0 0 5 0\n",
     "share the time stamp"),
    ("odom2 0.1 1 0 0 0.1 0.1 0.1\n", "no range2"),
])
def test_cli_malformed_log_is_a_clear_error(tmp_path, capsys, text, what):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    rc, err = _run(capsys, "--ranges", str(p))
    assert rc == 2
    assert err.startswith("assistloc locate: ") and what in err and "Traceback" not in err


def test_cli_missing_files_and_unusable_truth(tmp_path, capsys):
    rc, err = _run(capsys, "--ranges", str(tmp_path / "none.txt"))
    assert rc == 2 and err.startswith("assistloc locate: ") and "no such file" in err
    log, truth = room_log("gaussian", seed=1, duration=8.0)
    write_range_log(tmp_path / "in.txt", log)
    rc, err = _run(capsys, "--ranges", str(tmp_path / "in.txt"), "--truth", str(tmp_path / "gt.txt"))
    assert rc == 2 and "gt.txt: no such file" in err
    (tmp_path / "gt.txt").write_text("point2 1000 0 0 0 0 0 0\n")
    rc, err = _run(capsys, "--ranges", str(tmp_path / "in.txt"), "--truth", str(tmp_path / "gt.txt"))
    assert rc == 2 and "no ground-truth time stamp inside" in err


@pytest.mark.slow
def test_cli_error_map_from_sqlite(tmp_path, capsys):
    from assistloc_host.ranging.error_map_store import ErrorMapStore

    store = ErrorMapStore(tmp_path / "map.sqlite")
    store.sync(room_error_map("heavy-tailed", seed=100))
    store.close()
    log, truth = room_log("heavy-tailed", seed=12, duration=60.0)
    write_range_log(tmp_path / "in.txt", log)
    write_truth(tmp_path / "gt.txt", truth)
    common = ["--ranges", str(tmp_path / "in.txt"), "--truth", str(tmp_path / "gt.txt")]
    assert main(["locate", *common]) == 0
    raw = float(capsys.readouterr().out.split("ATE ")[1].split()[0])
    assert main(["locate", *common, "--error-map", str(tmp_path / "map.sqlite")]) == 0
    mapped = float(capsys.readouterr().out.split("ATE ")[1].split()[0])
    assert mapped <= 0.05 < raw
    (tmp_path / "junk.sqlite").write_bytes(b"junk" * 1000)
    for bad in ("junk.sqlite", "none.sqlite"):
        rc, err = _run(capsys, *common, "--error-map", str(tmp_path / bad))
        assert rc == 2 and err.startswith("assistloc locate: ") and bad in err


def test_cli_writes_trajectory_and_ate(tmp_path, capsys):
    log, truth = room_log("skewed", seed=2, duration=30.0)
    write_range_log(tmp_path / "in.txt", log)
    write_truth(tmp_path / "gt.txt", truth)
    rc = main(["locate", "--ranges", str(tmp_path / "in.txt"), "--truth", str(tmp_path / "gt.txt"),
               "--out", str(tmp_path / "traj.csv")])
    out = capsys.readouterr().out
    assert rc == 0
    traj = np.loadtxt(tmp_path / "traj.csv", delimiter=",", skiprows=1)
    assert traj.shape == (len(truth), 4)
    printed = float(out.split("ATE ")[1].split()[0])
    assert printed == pytest.approx(ate(traj[:, 1:3], truth), abs=1e-3) and printed < 0.05
