"""`SlamConfig.normal_gradient` (off by default, measured mixed): the scan-to-map match takes each point's map
gradient across the point's own surface only (n nᵀ∇M, the normal from the scan's neighbours in beam order), as
point-to-line ICP does. A far wall mapped as a row of dots (an A1's 1 deg steps at grazing incidence) then holds the
pose across itself, and no longer pulls a scan along itself back to where the last keyframe saw its dots: that pull
made the SLAM lag along a bare corridor with exact odometry (docs/localization.md, "The lead's reference along the
aisles")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.slam.grid import OccupancyGrid
from assistloc_host.slam.matcher import MatcherConfig, gauss_newton, scan_information
from assistloc_host.slam.scan import surface_normals
from test_slam_aisle_slide import _slide


def _dotted_wall() -> tuple[np.ndarray, np.ndarray]:
    """A wall along y = 1.27 m seen from the origin at 1 deg steps between 3.3 and 6 m: hits 0.17-0.5 m apart, the
    far ones mapped as isolated dots (tests/test_slam_aisle_slide.py)."""
    angles = np.radians(np.arange(12.0, 22.0, 1.0))
    return angles, np.column_stack([1.27 / np.tan(angles), np.full(len(angles), 1.27)])


def test_a_straight_wall_gets_its_normal_and_a_corner_or_a_depth_jump_gets_none() -> None:
    _, wall = _dotted_wall()
    n = surface_normals(wall, 0.5, np.full(len(wall), 0.01))
    assert np.all(n[[0, 1, -2, -1]] == 0.0)  # fewer than two neighbours on a side
    np.testing.assert_allclose(np.abs(n[2:-2]), np.tile([0.0, 1.0], (len(wall) - 4, 1)), atol=1e-9)
    # a corner at point 10: two walls at right angles, 5 cm steps; the points whose five take in both have no line
    corner = np.vstack([np.column_stack([np.arange(0.0, 0.5, 0.05), np.zeros(10)]),
                        np.column_stack([np.full(10, 0.5), np.arange(0.0, 0.5, 0.05)])])
    n = surface_normals(corner, 0.5, np.full(len(corner), 0.01))
    assert np.all(n[9:12] == 0.0)
    np.testing.assert_allclose(np.abs(n[2:9]), np.tile([0.0, 1.0], (7, 1)), atol=1e-9)
    np.testing.assert_allclose(np.abs(n[12:18]), np.tile([1.0, 0.0], (6, 1)), atol=1e-9)
    # a depth jump wider than the gap: no line across it
    jump = np.vstack([wall[:8], wall[8:] + [0.0, 1.0]])
    n = surface_normals(jump, 0.5, np.full(len(jump), 0.01))
    assert np.all(n[6:10] == 0.0) and np.all(np.abs(n[2:6, 1]) > 0.99)


def test_a_dotted_wall_says_nothing_along_itself_with_the_gradient_across_it() -> None:
    _, wall = _dotted_wall()
    grid = OccupancyGrid(0.05, size_m=16.0)
    grid.integrate((0.0, 0.0), wall)
    fields = grid.likelihood_fields(3)
    cfg = MatcherConfig()
    pts = wall[2:-2]  # the points with a line through their neighbours
    normals = surface_normals(wall, 0.5, np.full(len(wall), 0.01))[2:-2]
    full = scan_information(fields[1], pts, np.zeros(3), cfg)
    across = scan_information(fields[1], pts, np.zeros(3), cfg, normals)
    # the dots' radial gradients make a tangential part: information along the wall (x), 0.63 of across's
    assert full[0, 0] > 0.3 * full[1, 1]
    # across each point's surface only: none along the wall, across it as much as before
    assert abs(across[0, 0]) < 1e-9 * full[0, 0] and abs(across[0, 2]) < 1e-9 * abs(full[0, 2])
    assert math.isclose(across[1, 1], full[1, 1], rel_tol=0.01)
    # the normals turn with the scan: the scan and the wall yawed together say the same, in the turned frame
    c, s = math.cos(0.4), math.sin(0.4)
    rot = np.array([[c, -s], [s, c]])
    grid = OccupancyGrid(0.05, size_m=16.0)
    grid.integrate((0.0, 0.0), wall @ rot.T)
    turned = scan_information(grid.likelihood_fields(3)[1], pts, np.array([0.0, 0.0, 0.4]), cfg, normals)
    along = np.array([c, s, 0.0])
    assert along @ turned @ along < 1e-9 * full[0, 0]
    # Gauss-Newton from a prediction 4-6 cm along the wall off the dots: main's is pulled along it to them (by
    # 1.3 and 2.6 cm, measured), the option's stays where the prediction put it along the wall
    for dx in (0.04, 0.06):
        guess = np.array([dx, 0.01, 0.0])
        assert gauss_newton(fields, pts, guess, cfg, prior=guess)[0][0] < dx - 0.01
        assert abs(gauss_newton(fields, pts, guess, cfg, prior=guess, normals=normals)[0][0] - dx) < 1e-4


def test_along_a_bare_corridor_with_exact_odometry_the_across_gradient_keeps_the_pose_from_lagging() -> None:
    # main: every slide ends behind the truth, 0.74 m on this seed (seeds 1-4: 0.41-0.77 m)
    assert _slide()[-1] < -0.3
    # across each point's surface only: within 0.028 m all the way (measured; seeds 1-4: 0.025-0.041 m)
    assert np.abs(_slide(normal_gradient=True)).max() < 0.1


def test_the_lead_takes_the_switch_from_its_slam_section_off_by_default() -> None:
    from assistloc_host.agent.config import ConfigError, parse_agent_config

    base = {"robot_id": "lead", "role": "lead", "beacons": [{"id": 1, "x": 0.0, "y": 0.0, "z": 2.0}]}
    assert parse_agent_config(base).slam.normal_gradient is False  # main's
    assert parse_agent_config({**base, "slam": {"normal_gradient": True}}).slam.normal_gradient is True
    with pytest.raises(ConfigError, match="normal_gradient must be true or false"):
        parse_agent_config({**base, "slam": {"normal_gradient": "yes"}})
