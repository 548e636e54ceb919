"""verify_reached's pairs re-matched at the end (SlamConfig.verify_reached_rematch; Slam._disagreeing_reached): a
pair that may be a revisit, that the final graph leaves beyond the loop search's fixed window and that no loop
attempt was likely to find is judged by its scans, not flagged unseen. freiburg-campus: revisits passed metres off,
never closed (wrong at seeds 7 and 3, right at seed 11 where later closures set them right)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.slam.verification import CHI2_2_99, RETURN_OFFSET
from test_slam_core import ROOM, ring_scan
from test_slam_loop_search import DOORS, _chain_slam
from test_slam_verify_returns import TRUTH, assert_verdict_changes_no_state

# The door corridor out (keyframes 0-19) and back 0.3 m to the side (23-42), loop_min_gap 20 so the return's
# submaps are pairs of the outbound's (the verdict's pairs, not verify_returns' returns, which is off here). The
# chain loose in translation (0.1 m an edge) and sure in yaw (1 mrad): the return relative to the outbound pass
# 0.5-0.7 m (1 sigma), beyond the fixed window at the gate (1.5 m) and within the largest (5 m).
CFG = dataclasses.replace(SlamConfig(), loop_min_gap=20, verify_returns=False, verify_reached_rematch=True)
CHAIN = np.diag([0.1 ** 2, 0.1 ** 2, 0.001 ** 2])
RETURN = 23


def _revisit(shift: float, yaw: float, cfg: SlamConfig = CFG, scans: list | None = None):
    """The corridor's keyframes (scans at TRUTH unless given), their estimate the truth but for the return, moved
    `shift` across the corridor and rotated by `yaw` about its keyframe 32; chained by the estimate's increments,
    no closure, no loop attempt recorded: every pair the graph leaves loose is unreached."""
    pivot = TRUTH[32]
    est = [p if k < RETURN else compose([0.0, shift, 0.0], compose(compose(pivot, [0.0, 0.0, yaw]), relative(pivot, p)))
           for k, p in enumerate(TRUTH)]
    if scans is None:
        scans = [ring_scan(DOORS, p, seed=k) for k, p in enumerate(TRUTH)]
    slam = _chain_slam(cfg, est, scans, CHAIN)
    slam.graph.optimize()
    return slam


def test_a_revisit_the_graph_puts_a_metre_off_is_flagged() -> None:
    """The return 1.0 m across and 2 degrees off (a point 5 m ahead 1.1-1.6 m off): no pair is beyond the largest
    window, so main's verdict vouches; the unreached pairs' keyframes matched in the outbound submaps disagree
    across and in yaw at consecutive keyframes: unverified, naming the pass and its submap."""
    slam = _revisit(-1.0, math.radians(2.0))
    v = slam.verification()
    assert v.unverified_pairs == 0 and v.unreached_pairs == 0 and v.unreached  # listed, not flagged unseen
    assert v.reached_tested >= 6 and v.reached_disagreeing
    first, last, anchor, chi2 = v.reached_disagreeing[0]
    assert RETURN <= first and last - first >= 2 and anchor in (0, 10) and chi2 > CHI2_2_99
    assert not v.verified and f"keyframes {first}-{last}" in v.message() and "passed metres off" in v.message()
    assert v.as_dict()["reached_disagreeing"][0][:3] == [first, last, anchor]
    off = _revisit(-1.0, math.radians(2.0), dataclasses.replace(CFG, verify_reached_rematch=False))
    assert off.verification().verified and off.verification().reached_tested == 0  # main's verdict


def test_the_same_revisit_right_is_not_flagged() -> None:
    """The return where it is: the same pairs unreached, their keyframes re-matched, none disagreeing: verified,
    where verify_reached alone (every unreached pair unverified) raises the alarm."""
    v = _revisit(0.0, 0.0).verification()
    assert v.unreached and v.reached_tested >= 6 and v.reached_disagreeing == [] and v.verified
    assert "no pass disagreeing" in v.message()
    unseen = _revisit(0.0, 0.0, dataclasses.replace(CFG, verify_reached=True)).verification()
    assert not unseen.verified and unseen.unreached_pairs == len(v.unreached)


def test_a_disagreement_under_a_wrong_maps_offset_is_not_flagged() -> None:
    """The return 0.3 m across and 2 degrees off: every re-matched keyframe beyond both covariances (the chain's yaw
    is sure), but a point 5 m ahead under 1.0 m off, which the truth label calls a right map: verified."""
    units = []
    slam = _revisit(-0.3, math.radians(2.0))
    orig = slam._held_units
    slam._held_units = lambda pairs: (lambda u: (units.extend(u), u)[1])(orig(pairs))
    v = slam.verification()
    assert len(units) >= 6 and all(x > CHI2_2_99 and o < RETURN_OFFSET for _, _, x, o in units)
    assert v.verified and v.reached_disagreeing == []


def test_a_pair_the_match_refuses_stays_unchecked() -> None:
    """The return metres off but its scans of another place (the room): no keyframe matches the outbound submaps
    (score, overlap), so nothing is re-matched and nothing flags: the pair stays unchecked, as on main."""
    scans = [ring_scan(DOORS if k < RETURN else ROOM, p, seed=k) for k, p in enumerate(TRUTH)]
    v = _revisit(-1.0, math.radians(2.0), scans=scans).verification()
    assert v.unreached and v.reached_tested == 0 and v.verified


def test_the_verdict_changes_no_state() -> None:
    """Only the verdict: the graph's nodes and edges, the keyframes and the submap caches are as before it."""
    assert_verdict_changes_no_state(_revisit(-1.0, math.radians(2.0)))
