"""An independent judge of relative poses on a real log: pairwise point-to-line ICP between scans i and i + k.

The Radish "corrected" poses the real-log figures are scored against are themselves a SLAM result (GMapping), with
their own jitter. Aligning the two raw scans of a pair directly, with nothing of either trajectory but the start
guess, gives a third opinion on each relative pose; how far the reference and the SLAM each are from it shows which
share of the relative error is the reference's own. Only pairs ICP constrains well are judged (enough overlap, no
bare-corridor degeneracy); ICP's own noise is in both figures.

    PYTHONPATH=host:protocol .venv/bin/python bench/slam_real.py --judge
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from assistloc_host.slam.carmen import CarmenScan, read_log
from assistloc_host.slam.geometry import relative, transform_points, wrap
from assistloc_host.slam.scan_icp import line_normals

GAPS = (1, 2, 5, 10)  # the scan gaps of carmen_bench.py score
MIN_PAIRS = 100  # matched points a judged pair needs
MIN_CONSTRAINT = 0.1  # smallest eigenvalue of the translation information per unit weight (1 = a corner)
NORMAL_GAP = 0.125  # a normal from neighbours in beam order less than twice this apart (no depth jump)


def scan_xy(scan: CarmenScan, max_range: float = 15.0) -> np.ndarray:
    """Returns of a laser line as points (N, 2) in its laser pose's frame, in beam order."""
    r = scan.ranges
    ok = np.isfinite(r) & (r > 0.1) & (r < max_range)
    a = scan.angles[ok] + scan.laser_pose[2]
    return np.column_stack([scan.laser_pose[0] + r[ok] * np.cos(a), scan.laser_pose[1] + r[ok] * np.sin(a)])


def pairwise_icp(a: np.ndarray, b: np.ndarray, guess) -> np.ndarray | None:
    """Pose of scan b in scan a's frame: point-to-line ICP, Σ w (nᵀ(T(ξ)b - a))² with Huber weights (1 cm), from
    `guess`; None when the pair overlaps too little or leaves a direction unconstrained. Its own solver, not
    slam/scan_icp.py's: the judge also checks the SLAM's optional keyframe ICP, so it must not share its iterations."""
    n, ok = line_normals(a, NORMAL_GAP)
    if ok.sum() < MIN_PAIRS:
        return None
    a, n = a[ok], n[ok]
    tree = cKDTree(a)
    xi = np.array(guess, float)
    h, w = np.eye(3), np.ones(1)
    for it in range(30):
        q = transform_points(xi, b)
        d, idx = tree.query(q)
        m = d < (0.3 if it < 10 else 0.1)  # wide to converge, then tight to drop what does not overlap
        if m.sum() < MIN_PAIRS:
            return None
        nn, r = n[idx[m]], np.sum(n[idx[m]] * (q[m] - a[idx[m]]), axis=1)
        w = 1.0 / np.maximum(1.0, np.abs(r) / 0.01)
        c, s = math.cos(xi[2]), math.sin(xi[2])
        bm = b[m]
        dq = np.column_stack([-s * bm[:, 0] - c * bm[:, 1], c * bm[:, 0] - s * bm[:, 1]])
        jac = np.column_stack([nn[:, 0], nn[:, 1], np.sum(nn * dq, axis=1)])
        h = (jac * w[:, None]).T @ jac
        step = -np.linalg.solve(h + 1e-9 * np.eye(3), (jac * w[:, None]).T @ r)
        xi += step
        if np.abs(step).max() < 1e-5:
            break
    if np.linalg.eigvalsh(h[:2, :2])[0] / w.sum() < MIN_CONSTRAINT:
        return None
    return xi


def judge(log: Path, reference: np.ndarray, trajectory: np.ndarray) -> dict:
    """Mean translation (m) and rotation (deg) differences from pairwise ICP over the gaps, pooled like the score:
    of the reference (`ref_*`) and of the trajectory (`slam_*`), both (t, x, y, yaw) per laser line of `log`."""
    scans = [scan_xy(r) for r in read_log(log, 80.0) if isinstance(r, CarmenScan)]
    if not len(scans) == len(reference) == len(trajectory):
        raise ValueError(f"{log}: {len(scans)} laser lines, {len(reference)} reference and {len(trajectory)} "
                         "trajectory poses; the judge needs one of each per line")
    diffs = []  # (ref trans, ref rot, slam trans, slam rot)
    for k in GAPS:
        for i in range(len(scans) - k):
            ref = relative(reference[i, 1:], reference[i + k, 1:])
            icp = pairwise_icp(scans[i], scans[i + k], ref)
            if icp is None:
                continue
            est = relative(trajectory[i, 1:], trajectory[i + k, 1:])
            diffs.append([math.hypot(*(ref[:2] - icp[:2])), abs(math.degrees(wrap(ref[2] - icp[2]))),
                          math.hypot(*(est[:2] - icp[:2])), abs(math.degrees(wrap(est[2] - icp[2])))])
    d = np.array(diffs).reshape(-1, 4)
    mean = d.mean(axis=0) if len(d) else np.full(4, math.nan)
    return {"judged_pairs": len(d), "ref_vs_icp_trans_m": round(float(mean[0]), 4),
            "ref_vs_icp_rot_deg": round(float(mean[1]), 3), "slam_vs_icp_trans_m": round(float(mean[2]), 4),
            "slam_vs_icp_rot_deg": round(float(mean[3]), 3)}
