"""bench/slam_peer.py, the Karto-style peer: its message when its packages are missing, and the parts of its pipeline
that need no karto (scan conversion, Karto's reference point, loop-closure chain search, weighted mean)."""

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import slam_peer  # noqa: E402

PEER_INSTALLED = all(importlib.util.find_spec(m) is not None for m in slam_peer.PEER_PACKAGES)


@pytest.mark.skipif(PEER_INSTALLED, reason="the peer's packages are installed here")
def test_missing_packages_one_line_no_traceback():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "slam_peer.py"), "--only", "intel"],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 2
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert "karto-scanmatcher" in lines[0] and "gtsam" in lines[0] and "pip install" in lines[0]


def test_missing_packages_named(monkeypatch):
    present = {"gtsam"}
    monkeypatch.setattr(slam_peer.importlib.util, "find_spec", lambda m: object() if m in present else None)
    msg = slam_peer.missing_peer_packages()
    assert "karto-scanmatcher" in msg and "gtsam not" not in msg and "and gtsam" not in msg
    present.add("karto_scanmatcher")
    assert slam_peer.missing_peer_packages() is None


def test_karto_ranges_missing_return_at_maximum_range():
    r = slam_peer.karto_ranges(np.array([1.5, 0.0, 30.0, 0.0]), 80.0)
    assert r == [1.5, 80.0, 30.0, 80.0]


def test_barycenter_of_kept_points_in_sensor_frame():
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    # the 15 m reading is beyond the 12 m threshold and the 0 is no return: only two points count
    b = slam_peer.local_barycenter(angles, np.array([2.0, 4.0, 15.0, 0.0]), 12.0)
    assert b == pytest.approx([1.0, 2.0])
    assert slam_peer.local_barycenter(angles, np.zeros(4), 12.0).tolist() == [0.0, 0.0]


def test_loop_chain_as_karto_finds_it():
    # 40 scans along x, 0.2 m apart; then 20 far away; the current scan at x = 3 m near scans 11..19's stretch
    pos = np.array([[0.2 * i, 0.0] for i in range(40)] + [[100.0, 0.0]] * 20)
    center = np.array([3.0, 0.5])
    chain, nxt = slam_peer.loop_chain(pos, center, set(), 0, 1.0, 5)
    near = [i for i in range(40) if np.hypot(*(pos[i] - center)) < 1.0]
    assert chain == near and nxt == near[-1] + 2
    # a linked scan inside the run restarts it: too short a remainder is no chain
    chain, _ = slam_peer.loop_chain(pos, center, {near[-3]}, 0, 1.0, 5)
    assert chain == []
    # longer than the minimum after the restart: the part after the linked scan
    chain, _ = slam_peer.loop_chain(pos, center, {near[1]}, 0, 1.0, 3)
    assert chain == near[2:]
    # the next search starts after the returned chain and finds nothing more
    assert slam_peer.loop_chain(pos, center, set(), nxt, 1.0, 5)[0] == []


def test_weighted_mean_follows_the_tighter_covariance():
    m = [np.array([0.0, 0.0, 0.1]), np.array([1.0, 2.0, -0.1])]
    equal = slam_peer.weighted_mean(m, [np.eye(3), np.eye(3)])
    assert equal == pytest.approx([0.5, 1.0, 0.0], abs=1e-12)
    tight = slam_peer.weighted_mean(m, [np.eye(3), np.eye(3) * 1e-4])
    assert tight[:2] == pytest.approx([1.0, 2.0], abs=1e-3)


def test_set_rejects_unknown_parameter_and_non_number(capsys):
    with pytest.raises(SystemExit) as e:
        slam_peer.main(["--set", "scan_buffer=10"])
    assert e.value.code == 2 and "scan_buffer_size" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        slam_peer.main(["--set", "range_threshold=far"])
    assert e.value.code == 2 and "'far' is not a number" in capsys.readouterr().err
