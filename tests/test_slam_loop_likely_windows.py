"""SlamConfig.loop_likely_windows: the largest loop-search window judged by the probability that it holds the true pose, not by
the gate's reach, in the second stage. A return beyond the fixed window with the chain looser than the largest window's
reach is searched in the largest window (it likely holds the truth) and closed right; in a corridor of doors alike
that window's aliasing test rejects them; a right match in the fixed window is kept as before. With
loop_likely_corroborate a lone match from such a window waits for a second, agreeing recognition in another submap
(at a later attempt, or at the same one)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import pytest

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.mapper import SlamConfig

from test_slam_loop_search import DOORS, DRIFTING, HALL, LOOSE, START, _long_loop

ON = dataclasses.replace(SlamConfig(), loop_likely_windows=True)
HELD = dataclasses.replace(ON, loop_likely_corroborate=True)


def _windows(slam) -> list[tuple[float, float]]:
    """Record the windows (xy, yaw) slam's loop search matches in, in order (all three stages)."""
    seen = []
    match = slam._match_submap

    def spy(sub, anchor, pts, window, window_yaw, *guess):
        seen.append((window, window_yaw))
        return match(sub, anchor, pts, window, window_yaw, *guess)

    slam._match_submap = spy
    return seen


def _implied(slam, e: int) -> np.ndarray:
    i, _, z, _ = slam.graph.edges[e]
    return compose(np.array(slam.graph.nodes[i]), z)


def test_off_by_default() -> None:
    assert SlamConfig().loop_likely_windows is False


def test_return_beyond_the_fixed_window_with_the_reach_beyond_the_largest_is_closed() -> None:
    """Back at the start after a long loop, 3.6 m off (beyond the fixed 1.5 m window) with the chain so loose that the
    gate's reach exceeds the largest window, which still holds the true pose with probability over one half (the
    returns of aces and infinite-corridor at seed 7 with prediction_keep_pyramid: 3.2-3.5 m off, sigma 2.7-2.9 m).
    Off: no stage searches there and the loop stays open. On: the second stage searches the largest window and the
    closure puts the robot where it is."""
    here, offset = np.array([0.4, -0.3, 0.1]), [-3.6, -0.05, -0.13]
    off = _long_loop(HALL, START, here, offset, SlamConfig(), LOOSE)
    cur = len(off.graph.nodes) - 1
    cov = off._path_covariances(cur)[0]
    assert not off._window_covers(cov) and off._window_probability(cov) > 0.5
    assert not off._try_loop_closure() and off.loop_closures == 0
    on = _long_loop(HALL, START, here, offset, ON, LOOSE)
    seen = _windows(on)
    assert on._try_loop_closure() and on.loop_closures == 1 and on.loop_closures_wide == 1
    assert seen[-1] == (ON.loop_window_max_xy, ON.loop_window_max_yaw)
    implied = _implied(on, on._loop_edges[0])
    assert math.hypot(*(implied[:2] - here[:2])) < 0.1 and abs(implied[2] - here[2]) < 0.02


def test_aliased_corridor_beyond_the_fixed_window_is_not_closed() -> None:
    """Back in the door corridor (a door every 3.5 m) half a door period (1.75 m) off lengthwise, the chain as loose:
    the fixed window holds no door pattern, and the largest window, which the option now searches, holds several
    alike: they fail its stricter margin, and no closure is made, with the option as without."""
    start = [np.array([0.8 * k - 1.0, 0.05 * math.sin(k), 0.0]) for k in range(10)]
    here, offset = np.array([1.5, 0.1, 0.0]), [1.75, 0.0, 0.0]
    for cfg in (SlamConfig(), ON):
        slam = _long_loop(DOORS, start, here, offset, cfg, LOOSE, 4.0)
        seen = _windows(slam)
        cur = len(slam.graph.nodes) - 1
        assert slam._window_probability(slam._path_covariances(cur)[0]) > 0.5
        assert not slam._try_loop_closure() and slam.loop_closures == 0 and not slam._loop_edges
        assert ((ON.loop_window_max_xy, ON.loop_window_max_yaw) in seen) == cfg.loop_likely_windows


def test_right_match_in_the_fixed_window_is_kept() -> None:
    """A return to a distinct place 0.7 m off (within the fixed window) with the same loose chain: the largest window
    does not hold the gate's reach, but the first stage finds the match and the second is not tried: the same closure
    as off."""
    here, offset = np.array([0.4, -0.3, 0.1]), [0.6, -0.3, 0.05]
    runs = [_long_loop(HALL, START, here, offset, cfg, LOOSE) for cfg in (SlamConfig(), ON)]
    for slam in runs:
        assert slam._try_loop_closure() and slam.loop_closures == 1 and slam.loop_unvouched == 0
        implied = _implied(slam, slam._loop_edges[0])
        assert math.hypot(*(implied[:2] - here[:2])) < 0.1 and abs(implied[2] - here[2]) < 0.02
    np.testing.assert_array_equal(runs[0].graph.edges[-1][2], runs[1].graph.edges[-1][2])


# Two closed rooms alike, side by side, 3.9 m apart (a shared wall between them): a scan in one sees that room only,
# and it is the other's scan as well. Submap 0 is mapped in room A; the robot returns into room B.
TWIN = 3.9
_FURNITURE = [(0.8, 0.7, 0.6, 0.3, 0.0), (-1.0, -0.8, 0.3, 0.5, 0.4), (-0.9, 0.9, 0.4, 0.2, -0.3),
              (1.2, -1.0, 0.25, 0.25, 0.0)]
TWINS = World(boxes=[Box(-1.95, 0.0, 0.1, 3.4), Box(1.95, 0.0, 0.1, 3.4), Box(1.95 + TWIN, 0.0, 0.1, 3.4),
                     Box(TWIN / 2, 1.65, 2 * TWIN + 0.1, 0.1), Box(TWIN / 2, -1.65, 2 * TWIN + 0.1, 0.1)]
              + [Box(x + dx, y, sx, sy, a) for dx in (0.0, TWIN) for x, y, sx, sy, a in _FURNITURE])
ROOM_A = [np.array([0.15 * k - 0.7, 0.05 * math.sin(k) - 0.2, 0.04 * k]) for k in range(10)]
IN_B = np.array([TWIN + 0.3, -0.2, 0.1])  # true pose; the look-alike is the same pose in room A, 3.9 m off


def _twin_return(cfg: SlamConfig, start: list[np.ndarray] = ROOM_A):
    """After the long loop the robot is in room B, its estimate 0.42 m off the truth (within what the chain allows)
    but 3.5 m from the look-alike in room A: beyond the fixed window, inside the largest one."""
    return _long_loop(TWINS, start, IN_B, [-0.4, 0.1, 0.03], cfg, LOOSE)


def _second_recognition(slam, implied: np.ndarray, sub: int = 1, earlier: int = 3) -> None:
    """A recognition of keyframe cur - earlier in submap `sub` (as the third stage or a held match leaves one
    pending) that puts keyframe cur at `implied`, carried along the chain."""
    cur, k0 = len(slam.graph.nodes) - 1, sub * slam.config.submap_keyframes
    nodes = np.array(slam.graph.nodes)
    at = compose(implied, relative(nodes[cur], nodes[cur - earlier]))
    slam._submap_fields(sub)
    slam.place._pending.append((cur - earlier, [(k0, relative(nodes[k0], at), np.diag([1e-4, 1e-4, 1e-5]), at,
                                                 sub)]))


def test_corroborate_needs_the_likely_windows() -> None:
    assert SlamConfig().loop_likely_corroborate is False
    with pytest.raises(ValueError, match="loop_likely_windows"):
        SlamConfig(loop_likely_corroborate=True)


def test_look_alike_from_a_likely_window_is_held_not_closed_alone() -> None:
    """The return into room B: the largest window likely holds the true pose (probability over one half) but not the
    gate's reach. The second stage finds room A's look-alike there, standing out by the largest window's margin, and
    with loop_likely_windows alone closes it, 3.9 m from the truth (orebro s3 with offsets: 3.8 m). Held, it is
    not closed; it waits as a recognition."""
    alone = _twin_return(ON)
    cur = len(alone.graph.nodes) - 1
    cov = alone._path_covariances(cur)[0]
    assert not alone._window_covers(cov) and alone._window_probability(cov) > 0.5
    assert alone._try_loop_closure() and alone.loop_closures_wide == 1
    wrong = _implied(alone, alone._loop_edges[0])
    assert math.hypot(*(wrong[:2] - IN_B[:2])) > TWIN - 0.1
    held = _twin_return(HELD)
    assert not held._try_loop_closure() and held.loop_closures == 0 and not held._loop_edges
    assert held.place.held == 1 and len(held.place._pending) == 1
    pending = held.place._pending[0][1][0]
    assert pending[0] == 0 and math.hypot(*(pending[3][:2] - wrong[:2])) < 0.01


def test_held_match_closes_with_a_second_agreeing_recognition() -> None:
    """The same return with a recognition pending from another submap: where it puts the robot where the held match
    does, both close (an edge each); where it puts it 1 m elsewhere, nothing closes."""
    first = _twin_return(HELD)
    first._try_loop_closure()
    implied = first.place._pending[0][1][0][3]
    agree = _twin_return(HELD)
    _second_recognition(agree, implied)
    assert agree._try_loop_closure() and agree.loop_closures == 1 and agree.place.closures == 1
    cur = len(agree.graph.nodes) - 1
    assert sorted(agree.graph.edges[e][1] for e in agree._loop_edges) == [cur - 3, cur]
    assert math.hypot(*(_implied(agree, agree._loop_edges[-1])[:2] - implied[:2])) < 0.05
    apart = _twin_return(HELD)
    _second_recognition(apart, implied + [1.0, 0.0, 0.0])
    assert not apart._try_loop_closure() and apart.loop_closures == 0 and not apart._loop_edges


def test_matches_in_two_submaps_at_one_attempt_are_closed() -> None:
    """Room A mapped twice (submaps 0 and 1, 19 keyframes there): the second stage finds the place in both at the
    attempt, and they agree. That is the second recognition in another submap: closed at once, an edge from each,
    as loop_likely_windows alone closes them."""
    twice = ROOM_A + [p + [0.05, 0.1, -0.2] for p in ROOM_A[:9]]
    runs = [_twin_return(cfg, twice) for cfg in (ON, HELD)]
    for slam in runs:
        assert slam._try_loop_closure() and slam.loop_closures_wide == 1 and slam.place.held == 0
        assert sorted(slam.graph.edges[e][0] // slam.config.submap_keyframes for e in slam._loop_edges) == [0, 1]
    for a, b in zip(*(slam._loop_edges for slam in runs)):
        np.testing.assert_array_equal(runs[0].graph.edges[a][2], runs[1].graph.edges[b][2])


def test_match_from_a_window_that_holds_the_reach_is_closed_as_before() -> None:
    """Where the largest window holds the gate's reach (the drifting chain of the long loop), the second stage's
    match is not one loop_likely_windows admits: closed at once, the same edge as without the hold."""
    here, offset = np.array([0.4, -0.3, 0.1]), [-3.6, -0.05, -0.13]
    runs = [_long_loop(HALL, START, here, offset, cfg, DRIFTING) for cfg in (ON, HELD)]
    for slam in runs:
        assert slam._window_covers(slam._path_covariances(len(slam.graph.nodes) - 1)[0])
        assert slam._try_loop_closure() and slam.loop_closures_wide == 1 and slam.place.held == 0
    np.testing.assert_array_equal(runs[0].graph.edges[-1][2], runs[1].graph.edges[-1][2])
