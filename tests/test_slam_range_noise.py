"""Which hits the SLAM maps, from the sensor's range noise and the keyframe's yaw uncertainty (SlamConfig
range_sigma_const / range_sigma_rel, map_max_sigma_cells): far hits whose error across the surface exceeds a cell
must not smear walls, hits that are precise must be mapped however far they are."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.slam.carmen import carmen_config
from assistloc_host.slam.grid import OccupancyGrid, incidence_sin
from assistloc_host.slam.mapper import Keyframe, Slam, SlamConfig

SICK = dict(range_sigma_const=0.015, range_sigma_rel=0.0, map_max_range=20.0)


def wall_scan(max_x: float = 14.0) -> np.ndarray:
    """Hits (laser frame, scan order) on a wall along y = 1.0 from x = 0.5 to max_x (seen at ever more grazing
    incidence), then on a wall across the beam at x = 12.0, y from -3.0 to 0.0 (seen head-on), at 0.5 degree steps."""
    a = np.radians(np.arange(-14.0, 63.0, 0.5))
    pts = []
    for ang in a:
        c, s = math.cos(ang), math.sin(ang)
        if s > 0 and (r := 1.0 / s) * c <= max_x and r * c >= 0.5:
            pts.append((r * c, 1.0))
        elif c > 0 and s <= 0 and -3.0 <= 12.0 * s / c <= 0.0:
            pts.append((12.0, 12.0 * s / c))
    p = np.array(pts)
    return p[np.argsort(np.arctan2(p[:, 1], p[:, 0]))]


def test_normal_sigma_projects_range_noise_and_yaw_lever_on_the_surface_normal():
    slam = Slam(SlamConfig(**SICK))
    pts = wall_scan()
    sig = slam.normal_sigma(pts, np.zeros(2), 0.005)
    r = np.hypot(pts[:, 0], pts[:, 1])
    far_grazing = (pts[:, 1] == 1.0) & (pts[:, 0] > 10.0)
    head_on = (pts[:, 0] == 12.0) & (pts[:, 1] > -1.0) & (pts[:, 1] < -0.1)  # not next to the depth jump
    # Along the beam the range error hardly moves a grazing hit off its wall; the yaw lever r·σθ moves it fully.
    assert np.allclose(sig[far_grazing], r[far_grazing] * 0.005, rtol=0.02)
    # Head-on, a yaw error slides the hit along the wall: only the range noise is left.
    assert np.allclose(sig[head_on], 0.015, rtol=0.05)
    # The A1's noise grows with range: head-on at 12 m it is 2 mm + 0.5 %.
    a1 = Slam(SlamConfig()).normal_sigma(pts, np.zeros(2), 0.0)
    assert np.allclose(a1[head_on], 0.002 + 0.005 * r[head_on], rtol=0.05)


def test_incidence_is_unknown_across_a_depth_jump():
    pts = np.array([[1.0, 0.0], [1.0, 0.05], [5.0, 0.3], [1.0, 0.15], [1.0, 0.2]])
    d = pts.copy()
    s = incidence_sin(pts, d, np.hypot(d[:, 0], d[:, 1]))
    assert np.isnan(s[1]) and np.isnan(s[3]) and s[0] > 0.99  # their tangents span the jump


def _mapped(config: SlamConfig, yaw_error: float, yaw_sigma: float) -> OccupancyGrid:
    slam = Slam(config)
    pts = wall_scan().astype(np.float32)
    kf = Keyframe(0.0, pts, np.zeros(2), yaw_sigma)
    kf.mapped = slam.mapped_hits(kf)
    grid = OccupancyGrid(config.resolution)
    for _ in range(3):
        slam._integrate(grid, np.array([0.0, 0.0, yaw_error]), kf)
    return grid


def _occupied_xy(grid: OccupancyGrid) -> np.ndarray:
    rows, cols = np.nonzero(grid.occupied())
    return grid.origin + (np.column_stack([cols, rows]) + 0.5) * grid.resolution


def test_a_far_grazing_hit_from_an_uncertain_yaw_does_not_smear_the_wall():
    # The keyframe's yaw is 10 mrad off, as uncertain as its match said: beyond 5 m the grazing wall's hits land
    # more than a cell off the wall. They must not be mapped; the precise head-on wall 12 m away must be.
    occ = _occupied_xy(_mapped(SlamConfig(**SICK), 0.01, 0.01))
    along = occ[(occ[:, 0] > 0.5) & (occ[:, 0] < 11.5)]
    assert np.abs(along[:, 1] - 1.0).max() <= 0.075
    across = occ[np.abs(occ[:, 0] - 12.0) <= 0.1]
    assert len(across) >= 40  # 3 m of wall at 5 cm
    # Without the noise model (every hit to 20 m mapped) the same keyframe smears the wall by two cells.
    blind = _occupied_xy(_mapped(SlamConfig(**SICK, map_max_sigma_cells=math.inf), 0.01, 0.01))
    along = blind[(blind[:, 0] > 0.5) & (blind[:, 0] < 11.5)]
    assert np.abs(along[:, 1] - 1.0).max() > 0.075


def test_a_certain_keyframe_maps_its_far_grazing_hits():
    occ = _occupied_xy(_mapped(SlamConfig(**SICK), 0.0, 0.001))
    assert occ[(np.abs(occ[:, 1] - 1.0) < 0.06)][:, 0].max() > 11.0


def test_the_a1_keeps_its_range_cap_and_carmen_logs_declare_the_sick_noise():
    a1 = SlamConfig()
    assert a1.map_max_range == 6.0 and a1.range_sigma_rel == 0.005
    sick = carmen_config(max_range=20.0, resolution=0.05, laser_pose=(0.0, 0.0, 0.0), loop_closure=True)
    assert sick.range_sigma_rel == 0.0 and sick.map_max_range == 20.0 and sick.match_max_range == 5.0
