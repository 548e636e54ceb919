"""Match evidence (MatcherConfig.min_window_margin): a poor match whose correction a step without motion would not
explain is kept only where the correlative window shows it, its best pose standing out from every pose elsewhere;
otherwise the prediction is kept, as the gate's rejection does.

The scans are noisy enough (0.15-0.2 m range noise) that the right pose scores under min_score, as the turns of the
Radish logs' sparse scans do (docs/slam.md, "Where the two options together go wrong")."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.sim.world import Box, World
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.matcher import MatcherConfig, ScanMatcher, _window_volume, window_evidence

# A bare corridor 2 m wide, far longer than the scan's 10 m reach: nothing fixes the pose along it.
CORRIDOR = World(boxes=[Box(0.013, 1.021, 40.0, 0.1), Box(0.013, -0.979, 40.0, 0.1)])
# A room with a block and a post, off the cell lattice (test_slam_hot_path's).
ROOM = World(boxes=[Box(0.013 + b.cx, 0.021 + b.cy, b.sx, b.sy, b.yaw) for b in (
    Box(0, 2.05, 6.1, 0.1), Box(0, -2.05, 6.1, 0.1), Box(3.05, 0, 0.1, 4.1), Box(-3.05, 0, 0.1, 4.1),
    Box(1.5, 1.0, 1.0, 0.4), Box(-1.8, -1.2, 0.3, 0.3, 0.4))])
# A regular 24-gon of radius 3 m: the same room every 15 degrees.
POLYGON = World(boxes=[Box(3.0 * math.cos(2 * math.pi * i / 24), 3.0 * math.sin(2 * math.pi * i / 24), 0.1,
                           6.0 * math.tan(math.pi / 24) + 0.1, 2 * math.pi * i / 24) for i in range(24)])


def _scan(world: World, pose, noise: float, seed: int) -> np.ndarray:
    a = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    r = world.raycast(pose[0], pose[1], pose[2] + a, 10.0) + noise * np.random.default_rng(seed).standard_normal(360)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def _fields(world: World):
    grid = OccupancyGrid(0.05, size_m=24.0)
    grid.integrate((0.0, 0.0), _scan(world, (0.0, 0.0, 0.0), 0.0, 1))
    return grid.likelihood_fields(3)


FLOOR = np.diag([0.01 ** 2, 0.01 ** 2, 0.01 ** 2])  # SlamConfig's odometry floor: a step without motion


def _both(fields, pts, guess, sd, floor=FLOOR):
    cov = np.diag(np.square(sd))
    off = ScanMatcher(MatcherConfig()).match(fields, pts, np.array(guess, float), prior_cov=cov, floor_cov=floor)
    on = ScanMatcher(MatcherConfig(min_window_margin=0.03)).match(fields, pts, np.array(guess, float), prior_cov=cov,
                                                                   floor_cov=floor)
    return off, on


def test_along_a_bare_corridor_a_poor_match_that_slides_is_not_shown_and_the_prediction_is_kept() -> None:
    # The robot stands where the map was made and the prediction is right; the gate allows 0.8 m along the corridor.
    off, on = _both(_fields(CORRIDOR), _scan(CORRIDOR, (0.0, 0.0, 0.0), 0.2, 10), (0.0, 0.0, 0.0), (0.2, 0.05, 0.05))
    assert not off.rejected and off.score < MatcherConfig().min_score
    assert abs(off.pose[0]) > 0.15  # without the rule the noise's best place along the corridor is taken
    assert off.evidence.margin < 0.03  # poses 0.3 m along it score as well
    assert on.rejected and np.array_equal(on.pose, np.zeros(3))


def test_a_poor_match_that_a_step_without_motion_explains_needs_no_evidence() -> None:
    # The corridor's slide again, with the floor as wide as the prior: the gate would pass it on the floor alone.
    sd = (0.2, 0.05, 0.05)
    off, on = _both(_fields(CORRIDOR), _scan(CORRIDOR, (0.0, 0.0, 0.0), 0.2, 10), (0.0, 0.0, 0.0), sd,
                    floor=np.diag(np.square(sd)))
    assert on.evidence.margin < 0.03 and on.score < MatcherConfig().min_score
    assert not on.rejected and np.array_equal(on.pose, off.pose) and abs(on.pose[0]) > 0.15
    # Without a floor every poor match needs the evidence.
    _, bare = _both(_fields(CORRIDOR), _scan(CORRIDOR, (0.0, 0.0, 0.0), 0.2, 10), (0.0, 0.0, 0.0), sd, floor=None)
    assert bare.rejected


def test_in_a_room_that_repeats_every_15_degrees_a_poor_turned_match_is_not_shown() -> None:
    # An in-place turn: the yaw prior wide (0.1 rad, the gate +-0.4 rad), the position tight (the window +-0.04 m,
    # no translation farther than the 0.3 m exclusion): only the rotations show the look-alike.
    off, on = _both(_fields(POLYGON), _scan(POLYGON, (0.0, 0.0, 0.0), 0.15, 10), (0.0, 0.0, 0.0), (0.01, 0.01, 0.1))
    assert not off.rejected and off.score < MatcherConfig().min_score
    assert abs(off.pose[2]) > 0.2  # a look-alike a period or more away, accepted by the gate
    assert off.evidence.margin < 0.03
    assert on.rejected and np.array_equal(on.pose, np.zeros(3))


def test_in_a_distinct_room_a_large_correction_under_min_score_is_kept() -> None:
    # The prediction 0.36 m and 5.7 degrees off the truth; the scan's best pose stands out in the window.
    truth = np.array([0.3, -0.2, 0.1])
    off, on = _both(_fields(ROOM), _scan(ROOM, truth, 0.15, 14), (0.0, 0.0, 0.0), (0.15, 0.15, 0.08))
    assert on.score < MatcherConfig().min_score and on.evidence.margin >= 0.03
    assert not on.rejected and np.array_equal(on.pose, off.pose)
    assert math.hypot(*(on.pose[:2] - truth[:2])) < 0.03 and abs(on.pose[2] - truth[2]) < 0.01


def test_window_evidence_is_its_definition_pose_by_pose() -> None:
    """The margin against the best score of every pose whose translation plus rotation times the points' mean range
    exceeds the exclusion, written out pose by pose; the gain against the window's centre (the prediction)."""
    fields = _fields(ROOM)
    pts = _scan(ROOM, (0.1, 0.05, 0.03), 0.05, 3)[::2]
    centre = np.array([0.0, 0.0, 0.0])
    volume, offs, thetas = _window_volume(fields[1], pts, centre, 0.4, 0.12)
    ev = window_evidence(volume, offs, thetas, pts, fields[1].cell, 0.3)
    b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    mean_range = float(np.mean(np.hypot(pts[:, 0], pts[:, 1])))
    elsewhere = [volume[t, i, j] for t in range(len(thetas)) for i in range(len(offs)) for j in range(len(offs))
                 if math.hypot(offs[i] - offs[b[1]], offs[j] - offs[b[2]]) * fields[1].cell
                 + abs(thetas[t] - thetas[b[0]]) * mean_range > 0.3]
    assert elsewhere and ev.margin == volume[b] - max(elsewhere)
    assert ev.gain == volume[b] - volume[len(thetas) // 2, len(offs) // 2, len(offs) // 2]
    assert ev.spread == volume.std()
