"""CARMEN logs: line parsing, and `assistloc slam --carmen LOG --out DIR` on a log written from a simulated run."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evo.tools import file_interface

from assistloc_host.cli import main
from assistloc_host.sim.world import MAZE_CSV, MAZE_LEAD_SQUARE, Box, Circle, World
from assistloc_host.slam.carmen import (CarmenFormatError, CarmenOdometry, CarmenScan, carmen_config, check_stamps,
                                        parse_line, with_odometry)
from assistloc_host.slam.evaluation import DriveConfig, drive
from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.map_io import load_map
from assistloc_host.slam.mapper import Slam
from assistloc_host.slam.scan import Scan

def test_parse_odom_flaser_robotlaser1() -> None:
    odom = parse_line("ODOM 1.5 -2.0 0.3 0.2 0.0 0.0 1234.5 host 1234.6", 1)
    assert isinstance(odom, CarmenOdometry) and odom.t == 1234.5
    np.testing.assert_allclose(odom.pose, [1.5, -2.0, 0.3])
    fl = parse_line("FLASER 5 1.0 2.0 81.9 3.0 4.0 1.1 0.0 0.0 1.0 0.0 0.0 20.0 host 20.1", 2)
    assert isinstance(fl, CarmenScan) and fl.t == 20.0
    np.testing.assert_allclose(fl.angles, np.linspace(-math.pi / 2, math.pi / 2, 5))
    np.testing.assert_allclose(fl.ranges, [1.0, 2.0, 0.0, 3.0, 4.0])  # 81.9 m = no return
    np.testing.assert_allclose(fl.laser_pose, [0.1, 0.0, 0.0], atol=1e-12)  # laser 0.1 m ahead of the robot
    rl = parse_line("ROBOTLASER1 0 -3.14159 6.28318 1.5708 12.0 0.01 0 4 1.0 2.0 3.0 12.0 2 9 9 "
                    "0.0 0.0 0.5 0.0 0.0 0.5 0.1 0.0 0.0 0.0 0.0 30.0 host 30.1", 3)
    assert isinstance(rl, CarmenScan) and rl.t == 30.0
    np.testing.assert_allclose(rl.angles, -3.14159 + 1.5708 * np.arange(4))
    np.testing.assert_allclose(rl.ranges, [1.0, 2.0, 3.0, 0.0])  # at max range: no return
    np.testing.assert_allclose(rl.odom_pose, [0.0, 0.0, 0.5])
    assert parse_line("PARAM robot_length 0.5 host 0.0", 4) is None
    assert parse_line("# comment", 5) is None


@pytest.mark.parametrize("line, message", [
    ("ODOM 1 2 3", "line 7 \\(ODOM\\): expected 9 fields"),
    ("FLASER 5 1 2 3", "line 7 \\(FLASER\\): expected n"),
    ("ODOM 1 x 3 0 0 0 1 h 1", "line 7 \\(ODOM\\): non-numeric"),
    ("ROBOTLASER1 0 0 3.14 0.01 12 0 0 100 1 2", "line 7 \\(ROBOTLASER1\\): says 100 ranges"),
    ("ODOM 1 nan 3 0 0 0 1 h 1", "line 7 \\(ODOM\\): non-finite value 'nan'"),
    ("FLASER 3 1 inf 2 0 0 0 0 0 0 5 h 5", "line 7 \\(FLASER\\): non-finite value 'inf'"),
    ("ODOM 1e7 2 3 0 0 0 1 h 1", "line 7 \\(ODOM\\): pose \\(1e\\+07, 2\\) is more than 1e\\+06 m"),
    ("FLASER 3 1 1 2 0 -2e7 0 0 0 0 5 h 5", "line 7 \\(FLASER\\): pose \\(0, -2e\\+07\\)"),
    ("FLASER 2.5 1 1 2 0 0 0 0 0 0 5 h 5", "line 7 \\(FLASER\\): the range count must be a non-negative integer"),
    ("ROBOTLASER1 0 0 3.14 0.01 12 0 0 -3 1 2", "line 7 \\(ROBOTLASER1\\): the range count"),
])
def test_bad_lines_name_the_line(line: str, message: str) -> None:
    with pytest.raises(CarmenFormatError, match=message):
        parse_line(line, 7)


def write_log(path: Path, world: World, stamp=lambda t: t, robotlaser: bool = True,
              corrected: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Drive the lifted lead square once; ODOM at 20 Hz (drifting), a scan at 5 Hz: ROBOTLASER1 (360 beams) for
    the first half (unless not robotlaser), FLASER (180 beams, front) after. Lines are stamped stamp(t); corrected,
    the laser lines carry the true poses (a Radish "corrected" log). Returns scan times and true poses at them."""
    t, truth, odom = drive(MAZE_LEAD_SQUARE, cfg=DriveConfig(left_scale_error=0.02, right_scale_error=-0.01))
    rng = np.random.default_rng(4)
    times, poses = [], []
    lines = []
    half = t[-1] / 2
    for k in np.arange(0, len(t), 5):  # dense steps are 10 ms
        ox, oy, oth = odom[k]
        ts = stamp(t[k])
        lines.append(f"ODOM {ox:.5f} {oy:.5f} {oth:.6f} 0.25 0.0 0.0 {ts:.3f} sim {ts:.3f}")
        if k % 20:
            continue
        x, y, th = truth[k]
        if corrected:
            ox, oy, oth = x, y, th
        if robotlaser and t[k] < half:
            a = np.linspace(-math.pi, math.pi, 360, endpoint=False)
            r = world.raycast(x, y, th + a, 12.0) + rng.normal(0, 0.005, a.size)
            r = np.where(np.isfinite(r), r, 12.0)
            lines.append("ROBOTLASER1 0 %.6f %.6f %.6f 12.0 0.01 0 360 %s 0 %.5f %.5f %.6f %.5f %.5f %.6f "
                         "0.25 0.0 0.0 0.0 0.0 %.3f sim %.3f" % (
                             -math.pi, 2 * math.pi, 2 * math.pi / 360, " ".join(f"{v:.4f}" for v in r),
                             ox, oy, oth, ox, oy, oth, ts, ts))
        else:
            a = np.linspace(-math.pi / 2, math.pi / 2, 180)
            r = world.raycast(x, y, th + a, 12.0) + rng.normal(0, 0.005, a.size)
            r = np.where(np.isfinite(r), r, 81.91)
            lines.append("FLASER 180 %s %.5f %.5f %.6f %.5f %.5f %.6f %.3f sim %.3f" % (
                " ".join(f"{v:.4f}" for v in r), ox, oy, oth, ox, oy, oth, ts, ts))
        times.append(t[k])
        poses.append(truth[k])
    path.write_text("# written by test_slam_carmen\nPARAM robotlaser_max_range 12.0 sim 0\n" + "\n".join(lines) + "\n")
    return np.array(times), np.array(poses)


def test_command_writes_map_and_trajectory(tmp_path: Path, capsys) -> None:
    world = World.from_csv(MAZE_CSV)
    log = tmp_path / "run.log"
    times, truth = write_log(log, world)
    out = tmp_path / "out"
    assert main(["slam", "--carmen", str(log), "--out", str(out)]) == 0
    assert "scans" in capsys.readouterr().out
    grid = load_map(out / "map.yaml")
    assert grid.resolution == pytest.approx(0.05) and grid.occupied().sum() > 500
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert (out / "trajectory.csv").read_text().startswith("t,x,y,yaw\n")
    assert len(rows) == len(times)
    np.testing.assert_allclose(rows[:, 0], times, atol=1e-3)
    err = np.hypot(rows[:, 1] - truth[:, 0], rows[:, 2] - truth[:, 1])
    yaw = np.arctan2(np.sin(rows[:, 3] - truth[:, 2]), np.cos(rows[:, 3] - truth[:, 2]))
    assert np.sqrt(np.mean(err ** 2)) < 0.05 and np.degrees(np.abs(yaw)).max() < 2.0
    log_text = (out / "slam.log").read_text()
    assert "loop closures kept" in log_text and "WARNING" not in log_text


def test_refine_closures_is_asked_for_and_then_refines_the_written_trajectory(tmp_path: Path, capsys,
                                                                             monkeypatch) -> None:
    """`--refine-closures` runs Slam.refine_closures after the last scan, before the trajectory is written (it is
    measured mixed on the validation logs, so it is off by default and the plain command never calls it)."""
    from assistloc_host.slam.mapper import Slam
    log = tmp_path / "run.log"
    times, truth = write_log(log, World.from_csv(MAZE_CSV))
    calls: list[int] = []
    real = Slam.refine_closures

    def counted(self, *args, **kwargs):
        calls.append(len(self.graph.edges))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Slam, "refine_closures", counted)
    assert main(["slam", "--carmen", str(log), "--out", str(tmp_path / "plain")]) == 0
    assert calls == [] and "refined" not in capsys.readouterr().out
    out = tmp_path / "refined"
    assert main(["slam", "--carmen", str(log), "--out", str(out), "--refine-closures"]) == 0
    assert len(calls) == 1 and "refined after the last scan in" in capsys.readouterr().out
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    err = np.hypot(rows[:, 1] - truth[:, 0], rows[:, 2] - truth[:, 1])
    assert len(rows) == len(times) and np.sqrt(np.mean(err ** 2)) < 0.05


def test_inconsistent_graph_is_said_in_output_and_log(tmp_path: Path, capsys, monkeypatch) -> None:
    """The command's side of the consistency check: a graph whose closures disagree is reported on stderr and in
    slam.log, and the map is still written (flagged, not silently)."""
    from assistloc_host.slam.mapper import Slam
    log = tmp_path / "run.log"
    write_log(log, World.from_csv(MAZE_CSV))
    monkeypatch.setattr(Slam, "consistency", lambda self: (False, "2 loop closures kept, 5 switched off"))
    out = tmp_path / "out"
    assert main(["slam", "--carmen", str(log), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "pose graph is inconsistent" in err
    assert "pose graph is inconsistent" in (out / "slam.log").read_text()
    assert (out / "map.yaml").exists()


def test_unverified_map_is_said_in_output_and_log(tmp_path: Path, capsys) -> None:
    """The command's side of the verification: the lead square driven round once with the loop search off comes
    back to its start with nothing in the graph tying the two (no closure, no window to find one), so the graph
    cannot vouch for the overlap: a warning naming the keyframes on stderr and in slam.log, the map still written.
    With the loop search on, the same log is verified (test_command_writes_map_and_trajectory: no WARNING)."""
    log = tmp_path / "run.log"
    write_log(log, World.from_csv(MAZE_CSV))
    out = tmp_path / "out"
    assert main(["slam", "--carmen", str(log), "--out", str(out), "--no-loop-closure"]) == 0
    captured = capsys.readouterr()
    text = (out / "slam.log").read_text()
    for where in (captured.err, text):
        assert "WARNING: the map is unverified" in where and "keyframes 0-" in where
        assert "relative sigma" in where
    assert "pose graph is inconsistent" not in text  # no closure disagrees: the other verdict says nothing
    assert (out / "map.yaml").exists()


def test_command_reports_bad_input(tmp_path: Path, capsys) -> None:
    log = tmp_path / "bad.log"
    log.write_text("ODOM 0 0 0 0 0 0 1.0 h 1.0\nFLASER 3 1 2\n")
    assert main(["slam", "--carmen", str(log), "--out", str(tmp_path / "o")]) == 2
    assert "line 2 (FLASER)" in capsys.readouterr().err
    log.write_text("ODOM 0 0 0 0 0 0 1.0 h 1.0\n")
    assert main(["slam", "--carmen", str(log), "--out", str(tmp_path / "o")]) == 2
    assert "no FLASER or ROBOTLASER1 lines" in capsys.readouterr().err
    assert main(["slam", "--carmen", str(tmp_path / "missing.log"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_odom_lines_are_the_odometry() -> None:
    """In a corrected log the laser lines carry corrected poses: with ODOM lines, a scan's odometry is the ODOM pose
    interpolated at its time (the scan waits for the next ODOM line); without any, the laser line's own pose."""
    recs = [parse_line(x, n) for n, x in enumerate([
        "FLASER 3 1 1 1 9 9 0 9 9 0 0.5 h 0.5",
        "ODOM 0 0 0 0 0 0 1.0 h 1.0",
        "FLASER 3 1 1 1 9 9 0.3 9 9 0.3 1.5 h 1.5",
        "ODOM 1 2 0.2 0 0 0 2.0 h 2.0",
        "FLASER 3 1 1 1 7 7 0 7 7 0 2.5 h 2.5",
        "ODOM 3 3 0 0 0 0 2.5 h 2.5",
        "FLASER 3 1 1 1 7 7 0 7 7 0 2.5 h 2.5",
        "ODOM 4 4 0 0 0 0 2.5 h 2.5",  # a repeated timestamp: the scan keeps the pose of the line before it
    ], 1)]
    out = list(with_odometry(iter(recs)))
    assert [type(r).__name__ for r in out] == ["CarmenScan", "CarmenOdometry", "CarmenScan", "CarmenOdometry",
                                               "CarmenScan", "CarmenOdometry", "CarmenScan", "CarmenOdometry"]
    np.testing.assert_allclose(out[0].odom_pose, [9, 9, 0])  # before any ODOM line: the laser line's pose
    np.testing.assert_allclose(out[2].odom_pose, [0.5, 1.0, 0.1])
    np.testing.assert_allclose(out[4].odom_pose, [3, 3, 0])  # stamped like the ODOM line after it
    np.testing.assert_allclose(out[6].odom_pose, [3, 3, 0])
    tail = list(with_odometry(iter(recs[:5])))
    np.testing.assert_allclose(tail[4].odom_pose, [1, 2, 0.2])  # after the last ODOM line: that pose
    # Stamps that order nothing (this scan's 9.0 lies after both ODOM lines around it): by file order, the pose of
    # the line before it, not the one after as by time.
    lines = ["ODOM 0 0 0 0 0 0 1.0 h 1.0", "FLASER 3 1 1 1 9 9 0 9 9 0 9.0 h 9.0", "ODOM 1 2 0.2 0 0 0 2.0 h 2.0"]
    for by_time, pose in ((True, [1, 2, 0.2]), (False, [0, 0, 0])):
        out = list(with_odometry(iter([parse_line(x, n) for n, x in enumerate(lines, 1)]), by_time=by_time))
        np.testing.assert_allclose(out[1].odom_pose, pose)


def test_out_existing_file_is_a_clear_error_and_existing_folder_works(tmp_path: Path, capsys) -> None:
    log = tmp_path / "run.log"
    write_log(log, World.from_csv(MAZE_CSV))
    blocker = tmp_path / "taken"
    blocker.write_text("keep me")
    assert main(["slam", "--carmen", str(log), "--out", str(blocker)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert blocker.read_text() == "keep me"
    folder = tmp_path / "again"
    folder.mkdir()
    (folder / "map.yaml").write_text("old")
    assert main(["slam", "--carmen", str(log), "--out", str(folder)]) == 0
    assert load_map(folder / "map.yaml").occupied().sum() > 500


def test_absurd_pose_is_an_error_not_a_huge_map(tmp_path: Path, capsys) -> None:
    """Under the coordinate bound but kilometres off: the map bound stops it with a message, no traceback."""
    log = tmp_path / "far.log"
    a = " ".join(["2.0"] * 180)
    log.write_text(f"FLASER 180 {a} 0 0 0 0 0 0 1.0 h 1.0\nFLASER 180 {a} 9e5 0 0 9e5 0 0 2.0 h 2.0\n")
    assert main(["slam", "--carmen", str(log), "--out", str(tmp_path / "o")]) == 2
    assert "cells" in capsys.readouterr().err


def _to_tum(rows) -> str:
    return "".join(f"{t:.6f} {x:.4f} {y:.4f} 0 0 0 {math.sin(a / 2):.6f} {math.cos(a / 2):.6f}\n"
                   for t, x, y, a in rows)


def test_tum_trajectory_is_read_by_evo(tmp_path: Path) -> None:
    """evo_ape reads trajectory.tum; its ATE against the truth agrees with ours from trajectory.csv."""
    world = World.from_csv(MAZE_CSV)
    log = tmp_path / "run.log"
    times, truth = write_log(log, world)
    out = tmp_path / "out"
    assert main(["slam", "--carmen", str(log), "--out", str(out)]) == 0
    (tmp_path / "truth.tum").write_text(_to_tum(np.column_stack([times, truth])))
    rows = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    ours = np.sqrt(np.mean(np.hypot(rows[:, 1] - truth[:, 0], rows[:, 2] - truth[:, 1]) ** 2))
    evo_ape = Path(sys.executable).parent / "evo_ape"
    res = subprocess.run([str(evo_ape), "tum", str(tmp_path / "truth.tum"), str(out / "trajectory.tum"),
                          "--save_results", str(tmp_path / "ape.zip"), "--no_warnings"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    stats = file_interface.load_res_file(str(tmp_path / "ape.zip")).stats
    assert stats["rmse"] == pytest.approx(ours, abs=2e-4)  # same poses, same metric, no alignment
    assert stats["rmse"] < 0.05


INTEL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen" / "intel-corrected.log.gz"
BENCH = INTEL.parents[2] / "tools" / "carmen_bench.py"
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not (INTEL.exists() and BENCH.exists()), reason="needs ../shared/data/carmen (Radish logs)")
def test_real_log_slice_beats_its_odometry(tmp_path: Path, capsys) -> None:
    """The real-data path on the first 250 scans of the Intel lab log, its poses replaced by the bench's drifting
    odometry (carmen_bench degrade, seed 7), scored with carmen_bench score: the full-log figures are the bench's."""
    lines, scans = [], 0
    with gzip.open(INTEL, "rt") as f:
        for line in f:
            scans += line.startswith("FLASER")
            if scans > 250:
                break
            lines.append(line)
    cut = tmp_path / "intel-slice.log.gz"
    with gzip.open(cut, "wt") as f:
        f.writelines(lines)
    log, ref = tmp_path / "slice.log", tmp_path / "ref.csv"
    subprocess.run([sys.executable, str(BENCH), "degrade", str(cut), str(log), str(ref), "--seed", "7"], check=True)
    out = tmp_path / "out"
    assert main(["slam", "--carmen", str(log), "--out", str(out)]) == 0
    assert "loop closures" in capsys.readouterr().out

    def score(traj: Path) -> dict:
        res = subprocess.run([sys.executable, str(BENCH), "score", str(ref), str(traj)], capture_output=True,
                             text=True, check=True)
        return json.loads(res.stdout)

    odo = tmp_path / "odo.csv"
    odo.write_text("t,x,y,yaw\n" + "".join(f"{p[7]},{p[1]},{p[2]},{p[3]}\n" for p in
                                           (ln.split() for ln in log.read_text().splitlines())
                                           if p[0] == "ODOM"))
    ours, dead = score(out / "trajectory.csv"), score(odo)
    print(ours, dead)
    # Over 250 scans the odometry is locally still fair (about 8 cm, 1.8 deg relative error); the SLAM must beat it
    # on every figure, the ATE tenfold and the relative rotation twofold. The full-log targets are checked
    # by bench/slam_real.py.
    assert ours["ate_m"] < dead["ate_m"] / 10
    assert ours["rel_trans_m"] < dead["rel_trans_m"] and ours["rel_rot_deg"] < dead["rel_rot_deg"] / 2


def test_stamp_check_counts_what_cannot_order_scans() -> None:
    assert check_stamps([0.0, 0.0, 0.0]).bad == 2  # orebro, freiburg-campus: all zero
    assert check_stamps([-0.4, -0.9, 4294967.3, 4294967.3, 4294967.3]).bad == 3  # going back, then one wrapped value
    c = check_stamps([1.0, 2.0, 1.5, 3.0] + [4.0 + i for i in range(20)])  # intel: a few stamps go back
    assert c.bad == 1 and c.usable
    assert not check_stamps([5.0, 5.0, 5.0, 6.0]).usable  # csail: two distinct values for the whole log


@pytest.mark.parametrize("bad", ["zero", "wrapped"])
def test_log_without_usable_stamps_runs_by_scan_order(tmp_path: Path, capsys, bad: str) -> None:
    """A log whose stamps are all 0 (or going back from 0, then one wrapped value) gives the same poses as with its real
    times (the SLAM orders by file position, not time), says so with the count on stderr and in slam.log, and writes
    the trajectory with the scan index as t (stated in a comment line) so evo and the scorer can pair it."""
    world = World.from_csv(MAZE_CSV)
    good, bad_log = tmp_path / "good.log", tmp_path / "bad.log"
    times, _ = write_log(good, world)
    stamp = (lambda t: 0.0) if bad == "zero" else (lambda t: -t if t < 1.0 else 4294967.295)
    write_log(bad_log, world, stamp=stamp)
    assert main(["slam", "--carmen", str(good), "--out", str(tmp_path / "g")]) == 0
    assert "timestamps" not in capsys.readouterr().err
    assert main(["slam", "--carmen", str(bad_log), "--out", str(tmp_path / "b")]) == 0
    n = len(times)
    expect = {"zero": n - 1, "wrapped": n - 2}[bad]
    err = capsys.readouterr().err
    assert f"WARNING: {expect} of {n} laser timestamps repeat or go back" in err
    log_text = (tmp_path / "b" / "slam.log").read_text()
    assert f"{expect} of {n} laser timestamps" in log_text and "the trajectory's t is the scan index" in log_text
    g = np.loadtxt(tmp_path / "g" / "trajectory.csv", delimiter=",", skiprows=1)
    text = (tmp_path / "b" / "trajectory.csv").read_text()
    assert text.startswith("# t is the scan index")
    b = np.loadtxt(tmp_path / "b" / "trajectory.csv", delimiter=",", comments="#", skiprows=2)
    np.testing.assert_array_equal(b[:, 0], np.arange(n))
    np.testing.assert_array_equal(b[:, 1:], g[:, 1:])  # time is used nowhere on this path
    tum = file_interface.read_tum_trajectory_file(str(tmp_path / "b" / "trajectory.tum"))
    np.testing.assert_array_equal(tum.timestamps, np.arange(n))


@pytest.mark.skipif(not BENCH.exists(), reason="needs ../shared/tools/carmen_bench.py")
def test_bench_scores_a_log_without_stamps_by_scan_order(tmp_path: Path) -> None:
    """bench/slam_real.py on a corrected FLASER log with its stamps zeroed: scored by scan index, with the figures
    of the same log with real stamps (by timestamp, all poses would pair with one and the ATE be the odometry's)."""
    world = World.from_csv(MAZE_CSV)
    for name, stamp in (("timed", lambda t: t + 1.0), ("zeroed", lambda t: 0.0)):
        d = tmp_path / name
        d.mkdir()
        log = d / f"{name}-corrected.log"
        write_log(log, world, stamp=stamp, robotlaser=False, corrected=True)
        with gzip.open(d / f"{name}-corrected.log.gz", "wt") as f:
            f.write(log.read_text())
        log.unlink()
        res = subprocess.run([sys.executable, str(ROOT / "bench" / "slam_real.py"), "--data", str(d), "--json",
                              str(d / "out.json")], capture_output=True, text=True, timeout=600, cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": os.pathsep.join(str(ROOT / p) for p in
                                                                              ("host", "protocol", "tests"))})
        assert res.returncode == 0, res.stderr
    timed, zeroed = (json.loads((tmp_path / n / "out.json").read_text())["logs"][0] for n in ("timed", "zeroed"))
    assert timed["scored_by"] == "timestamp" and zeroed["scored_by"] == "scan_index"
    for key in ("ate_m", "rel_trans_m", "rel_rot_deg", "odometry_ate_m"):
        assert zeroed[key] == timed[key], key
    assert zeroed["ate_m"] < zeroed["odometry_ate_m"] / 3

# A 30 x 20 m hall (a convention centre's: walls 5-15 m from where the robot drives) with pillars and two blocks.
HALL = World(boxes=[Box(0, 10, 30.2, 0.2), Box(0, -10, 30.2, 0.2), Box(15, 0, 0.2, 20.2), Box(-15, 0, 0.2, 20.2),
                    Box(-12.0, 7.5, 2.0, 1.0, 0.3), Box(12.5, -4.0, 1.0, 3.0, 0.2)],
             circles=[Circle(x, y, 0.3) for x, y in ((-9.0, 6.5), (9.5, 6.0), (-8.5, -6.0), (10.0, -7.0), (0.5, 8.0),
                                                     (-2.0, -8.0))])


def _path(corners, step: float = 0.5) -> np.ndarray:
    """Poses every `step` along the polyline through `corners`, heading along each leg."""
    poses = []
    for (x0, y0), (x1, y1) in zip(corners, corners[1:]):
        n = int(round(math.hypot(x1 - x0, y1 - y0) / step))
        th = math.atan2(y1 - y0, x1 - x0)
        poses += [(x0 + (x1 - x0) * i / n, y0 + (y1 - y0) * i / n, th) for i in range(n)]
    return np.array(poses)


def _drive_hall(cfg, truth: np.ndarray, angles: np.ndarray) -> tuple[Slam, float, int]:
    """Drive `truth` through HALL with a SICK-like laser (beams at `angles`, 1 cm noise) and odometry that turns
    0.3 deg too far and drives 2 % too far each step (as carmen_bench.py degrades a log). Returns the Slam, the worst
    position error of the online estimate and how many scans found no point to match."""
    rng = np.random.default_rng(2)
    slam = Slam(cfg)
    odom = truth[0].copy()
    worst, empty = 0.0, 0
    for k, pose in enumerate(truth):
        if k:
            inc = relative(truth[k - 1], pose)
            odom = compose(odom, np.array([1.02 * inc[0], 1.02 * inc[1], inc[2] + math.radians(0.3)]))
        r = HALL.raycast(pose[0], pose[1], pose[2] + angles, 20.0) + rng.normal(0.0, 0.01, angles.size)
        r = np.where(np.isfinite(r), r, 0.0)
        pts = np.column_stack([r * np.cos(angles), r * np.sin(angles)])[r > 0]
        empty += int(not len(slam._match_points(pts)))
        res = slam.process(2.0 * k, Scan(angles, r), odom)
        worst = max(worst, math.hypot(*(res.pose[:2] - pose[:2])))
    return slam, worst, empty


def test_open_hall_is_matched_with_its_far_walls() -> None:
    """In an open hall (the Radish convention-centre logs acapulco and edmonton: walls 5-15 m off, a third of the
    returns within 5 m) the far returns are the only evidence. A scan with fewer than match_min_points points within
    match_max_range is matched with its nearest ones, so the estimate holds; with the 5 m cap alone no scan had a
    point to match and the pose followed the drifting odometry. (A 6 x 4 m rectangle in the middle of the hall,
    every structure more than 5 m off; a FLASER's 180 beams over the front half.)"""
    cfg = carmen_config(20.0, 0.05, (0.0, 0.0, 0.0), loop_closure=False)
    rectangle = _path([(-3.0, -2.0), (3.0, -2.0), (3.0, 2.0), (-3.0, 2.0), (-3.0, -2.0)])
    front = np.linspace(-math.pi / 2, math.pi / 2, 180)
    _, worst, empty = _drive_hall(cfg, rectangle, front)
    assert empty == 0
    assert worst < 0.15
    _, capped_worst, capped_empty = _drive_hall(dataclasses.replace(cfg, match_min_points=0), rectangle, front)
    assert capped_empty == len(rectangle) and capped_worst > 3 * worst


def test_open_hall_closes_a_loop_seen_from_across_the_hall(monkeypatch) -> None:
    """Across a hall a scan sees the place it passed 6 m away: the loop candidates are the submaps within the scan's
    reach (the median range of its match points, here 7-9 m) when that is farther than loop_radius (4 m). Driven out
    along one side and back along the other, 6 m apart, the robot closes loops; with loop_radius alone it never
    tried one (as edmonton: 10 revisits within 4 m in 340 scans, 20 within 8 m)."""
    cfg = carmen_config(20.0, 0.05, (0.0, 0.0, 0.0), loop_closure=True)
    u_turn = _path([(-8.0, -3.0), (8.0, -3.0), (8.0, 3.0), (-8.0, 3.0)])
    out, back = u_turn[u_turn[:, 1] < -2.9], u_turn[u_turn[:, 1] > 2.9]
    assert np.hypot(*(out[:, None, :2] - back[None, :, :2]).transpose(2, 0, 1)).min() > cfg.loop_radius + 1.5
    ring = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    slam, worst, _ = _drive_hall(cfg, u_turn, ring)
    assert slam.loop_closures_accepted > 0 and worst < 0.15
    monkeypatch.setattr(Slam, "_loop_radius", lambda self, pts: self.config.loop_radius)
    assert _drive_hall(cfg, u_turn, ring)[0].loop_closures == 0
