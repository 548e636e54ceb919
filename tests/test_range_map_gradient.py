"""The range-error map as part of the measurement model: its slope in the position (central differences over the lookup
cells, or the statistical linearisation over the position's covariance) and a client crossing a sharp shadow edge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.estimators import RangeEstimator
from assistloc_host.localization import Beacon, BeaconTable
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap
from assistloc_host.ranging.range_filter import RangeFilterConfig

PLANE = (0.02, 0.07, -0.04)  # e = c + a x + b y (m, m/m)


def plane_map() -> RangeErrorMap:
    """A map whose cells hold a plane exactly (and many samples each): its fitted trend is the plane, its GP residual
    nothing, so every lookup is the plane at the cell's centre."""
    m = RangeErrorMap()
    c, a, b = PLANE
    for ix in range(0, 30):
        for iy in range(0, 30):
            x, y = (ix + 0.5) * m.config.cell, (iy + 0.5) * m.config.cell
            e = c + a * x + b * y
            m.put_cell("1", (ix, iy), CellSums(1e6, 1e6 * e, 1e6 * e * e, 50, 0.0, 1))
    m.fit_prior()
    return m


def smooth_field(x: float, y: float) -> float:
    return 0.1 * math.sin(0.8 * x) + 0.03 * y


def test_the_correction_gradient_is_the_maps_slope_between_cells_and_the_fields_where_the_map_is_dense():
    m = plane_map()
    for x, y in ((1.03, 2.71), (3.3, 0.9), (4.5, 4.5)):
        assert m.correction_gradient("1", x, y) == pytest.approx(PLANE[1:], abs=1e-9)
    assert m.correction_gradient("2", 3.0, 3.0) == (0.0, 0.0)  # a beacon the map does not hold: no slope
    # a smooth field surveyed densely with noise: the slope is the field's, and the central difference of
    # `correction` over the neighbouring cells
    rng = np.random.default_rng(5)
    s = RangeErrorMap()
    for x in np.arange(0.0, 6.0, 0.05):
        for y in np.arange(0.0, 4.0, 0.1):
            s.add_error("1", 0.0, x, y, smooth_field(x, y) + rng.normal(0.0, 0.01), 0.01 ** 2)
    s.fit_prior()
    c = s.config.cell
    for x, y in ((1.5, 2.1), (2.3, 1.1), (3.9, 2.9), (4.7, 1.7)):
        gx, gy = s.correction_gradient("1", x, y)
        fd_x = (s.correction("1", x + c, y)[0] - s.correction("1", x - c, y)[0]) / (2 * c)
        fd_y = (s.correction("1", x, y + c)[0] - s.correction("1", x, y - c)[0]) / (2 * c)
        assert (gx, gy) == pytest.approx((fd_x, fd_y), abs=1e-12)
        assert gx == pytest.approx(0.08 * math.cos(0.8 * x), abs=0.02) and gy == pytest.approx(0.03, abs=0.02)


def test_at_an_uncertain_position_a_plane_is_its_own_linearisation_and_a_step_leaves_a_residual():
    m = plane_map()
    cov = np.array([[0.04, 0.01], [0.01, 0.02]])
    mean, var, length, g, residual = m.correction_spread("1", 2.33, 3.14, cov)
    c, a, b = PLANE
    assert mean == pytest.approx(c + a * 2.33 + b * 3.14, abs=1e-9)  # the surface between the cells, not the cell's
    assert g == pytest.approx((a, b), abs=1e-9) and residual == pytest.approx(0.0, abs=1e-12)
    assert (var, length) == m.correction("1", 2.33, 3.14)[1:]  # the map's own variance and length stay
    # a sharp step (0.5 m north of y = 3): over a position 0.2 m uncertain across it the mean lies between its two
    # levels, the slope points across it and what no plane holds is left as a variance; far from it nothing
    step = RangeErrorMap()
    for ix in range(30):
        for iy in range(30):
            e = 0.5 if iy >= 15 else 0.0
            step.put_cell("1", (ix, iy), CellSums(1e6, 1e6 * e, 1e6 * e * e, 50, 0.0, 1))
    step.fit_prior()
    mean, _, _, (gx, gy), residual = step.correction_spread("1", 3.05, 3.05, np.diag([0.04, 0.04]))
    assert 0.1 < mean < 0.4 and gy > 0.5 and abs(gx) < 0.05 and residual > 0.015 ** 2
    here = step.correction("1", 3.0, 4.5)[0]
    mean, _, _, g, residual = step.correction_spread("1", 3.0, 4.5, np.diag([0.01, 0.01]))
    assert mean == pytest.approx(here, abs=0.01) and np.hypot(*g) < 0.1 and residual < 0.005 ** 2
    assert step.correction_spread("2", 3.0, 3.0, np.eye(2)) is None  # no map: no correction


# A client crossing a sharp shadow edge: beacons 3 and 4 (north) are 0.5 m long north of y = 5 (an NLOS detour),
# mapped densely and well by the lead; the client's start is uncertain by 0.2 m (its covariance honest) just south of
# the edge, so at the crossing it does not know on which side it is.
BEACONS = {1: (0.0, 0.0, 3.0), 2: (10.0, 0.0, 3.0), 3: (10.0, 10.0, 3.0), 4: (0.0, 10.0, 3.0)}
RECEIVER_Z = 0.2
EDGE_Y, STEP, START_SIGMA = 5.0, 0.5, 0.2


def _shadow(b: int, y: float) -> float:
    return STEP if b in (3, 4) and y > EDGE_Y else 0.0


def _edge_map() -> RangeErrorMap:
    rng = np.random.default_rng(1)
    m = RangeErrorMap()
    for b in BEACONS:
        for x in np.arange(3.0, 7.01, 0.1):
            for y in np.arange(1.0, 9.01, 0.1):
                m.add_error(str(b), 0.0, x, y, _shadow(b, y) + rng.normal(0.0, 0.02), 0.05 ** 2)
    m.fit_prior()
    return m


def _cross(emap: RangeErrorMap, seed: int, **config) -> tuple[float, float]:
    """(RMSE, largest position NEES) over 12 s driving north across the edge at 0.3 m/s from y = 4.9."""
    rng = np.random.default_rng(seed)
    est = RangeEstimator(BeaconTable(Beacon(k, *v) for k, v in BEACONS.items()), RECEIVER_Z, (0.0, 0.0),
                         RangeFilterConfig(stated_sigma=0.05, **config), 0.05 ** 2, emap)
    pose = np.array([5.0, 4.9, math.pi / 2])
    est.start(0.0, pose + (*rng.normal(0.0, START_SIGMA, 2), 0.0), np.diag([START_SIGMA ** 2] * 2 + [0.02 ** 2]))
    dt, v = 0.08, 0.3
    err, nees = [], []
    for k in range(1, 150):
        t = k * dt
        pose = pose + (math.cos(pose[2]) * v * dt, math.sin(pose[2]) * v * dt, 0.0)
        est.odometry(t, v + rng.normal(0.0, 0.02), rng.normal(0.0, 0.01), np.diag([0.02 ** 2, 0.01 ** 2]))
        est.heading(t, pose[2] + rng.normal(0.0, 0.05))
        b = 1 + k % 4
        bx, by, bz = BEACONS[b]
        r = math.sqrt((pose[0] - bx) ** 2 + (pose[1] - by) ** 2 + (bz - RECEIVER_Z) ** 2)
        est.range(t, b, r + _shadow(b, pose[1]) + rng.normal(0.0, 0.05), 0.05 ** 2)
        (x, y, _), P = est.filter.pose()
        d = np.array([x, y]) - pose[:2]
        err.append(float(d @ d))
        nees.append(float(d @ np.linalg.solve(P[:2, :2], d)))
    return math.sqrt(float(np.mean(err))), max(nees)


def test_crossing_a_shadow_edge_unsure_of_its_side_the_maps_slope_keeps_the_filter_honest():
    """With the correction a constant looked up at the predicted position, a start on the wrong side of the edge
    gets the other side's correction at a map variance of 0.014 m and is pulled further off (position NEES up to
    37); with the map's slope in the model (its uncertain-input variance in R, or the EKF's H = u + g) the range
    knows the correction is unsure there."""
    emap = _edge_map()
    seeds = range(1, 9)
    off = np.array([_cross(emap, s) for s in seeds])
    for mode in ({"map_gradient": "input"}, {"map_gradient": "input", "map_spread": "sigma"},
                 {"map_gradient": "jacobian", "map_spread": "sigma"}):
        got = np.array([_cross(emap, s, **mode) for s in seeds])
        assert got[:, 0].mean() < 0.9 * off[:, 0].mean(), (mode, got[:, 0].mean(), off[:, 0].mean())
        assert got[:, 1].mean() < 0.8 * off[:, 1].mean(), (mode, got[:, 1].mean(), off[:, 1].mean())


def test_an_unknown_gradient_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="map_gradient"):
        RangeFilterConfig(map_gradient="exact")
    with pytest.raises(ValueError, match="map_spread"):
        RangeFilterConfig(map_spread="grid")
    assert RangeFilterConfig(map_gradient="jacobian", map_spread="detour").map_spread == "detour"


RAMP = 0.8  # m/m: the physical mean's rise north of y = 2 (a detour growing toward a row)
TILT = -0.3  # m/m: the cells' part the physical mean does not explain (the GP's trend and residual take it)


class Ramp:
    """A physical mean with one parameter (its amplitude; None the null): RAMP per m north of y = 2, 0 south of it."""

    def params(self, channel: str) -> tuple:
        return (None, 1.0)

    def values(self, channel: str, pts: np.ndarray, param) -> np.ndarray:
        return np.zeros(len(pts)) if param is None else param * RAMP * np.maximum(pts[:, 1] - 2.0, 0.0)

    def variances(self, channel: str, pts: np.ndarray, param) -> np.ndarray:
        return np.zeros(len(pts))

    def clear_caches(self) -> None:
        pass

    def free_parameters(self, param) -> int:
        return 0 if param is None else 1


def ramp_map() -> RangeErrorMap:
    """Cells holding the ramp plus a tilt in x exactly: the fit takes the ramp (amplitude 1) and the tilt as trend."""
    m = RangeErrorMap(prior_mean=Ramp())
    c = m.config.cell
    for ix in range(0, 30):
        for iy in range(0, 30):
            x, y = (ix + 0.5) * c, (iy + 0.5) * c
            e = 0.1 + TILT * x + RAMP * max(y - 2.0, 0.0)
            m.put_cell("1", (ix, iy), CellSums(1e6, 1e6 * e, 1e6 * e * e, 50, 0.0, 1))
    m.fit_prior()
    return m


def test_the_detour_slope_is_the_physical_means_alone_with_the_residual_held_constant():
    m = ramp_map()
    assert m.hyper["1"][3] == 1.0  # the fit took the ramp
    for x, y in ((1.03, 3.71), (3.3, 4.1), (4.5, 5.5)):
        # the map's own slope has the tilt the cells hold beside the ramp; the detour slope only the ramp's
        assert m.correction_gradient("1", x, y) == pytest.approx((TILT, RAMP), abs=0.01)
        assert m.detour_gradient("1", x, y) == pytest.approx((0.0, RAMP), abs=1e-9)
    assert m.detour_gradient("1", 3.0, 1.1) == pytest.approx((0.0, 0.0), abs=1e-9)  # south of the ramp: flat
    assert m.detour_gradient("2", 3.0, 3.0) == (0.0, 0.0)  # a beacon the map does not hold: no slope
    m.use_prior({"1": (m.hyper["1"][0], *m.hyper["1"][1:3], None, None, None)})  # a fit that took the null
    assert m.detour_gradient("1", 3.3, 4.1) == (0.0, 0.0)
    assert m.correction_gradient("1", 3.3, 4.1)[1] == pytest.approx(RAMP, abs=0.05)  # the cells still slope


def test_the_assisted_filter_takes_the_detour_slope_with_map_spread_detour(monkeypatch):
    m = ramp_map()
    seen = {}
    for spread in ("cells", "detour"):
        est = RangeEstimator(BeaconTable([Beacon(1, 0.0, 0.0, 3.0)]), RECEIVER_Z, (0.0, 0.0),
                             RangeFilterConfig(stated_sigma=0.05, map_gradient="jacobian", map_spread=spread),
                             0.05 ** 2, m)
        est.start(0.0, np.array([3.3, 4.1, 0.0]), np.diag([0.01, 0.01, 0.001]))
        monkeypatch.setattr(est.filter, "range", lambda *a, **k: seen.__setitem__(spread, a[10]))
        est.range(0.1, 1, 5.0, 0.05 ** 2)
    assert seen["cells"] == pytest.approx((TILT, RAMP), abs=0.01)
    assert seen["detour"] == pytest.approx((0.0, RAMP), abs=1e-9)
