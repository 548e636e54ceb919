"""SlamConfig.loop_likely_windows: the largest loop-search window judged by the probability that it holds the true pose, not by
the gate's reach, in the second stage. A return beyond the fixed window with the chain looser than the largest window's
reach is searched in the largest window (it likely holds the truth) and closed right; in a corridor of doors alike
that window's aliasing test rejects them; a right match in the fixed window is kept as before."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from assistloc_host.slam.geometry import compose
from assistloc_host.slam.mapper import SlamConfig

from test_slam_loop_search import DOORS, HALL, LOOSE, START, _long_loop

ON = dataclasses.replace(SlamConfig(), loop_likely_windows=True)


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
