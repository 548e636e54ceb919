"""The consistency verdict against the truth (issue 13; docs/slam.md, "The verdict against the truth"): the truth
figure (evaluation.map_error: the worst relative pose error of a stretch or a revisit against the reference), and
the closures that disagree with the rest of the final graph by their leave-one-out innovation
(verification.disagreeing_closures), not by their residual against their own covariance alone."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.evaluation import map_error
from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.verification import disagreeing_closures
from test_slam_core import _straight_chain

CHAIN = np.linalg.inv(np.diag([0.006, 0.006, 0.002]) ** 2)  # the ends of a closure 30 keyframes apart: sigma 3.2 cm
CLOSURE = np.linalg.inv(np.diag([0.02, 0.02, 0.01]) ** 2)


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


def _chain_with_closures(offsets: list[float]):
    """A straight chain (CHAIN) with a closure between keyframes 3k and 30 + 3k per offset, each `offset` m off the
    truth lengthwise (stated sigma 2 cm), solved."""
    slam, truth = _straight_chain(CHAIN)
    for k, off in enumerate(offsets):
        slam.add_loop_edge(3 * k, 30 + 3 * k, relative(truth[3 * k], truth[30 + 3 * k]) + [off, 0.0, 0.0], CLOSURE)
    slam.graph.optimize()
    return slam


def test_closures_within_the_rest_of_the_graphs_uncertainty_agree() -> None:
    """Four closures 9 cm off (two each way) across a chain whose own sigma between their ends is 3.2 cm: the back
    end switches them off and each ends 4.5 sigma of its own 2 cm off (chi2 ~ 20 > 16.3): main's rule counted 4 of
    4 disagreeing, inconsistent, on a graph at the truth. Against the rest of the graph (3.2 cm) and its own (2 cm)
    the same 9 cm is 2.4 sigma: none disagrees, consistent. 30 cm off is 8 sigma of both: all four disagree."""
    near = _chain_with_closures([0.09, 0.09, -0.09, -0.09])
    st = near.consistency_statistics()
    assert st["closures_off"] == 4 and st["closure_chi2_over"] == 4  # main's count: 4 of 4
    assert st["closures_disagreeing"] == 0 and st["disagreeing"] == []
    consistent, message = near.consistency()
    assert consistent and message.startswith("0 of 4 loop closures disagree")
    far = _chain_with_closures([0.3, 0.3, -0.3, -0.3])
    st = far.consistency_statistics()
    assert st["closures_disagreeing"] == 4
    consistent, message = far.consistency()
    assert not consistent and "4 of 4 loop closures disagree" in message and "0 -> 30" in message


def test_a_wrong_closure_the_graph_gave_way_to_disagrees() -> None:
    """A closure 45 cm off across 29 keyframes of a loose chain (sigma 10.8 cm between its ends): the back end keeps
    it and bends the map to it (keyframe 39 moves 0.4 m off the truth), so its residual at the final nodes is small
    (chi2 0.56 against its 2 cm: main's rule saw nothing, consistent). What the rest of the graph says of it, 45 cm
    at sigma 10.8 cm and 2 cm, is 4.2 sigma: it disagrees, inconsistent. The same closure right agrees; 30 cm off
    (2.8 sigma) is within what the loose chain allows, the limit of any test of one closure against its chain."""
    loose = np.linalg.inv(np.diag([0.02, 0.02, 0.002]) ** 2)

    def closed(off: float):
        slam, truth = _straight_chain(loose)
        e = slam.add_loop_edge(10, 39, relative(truth[10], truth[39]) + [off, 0.0, 0.0], CLOSURE)
        slam.graph.optimize()
        return slam, truth, e

    slam, truth, e = closed(0.45)
    st = slam.consistency_statistics()
    assert slam.loop_closures_accepted == 1 and st["closure_chi2_over"] == 0  # main: nothing disagrees
    assert np.hypot(*(slam.graph.nodes[39][:2] - truth[39][:2])) > 0.4
    assert disagreeing_closures(slam.graph, slam._loop_edges, 16.27) == [e] and st["disagreeing"] == [[10, 39]]
    consistent, message = slam.consistency()
    assert not consistent and "1 of 1 loop closures disagree with the rest of the final graph: 10 -> 39" in message
    for off in (0.0, 0.3):
        assert closed(off)[0].consistency()[0]
