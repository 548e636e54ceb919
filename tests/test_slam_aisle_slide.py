"""Two options against the SLAM's slide along a bare corridor, where its scans see only the two side walls; the
warehouse lead's reference slid 0.15-0.26 m along its aisles (docs/localization.md, "The lead's reference along the
aisles: the SLAM's random walk"). Both are off by default (measured mixed), and each test fails on main's behaviour:
- `SlamConfig.odom_sigma_along`: the odometry prior's floor along the step. A heading error moves a step sideways,
  not along itself, so along it the floor is the noise's; main's isotropic 1 cm a scan lets a match wander.
- `SlamConfig.surface_max_gap`: hits closer than this are joined in the map. A far wall at grazing incidence is a
  row of dots farther apart than main's 0.25 m, and a scan matched to the previous keyframe's dots is pulled back to
  where that keyframe saw them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.slam.geometry import compose
from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.mapper import Slam, SlamConfig
from assistloc_host.slam.matcher import MatcherConfig
from assistloc_host.slam.scan import Scan
from test_slam_core import degraded_odometry_chi2
from test_slam_propagated_covariance import ANGLES, CORRIDOR

ALONG = 0.002  # the bench odometry's translation noise floor (tests/test_slam_core.py, carmen_bench.py)


def test_the_along_floor_narrows_the_steps_own_direction_only() -> None:
    cfg = SlamConfig(odom_sigma_along=ALONG)
    d, heading = 0.2, 0.6
    step = np.array([d * math.cos(heading), d * math.sin(heading), 0.05])
    cov = Slam(cfg).odometry_covariance(step)
    along = np.array([math.cos(heading), math.sin(heading)])
    across = np.array([-math.sin(heading), math.cos(heading)])
    share = cfg.odom_trans_frac * d
    assert math.isclose(math.sqrt(along @ cov[:2, :2] @ along), ALONG + share, rel_tol=1e-9)
    assert math.isclose(math.sqrt(across @ cov[:2, :2] @ across), cfg.odom_sigma_xy + share, rel_tol=1e-9)
    assert abs(along @ cov[:2, :2] @ across) < 1e-15
    main = Slam(SlamConfig()).odometry_covariance(step)
    assert math.isclose(cov[2, 2], main[2, 2]) and np.all(cov[:2, 2] == 0.0)
    # off (main's): the same floor on both axes; standing still, the same either way
    np.testing.assert_array_equal(main[:2, :2], (cfg.odom_sigma_xy + share) ** 2 * np.eye(2))
    still = np.array([0.0, 0.0, 0.3])
    np.testing.assert_array_equal(Slam(cfg).odometry_covariance(still), Slam().odometry_covariance(still))


def test_with_the_along_floor_every_degraded_odometry_increment_still_passes_the_gate() -> None:
    """The increments of tests/test_slam_core.py's gate test (the bench degradation: x 1.02 and 1 % + 2 mm noise on
    the translation, +0.3 deg bias and 0.005 rad + 2 % noise on the turn) against the narrower prior."""
    chi2 = degraded_odometry_chi2(Slam(SlamConfig(odom_sigma_along=ALONG)))
    assert max(chi2) <= MatcherConfig().gate_chi2


def _slide(seed: int = 2, **options) -> np.ndarray:
    """Along-corridor error of the online pose, driving y = 0 from x = -8 to 12 m, 5 cm a scan, exact odometry."""
    xs = np.arange(-8.0, 12.0, 0.05)
    rng = np.random.default_rng(seed)
    slam = Slam(SlamConfig(loop_closure=False, **options))
    odom = np.array([xs[0], 0.0, 0.0])
    err = []
    for k, x in enumerate(xs):
        if k:
            odom = compose(odom, np.array([x - xs[k - 1], 0.0, 0.0]))
        r = CORRIDOR.raycast(x, 0.0, ANGLES, 12.0) + 0.005 * rng.standard_normal(len(ANGLES))
        err.append(slam.process(0.2 * k, Scan(ANGLES, np.where(np.isfinite(r), r, 0.0)), odom).pose[0] - x)
    return np.array(err)


def test_along_a_bare_corridor_with_exact_odometry_the_along_floor_keeps_the_pose_from_sliding() -> None:
    # main's isotropic floor: the match wanders 1 cm a scan along the walls, 0.74 m over the 20 m (measured)
    assert np.abs(_slide()[-20:]).min() > 0.3
    # along the step the prior is 2 mm + 5 %: within 0.061 m all the way (measured; seeds 1-4: 0.025-0.062 m)
    assert np.abs(_slide(odom_sigma_along=ALONG)).max() < 0.1


def test_the_lead_takes_both_options_from_its_slam_section_and_refuses_bad_ones() -> None:
    from assistloc_host.agent.config import ConfigError, parse_agent_config

    base = {"robot_id": "lead", "role": "lead", "beacons": [{"id": 1, "x": 0.0, "y": 0.0, "z": 2.0}]}
    default = parse_agent_config(base).slam
    assert default.odom_sigma_along is None and default.surface_max_gap == 0.25  # off by default: main's
    for key, value in (("odom_sigma_along", ALONG), ("surface_max_gap", 0.5)):
        assert getattr(parse_agent_config({**base, "slam": {key: value}}).slam, key) == value
        for bad, words in ((-0.002, "must be > 0"), ("2 mm", "must be a number")):
            with pytest.raises(ConfigError, match=f"{key} {words}"):
                parse_agent_config({**base, "slam": {key: bad}})


def test_a_far_wall_at_grazing_incidence_is_a_row_of_dots_unless_its_hits_are_joined() -> None:
    """A wall along y = 1.25 m seen from the origin at 1 deg steps between 4 and 6 m: hits 0.27-0.47 m apart."""
    angles = np.radians(np.arange(12.0, 18.0, 1.0))
    hits = np.column_stack([1.25 / np.tan(angles), np.full(len(angles), 1.25)])
    cells = {}
    for gap in (0.25, 1.0):
        grid = OccupancyGrid(0.05, size_m=16.0, surface_max_gap=gap)
        grid.integrate((0.0, 0.0), hits)
        assert grid.empty_like().surface_max_gap == gap  # a rebuilt map joins as its grid did
        row = grid.occupied()[grid.cell_of(hits[:1])[0, 1]]
        cells[gap] = int(row.sum())
    assert cells[0.25] <= len(hits) + 2  # a cell or two per hit: dots
    span = hits[0, 0] - hits[-1, 0]
    assert cells[1.0] >= 0.9 * span / 0.05  # the whole 2 m between them


def test_along_a_bare_corridor_with_exact_odometry_joined_far_hits_keep_the_pose_from_lagging() -> None:
    # main's 0.25 m: every slide ends behind the truth, 0.74 m here (measured; seeds 1-4: 0.41-0.77 m)
    assert _slide()[-1] < -0.3
    # joined to 0.5 m, with main's odometry prior: 0.034 m (seeds 1-4: 0.010-0.034 m)
    assert np.abs(_slide(surface_max_gap=0.5)).max() < 0.1
