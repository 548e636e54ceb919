"""The truth the consistency verdict is measured against (issue 13; docs/slam.md, "The verdict against the truth"):
evaluation.map_error, the worst relative pose error of a stretch or of a revisit against the reference."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.evaluation import map_error
from assistloc_host.slam.geometry import compose


def _square_twice(shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, x, y, yaw) rows of a 10 m square driven twice, 0.1 m a step: the reference, and the estimate with the
    second lap moved `shift` m along x (one place mapped twice, apart; each lap right in itself)."""
    side = np.arange(0.0, 10.0, 0.1)
    lap = np.concatenate([np.column_stack([side, 0 * side, 0 * side]),
                          np.column_stack([10 + 0 * side, side, 0 * side + math.pi / 2]),
                          np.column_stack([10 - side, 10 + 0 * side, 0 * side + math.pi]),
                          np.column_stack([0 * side, 10 - side, 0 * side - math.pi / 2])])
    ref = np.vstack([lap, lap])
    est = ref.copy()
    est[len(lap):, 0] += shift
    t = np.arange(len(ref)) * 0.1
    return np.column_stack([t, ref]), np.column_stack([t, est])


def test_map_error_sees_a_place_mapped_twice_and_not_one_pose_glitch() -> None:
    """The estimate equal to the reference: no error. The second lap 1 m off: the revisit error is 1 m (a point
    5 m away is 1 m off too: a pure shift), a stretch within 10 m of path is right but where it spans the laps'
    junction. One pose 2 m off: the raw worst sees it, the figure held over 5 poses of both ends does not."""
    ref, est = _square_twice()
    same = map_error(ref, est)
    assert same["revisit"]["worst_m"] < 1e-6 and same["local"]["worst_m"] < 1e-6
    assert same["revisit"]["pairs"] > 0
    ref, shifted = _square_twice(1.0)
    twice = map_error(ref, shifted)
    assert abs(twice["revisit"]["worst_m"] - 1.0) < 1e-3
    assert abs(twice["revisit"]["worst_pair_dt_m"] - 1.0) < 1e-3 and twice["revisit"]["worst_pair_dyaw_deg"] < 1e-3
    glitch = est.copy()
    glitch[250, 1] += 2.0
    one = map_error(ref, glitch)
    assert one["revisit"]["raw_worst_m"] > 1.9 and one["local"]["raw_worst_m"] > 1.9
    assert one["revisit"]["worst_m"] < 1e-6 and one["local"]["worst_m"] < 1e-6
    turned = est.copy()  # the second lap turned by 2 degrees about the start: a point 5 m out 0.17 m off or more
    pivot = np.array([0.0, 0.0, math.radians(2.0)])
    turned[400:, 1:] = [compose(pivot, p) for p in est[400:, 1:]]
    bent = map_error(ref, turned)["revisit"]
    assert bent["worst_pair_dyaw_deg"] > 1.99
    yaw = math.radians(bent["worst_pair_dyaw_deg"])
    assert abs(bent["worst_pair_m"] - bent["worst_pair_dt_m"] - 5.0 * 2 * math.sin(yaw / 2)) < 2e-3
    assert bent["worst_m"] <= bent["worst_pair_m"] and bent["worst_m"] > 0.17
