"""The range-error GP's physical mean from the occupancy map: path geometry over / around an obstacle on hand-made
grids, the obstacle height fitted from the lead's cells (or not, falling back to the zero mean), the same correction
on the lead and on a client that received the map over the wire."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.nav.occupancy_codec import decode_occupancy, encode_occupancy
from assistloc_host.ranging.detour_mean import OPEN_AMPLITUDES, DetourMean
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap, RangeErrorMapConfig

RES = 0.05
BEACON = (8.1, 2.1, 3.0)  # x, y, height above the floor
RECEIVER_Z = 0.2


def grid(*boxes: tuple[float, float, float, float]) -> OccupancyMap:
    """A 10 x 4 m free floor with occupied boxes (x0, y0, x1, y1), cell edges on multiples of RES."""
    occ = np.zeros((80, 200), bool)
    for x0, y0, x1, y1 in boxes:
        occ[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = True
    return OccupancyMap.from_occupied(occ, RES, (0.0, 0.0))


WALL = (5.0, 0.0, 5.05, 4.0)  # a wall across the floor, lidar-thin: around its ends is far
PILLAR = (4.8, 1.8, 5.2, 2.2)


def straight(px: float, py: float) -> float:
    return math.hypot(math.hypot(BEACON[0] - px, BEACON[1] - py), BEACON[2] - RECEIVER_Z)


def test_over_a_wall_is_the_taut_string_over_its_top_edge_and_nothing_below_the_ray():
    m = DetourMean(grid(WALL), {"1": BEACON}, RECEIVER_Z)
    # receiver (2.1, 2.1) (its cell's centre), beacon 6 m away; the wall's face at s = 2.9..2.95 m
    ray_at_wall = RECEIVER_Z + (BEACON[2] - RECEIVER_Z) * 2.9 / 6.0
    assert m.excess("1", 2.05, 2.05, ray_at_wall - 0.05) == 0.0  # the ray passes above it
    for h in (2.0, 2.5):
        # the string bends over the near top edge (the first sample inside the wall, s = 2.9 m) and, the beacon
        # being higher than the wall, clears the far one on its way up
        over = math.hypot(2.9, h - RECEIVER_Z) + math.hypot(6.0 - 2.9, BEACON[2] - h)
        assert m.excess("1", 2.05, 2.05, h) == pytest.approx(over - straight(2.1, 2.1), abs=1e-9)
    assert m.excess("1", 2.05, 2.05, 2.5) > m.excess("1", 2.05, 2.05, 2.0) > 0.03  # higher: longer


def test_around_a_pillar_taller_than_the_beacon_is_the_floor_path_round_its_corner():
    m = DetourMean(grid(PILLAR), {"1": BEACON}, RECEIVER_Z)
    # (2.1, 2.1) -> (8.1, 2.1) passes 0.1 m below the pillar's top corners: round them, lifted to 3-D
    floor_path = math.hypot(2.7, 0.1) + 0.4 + math.hypot(2.9, 0.1)
    around = math.hypot(floor_path, BEACON[2] - RECEIVER_Z) - straight(2.1, 2.1)
    assert m.excess("1", 2.05, 2.05, 4.0) == pytest.approx(around, abs=1e-9)
    # a receiver whose ray misses the pillar, and one on the free floor beside it: no detour
    assert m.excess("1", 2.05, 0.45, 4.0) == 0.0
    assert m.geometry("1", 2.05, 3.65) is None


def test_no_obstacle_unknown_cells_and_a_beacon_of_unknown_position_give_no_detour():
    free = DetourMean(grid(), {"1": BEACON}, RECEIVER_Z)
    assert all(free.excess("1", x, y, 5.0) == 0.0 for x in np.linspace(0.1, 9.9, 7) for y in (0.3, 2.1, 3.7))
    unknown = grid(WALL)
    data = unknown.data.copy()
    data[data == 100] = -1
    assert DetourMean(OccupancyMap(data, RES, (0.0, 0.0)), {"1": BEACON}, RECEIVER_Z).geometry("1", 2.05, 2.05) \
        is None
    m = DetourMean(grid(WALL), {"1": BEACON}, RECEIVER_Z)
    assert not m.values("2", np.array([[2.1, 2.1]]), 2.0).any()


def detour_field(m: DetourMean, x: float, y: float) -> float:
    """The true error of this hand-made world: a 2.5 m wall's detour plus a 0.02 m common offset."""
    return m.excess("1", x, y, 2.5) + 0.02


def survey(emap: RangeErrorMap, truth, seed: int = 3, xs=np.arange(0.3, 4.0, 0.2), channel: str = "1") -> None:
    """The lead's pings on rows west of the wall, 0.03 m range noise."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for y in np.arange(0.3, 3.8, 0.4):
        for x in xs:
            for _ in range(3):
                emap.add_error(channel, t, x, y, truth(x, y) + rng.normal(0.0, 0.03), 0.03 ** 2)
                t += 0.1


def test_the_height_is_fitted_from_the_lead_cells_and_predicts_the_detour_where_it_never_drove():
    occ = grid((5.0, 2.0, 5.05, 4.0))  # the south half open: line of sight there, the detour grows northward
    m = DetourMean(occ, {"1": BEACON}, RECEIVER_Z)
    emap = RangeErrorMap(prior_mean=m)
    survey(emap, lambda x, y: detour_field(m, x, y), xs=np.arange(0.3, 2.4, 0.2))
    emap.fit_prior()
    # in use; 2.5 or 3 m (where the path round the wall's south end is the shorter, the height does not show)
    assert emap.hyper["1"][3] in ((2.5, 1.0), (3.0, 1.0))
    plain = RangeErrorMap()
    survey(plain, lambda x, y: detour_field(m, x, y), xs=np.arange(0.3, 2.4, 0.2))
    plain.fit_prior()
    # 1.5-2.4 m east of the last mapped column, north: the detour grows toward the wall (0.1-0.57 m); the map
    # without the mean carries its fitted trend instead
    far = [(x, y) for x in (3.9, 4.3, 4.7) for y in (2.7, 3.1, 3.5)]
    truth = np.array([detour_field(m, x, y) for x, y in far])
    with_mean = np.array([emap.correction("1", x, y)[0] for x, y in far])
    without = np.array([plain.lookup("1", x, y)[0] for x, y in far])
    assert np.sqrt(np.mean((with_mean - truth) ** 2)) < 0.02
    assert np.sqrt(np.mean((without - truth) ** 2)) > 2 * np.sqrt(np.mean((with_mean - truth) ** 2))


def test_an_obstacle_sound_partly_passes_gets_its_amplitude_fitted_and_its_detour_predicted_where_never_driven():
    """Racking or a table is open in places: the first arrival takes a share of the solid obstacle's detour. A
    wall whose detour is half the solid one's: the fit takes the height and the amplitude 0.5 from the lead's
    cells; the solid-obstacle mean (amplitude 1 only, the code before: its fit falls back to a lower wall or none)
    is far off where the lead never drove."""
    occ = grid((5.0, 2.0, 5.05, 4.0))
    m = DetourMean(occ, {"1": BEACON}, RECEIVER_Z, amplitudes=OPEN_AMPLITUDES)
    half = lambda x, y: 0.5 * m.excess("1", x, y, 2.5) + 0.02  # noqa: E731
    emap = RangeErrorMap(prior_mean=m)
    survey(emap, half, xs=np.arange(0.3, 2.4, 0.2))
    emap.fit_prior()
    assert emap.hyper["1"][3] in ((2.5, 0.5), (3.0, 0.5))
    solid = RangeErrorMap(prior_mean=DetourMean(occ, {"1": BEACON}, RECEIVER_Z, amplitudes=(1.0,)))
    survey(solid, half, xs=np.arange(0.3, 2.4, 0.2))
    solid.fit_prior()
    far = [(x, y) for x in (3.9, 4.3, 4.7) for y in (2.7, 3.1, 3.5)]
    truth = np.array([half(x, y) for x, y in far])
    err = np.sqrt(np.mean((np.array([emap.correction("1", x, y)[0] for x, y in far]) - truth) ** 2))
    err_solid = np.sqrt(np.mean((np.array([solid.correction("1", x, y)[0] for x, y in far]) - truth) ** 2))
    assert err < 0.02 and err_solid > 2 * err
    # the amplitude is charged as a second parameter: with the solid wall's own detour in the cells it stays 1
    again = RangeErrorMap(prior_mean=m)
    survey(again, lambda x, y: detour_field(m, x, y), xs=np.arange(0.3, 2.4, 0.2))
    again.fit_prior()
    assert again.hyper["1"][3][1] == 1.0


def test_without_support_in_the_cells_the_fit_falls_back_to_the_zero_mean_and_the_map_of_today():
    m = DetourMean(grid(WALL), {"1": BEACON}, RECEIVER_Z)
    emap, plain = RangeErrorMap(prior_mean=m), RangeErrorMap()
    flat = lambda x, y: 0.02  # noqa: E731 - the wall is lower than the ray: no detour in the data
    survey(emap, flat)
    survey(plain, flat)
    emap.fit_prior()
    plain.fit_prior()
    assert emap.hyper["1"][3] is None
    pts = [(x, y) for x in np.linspace(0.1, 9.9, 15) for y in (0.3, 2.1, 3.7)]
    assert [emap.correction("1", x, y) for x, y in pts] == [plain.correction("1", x, y) for x, y in pts]
    # a 1 m height would add at most 4 mm on 18 of the cells: noise can favour it by chance (without the BIC charge
    # seed 7 of these does), the charge keeps the zero mean
    for seed in range(8):
        again = RangeErrorMap(prior_mean=m)
        survey(again, flat, seed=seed)
        again.fit_prior()
        assert again.hyper["1"][3] is None


def test_lead_and_client_compute_the_same_correction_from_the_map_received_over_the_wire():
    occ = grid(WALL, PILLAR)
    beacons = {"1": BEACON, "2": (1.0, 3.5, 2.8)}
    lead = RangeErrorMap(prior_mean=DetourMean(occ, beacons, RECEIVER_Z))
    truth = DetourMean(occ, beacons, RECEIVER_Z)
    survey(lead, lambda x, y: truth.excess("1", x, y, 2.5))
    lead.fit_prior()
    client = RangeErrorMap()
    for b, cells in lead.cells.items():  # the cells as the replica installs them
        for k, c in cells.items():
            client.put_cell(b, k, CellSums(*c.as_tuple()))
    client.fit_prior()
    received = decode_occupancy(encode_occupancy(occ, 1)).map
    client.use_physical_mean(DetourMean(received, beacons, RECEIVER_Z))
    assert client.hyper["1"][3] == lead.hyper["1"][3] == (2.5, 1.0)
    pts = [(x, y) for x in np.linspace(0.1, 9.9, 25) for y in np.linspace(0.1, 3.9, 9)]
    got = np.array([client.correction("1", x, y) for x, y in pts])
    assert np.array_equal(got, np.array([lead.correction("1", x, y) for x, y in pts]))
    assert np.count_nonzero(got[:, 0] > 0.05) > 10  # the wall's detours are in it


def test_the_mean_is_averaged_over_a_cell_each_side_and_its_spread_is_its_variance_at_a_shadow_edge():
    m = DetourMean(grid((5.0, 2.0, 5.05, 4.0)), {"1": BEACON}, RECEIVER_Z)
    c = m.cell
    # along y at x = 4.1: line of sight far south, detour far north, the shadow's edge between
    ys = np.arange(0.5, 3.9, c) + 0.5 * c
    pts = np.column_stack([np.full(len(ys), 4.1), ys])
    sharp = np.array([m.excess("1", x, y, 2.5) for x, y in pts])
    mean, var = m.values("1", pts, 2.5), m.variances("1", pts, 2.5)
    for i in range(1, len(ys) - 1):
        block = [m.excess("1", (math.floor(4.1 / c) + dx + 0.5) * c, (math.floor(ys[i] / c) + dy + 0.5) * c, 2.5)
                 for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
        assert mean[i] == pytest.approx(np.mean(block), abs=1e-12) and var[i] == pytest.approx(np.var(block))
    edge = int(np.argmax(sharp > 0))
    assert sharp[edge - 2] == 0.0 and var[edge - 2] == 0.0  # all nine cells in line of sight
    assert var[edge] > 0.0 and 0.0 < mean[edge - 1] < sharp[edge + 1]
    assert not m.values("1", pts, None).any() and not m.variances("1", pts, 0.0).any()  # the null: nothing


ROW_END = (3.5, 2.0, 4.0, 3.5)  # a shelf row whose south end the ray y = 2.1 clips by 0.1 m
ROW = (6.0, 0.5, 6.5, 3.5)  # the next row, crossed in its middle


def test_per_obstacle_the_detours_of_a_clipped_row_end_and_the_next_row_add_up():
    """A ray that clips one row's end and then crosses the next: per obstacle, round the end's corner (a few cm) plus
    over the next row; the one path for both goes over both tops or round the hull of both rows, far longer."""
    h = 2.5  # blocks the ray at both rows
    alone = [DetourMean(grid(box), {"1": BEACON}, RECEIVER_Z).excess("1", 2.05, 2.05, h) for box in (ROW_END, ROW)]
    assert 0.0 < alone[0] < 0.01 and alone[1] > 0.05  # the corner's few mm; over the row's top
    both = grid(ROW_END, ROW)
    added = DetourMean(both, {"1": BEACON}, RECEIVER_Z, per_obstacle=True)
    assert added.excess("1", 2.05, 2.05, h) == pytest.approx(sum(alone), abs=1e-12)
    assert len(added.geometry("1", 2.05, 2.05)) == 2  # one geometry per row, the clipped end first
    assert added.geometry("1", 2.05, 2.05)[0][3] < added.geometry("1", 2.05, 2.05)[1][3]
    one_path = DetourMean(both, {"1": BEACON}, RECEIVER_Z).excess("1", 2.05, 2.05, h)
    assert one_path > sum(alone) + 0.2
    # the mean the fit sees (blurred over the cells around) is the sum too, the cells' own sums averaged
    pts = np.array([[2.1, 2.1], [2.5, 1.9]])
    sums = sum(DetourMean(grid(box), {"1": BEACON}, RECEIVER_Z).values("1", pts, h) for box in (ROW_END, ROW))
    assert np.abs(added.values("1", pts, h) - sums).max() < 1e-12


@pytest.mark.parametrize("box", [WALL, PILLAR, (4.0, 1.0, 6.0, 1.5)])
def test_per_obstacle_leaves_a_single_obstacle_unchanged(box):
    occ = grid(box)
    pts = np.array([[(ix + 0.5) * 0.2, (iy + 0.5) * 0.2] for ix in range(50) for iy in range(20)])
    one, per = DetourMean(occ, BEACONS, RECEIVER_Z), DetourMean(occ, BEACONS, RECEIVER_Z, per_obstacle=True)
    for b in BEACONS:
        for h in (1.0, 2.5, 5.0):
            assert np.array_equal(per.values(b, pts, h), one.values(b, pts, h))
            assert np.array_equal(per.variances(b, pts, h), one.variances(b, pts, h))
    assert np.count_nonzero(one.values("1", pts, 2.5)) > 20


# --- the vectorised computation against a straightforward one ------------------------------------------------------
SHELF = (4.0, 1.0, 6.0, 1.5)  # a shelf row, 2 m long, 0.5 m deep
BEACONS = {"1": BEACON, "2": (1.0, 3.5, 2.8), "3": (5.0, 0.3, 4.0)}


def reference_geometry(occ: OccupancyMap, b, cell: float, ix: int, iy: int):
    """The path geometry of the module docstring, one cell at a time: samples every half lidar cell from half a
    lookup cell off the receiver, the first and last occupied ones, the path around the convex hull (Qhull) of every
    corner of the 8-connected obstacles crossed, p and b."""
    from scipy import ndimage
    from scipy.spatial import ConvexHull, QhullError

    px, py = (ix + 0.5) * cell, (iy + 0.5) * cell
    d = math.hypot(b[0] - px, b[1] - py)
    s = np.arange(0.5 * cell, d, 0.5 * occ.resolution) if d >= occ.resolution else np.empty(0)
    rows, cols = occ.world_to_cell(px + (b[0] - px) * s / d, py + (b[1] - py) * s / d)
    inside = occ.inside(rows, cols)
    hit = np.zeros(len(s), bool)
    hit[inside] = occ.data[rows[inside], cols[inside]] == 100
    if not hit.any():
        return None
    labels, _ = ndimage.label(occ.data == 100, structure=np.ones((3, 3), bool))
    crossed = np.isin(labels, labels[rows[hit], cols[hit]])
    r, c = np.nonzero(crossed)
    corners = [(occ.origin[0] + (c + i) * occ.resolution, occ.origin[1] + (r + j) * occ.resolution)
               for i in (0, 1) for j in (0, 1)]
    pts = np.concatenate([[[px, py], [b[0], b[1]]]] + [np.column_stack(q) for q in corners])
    dz = b[2] - RECEIVER_Z
    try:
        ring = list(ConvexHull(pts).vertices)
    except QhullError:
        ring = []
    if 0 in ring and 1 in ring:
        loop = pts[ring + ring[:1]]
        edges = np.hypot(*np.diff(loop, axis=0).T)
        i, j = sorted((ring.index(0), ring.index(1)))
        one_way = edges[i:j].sum()
        around = math.hypot(min(one_way, edges.sum() - one_way), dz) - math.hypot(d, dz)
    else:
        around = math.inf
    return d, s[hit][0], s[hit][-1], around


def reference_excess(g, b, h: float) -> float:
    """min(over the top, around) where H is above the straight ray at the first or last obstacle, else 0; over the
    top: the taut string, the shortest of the polylines from the receiver through some of the edges to the beacon
    that pass above both edges."""
    if g is None:
        return 0.0
    d, s1, s2, around = g
    zr, zb = RECEIVER_Z, b[2]
    ray = lambda s: zr + (zb - zr) * s / d  # noqa: E731
    if not (h > ray(s1) or h > ray(s2)):
        return 0.0
    strings = []
    for through in ([], [(s1, h)], [(s2, h)], [(s1, h), (s2, h)]):
        line = [(0.0, zr)] + through + [(d, zb)]
        above = all(np.interp(s, [p[0] for p in line], [p[1] for p in line]) >= h - 1e-12 for s in (s1, s2))
        if above:
            strings.append(sum(math.hypot(q[0] - p[0], q[1] - p[1]) for p, q in zip(line, line[1:])))
    return min(min(strings) - math.hypot(d, zb - zr), around)


def test_the_vectorised_mean_equals_a_cell_by_cell_computation_for_every_height_and_beacon():
    occ = grid(SHELF, WALL, PILLAR)
    m = DetourMean(occ, BEACONS, RECEIVER_Z)
    cell = m.cell
    cells = [(ix, iy) for ix in range(50) for iy in range(20)]
    pts = np.array([[(ix + 0.5) * cell, (iy + 0.5) * cell] for ix, iy in cells])
    detours = 0
    for name, b in BEACONS.items():
        geo = {}
        for ix in range(-1, 51):
            for iy in range(-1, 21):
                geo[(ix, iy)] = reference_geometry(occ, b, cell, ix, iy)
        for h in (0.5, 1.0, 2.5, 4.0, 1.7):  # 1.7 m is not one of the fit's heights: computed, not cached
            block = np.array([[reference_excess(geo[(ix + dx, iy + dy)], b, h) for dx in (-1, 0, 1)
                               for dy in (-1, 0, 1)] for ix, iy in cells])
            assert np.abs(m.values(name, pts, h) - block.mean(axis=1)).max() < 1e-12
            assert np.abs(m.variances(name, pts, h) - block.var(axis=1)).max() < 1e-12
            sharp = np.array([m.excess(name, x, y, h) for x, y in pts])
            want = np.array([reference_excess(geo[c], b, h) for c in cells])
            assert np.abs(sharp - want).max() < 1e-12
            detours += np.count_nonzero(want > 0.01)
    assert detours > 1000  # the shelf, the wall and the pillar are in the way of many cells


class ReferenceMean:
    """The physical mean of the cell-by-cell computation, as CellGPMap takes one."""

    def __init__(self, occ: OccupancyMap) -> None:
        self.occ, self.geo = occ, {}

    def params(self, channel):
        return DetourMean(self.occ, {}, RECEIVER_Z).params(channel)

    def _blocks(self, channel, pts, h):
        b = BEACONS[channel]
        out = []
        for x, y in pts:
            ix, iy = math.floor(x / 0.2), math.floor(y / 0.2)
            v = []
            for key in [(ix + dx, iy + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]:
                if (channel, key) not in self.geo:
                    self.geo[(channel, key)] = reference_geometry(self.occ, b, 0.2, *key)
                v.append(reference_excess(self.geo[(channel, key)], b, h))
            out.append(v)
        return np.array(out).reshape(len(pts), 9)

    free_parameters = staticmethod(DetourMean.free_parameters)

    def values(self, channel, pts, param):
        h, a = param if isinstance(param, tuple) else (param, 1.0)
        return a * self._blocks(channel, pts, h).mean(axis=1) if h else np.zeros(len(pts))

    def variances(self, channel, pts, param):
        h, a = param if isinstance(param, tuple) else (param, 1.0)
        return a * a * self._blocks(channel, pts, h).var(axis=1) if h else np.zeros(len(pts))

    def clear_caches(self):
        self.geo.clear()


def test_the_fitted_prior_and_every_correction_equal_those_of_the_cell_by_cell_mean():
    occ = grid(SHELF, WALL)
    truth = DetourMean(occ, BEACONS, RECEIVER_Z)
    fast, slow = RangeErrorMap(prior_mean=DetourMean(occ, BEACONS, RECEIVER_Z)), RangeErrorMap()
    for emap in (fast, slow):
        for name in BEACONS:
            survey(emap, lambda x, y: truth.excess(name, x, y, 2.5) + 0.01, seed=int(name), channel=name)
    fast.fit_prior()
    slow.use_physical_mean(ReferenceMean(occ))
    assert {b: h[3] for b, h in fast.hyper.items()} == {b: h[3] for b, h in slow.hyper.items()}
    assert {h[3][0] for h in fast.hyper.values()} == {2.5}
    for b in BEACONS:
        (tf, vf, lf, _, sf, _), (ts, vs, ls, _, ss, _) = fast.hyper[b], slow.hyper[b]
        assert (vf, lf) == (vs, ls) and np.abs(np.subtract(tf, ts)).max() < 1e-12
        assert (sf is None) == (ss is None) and (sf is None or abs(sf.delta - ss.delta) < 1e-12)
    pts = [(x, y) for x in np.linspace(0.1, 9.9, 25) for y in np.linspace(0.1, 3.9, 9)]
    got = np.array([fast.correction(b, x, y) for b in BEACONS for x, y in pts])
    want = np.array([slow.correction(b, x, y) for b in BEACONS for x, y in pts])
    finite = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), finite) and np.abs(got[finite] - want[finite]).max() < 1e-12
    assert np.count_nonzero(got[:, 0] > 0.05) > 50


@pytest.mark.parametrize("per_obstacle", [False, True])
def test_a_new_map_version_takes_over_the_paths_it_left_unchanged_and_recomputes_the_others(monkeypatch,
                                                                                             per_obstacle):
    old = grid(SHELF, PILLAR)
    # the pillar grows northward, away from where most segments cross it: their samples are the same, yet the path
    # round its hull is longer; and a pallet appears near the east wall; the shelf stays as it was
    new = grid(SHELF, (4.8, 1.8, 5.2, 2.9), (9.0, 3.0, 9.2, 3.2))
    pts = np.array([[(ix + 0.5) * 0.2, (iy + 0.5) * 0.2] for ix in range(50) for iy in range(20)])
    first = DetourMean(old, BEACONS, RECEIVER_Z, per_obstacle=per_obstacle)
    for b in BEACONS:
        first.values(b, pts, 5.0)
    calls = []
    around = DetourMean._around
    monkeypatch.setattr(DetourMean, "_around", lambda self, *a: calls.append(a) or around(self, *a))
    same = DetourMean(old, BEACONS, RECEIVER_Z, previous=first, per_obstacle=per_obstacle)
    for b in BEACONS:
        assert np.array_equal(same.values(b, pts, 5.0), first.values(b, pts, 5.0))
    assert not calls  # nothing changed: no path around recomputed
    taken = DetourMean(new, BEACONS, RECEIVER_Z, previous=same, per_obstacle=per_obstacle)
    calls.clear()
    got = [(taken.values(b, pts, h), taken.variances(b, pts, h)) for b in BEACONS for h in (1.0, 2.5, 5.0)]
    recomputed = len(calls)
    fresh = DetourMean(new, BEACONS, RECEIVER_Z, per_obstacle=per_obstacle)
    calls.clear()
    want = [(fresh.values(b, pts, h), fresh.variances(b, pts, h)) for b in BEACONS for h in (1.0, 2.5, 5.0)]
    assert np.abs(np.array(got) - np.array(want)).max() < 1e-12
    assert 0 < recomputed < 0.5 * len(calls)  # most taken over, those the change reaches recomputed
    changed = [b for b in BEACONS if np.abs(fresh.values(b, pts, 5.0) - first.values(b, pts, 5.0)).max() > 0.01]
    assert changed  # and the change did move the mean


def wall_maps(amplitude: float) -> tuple[DetourMean, dict[bool, RangeErrorMap]]:
    """A 2.5 m wall over the north half whose detour the sound takes `amplitude` of, the lead's pings west of x =
    2.3 m only: the maps without and with `RangeErrorMapConfig.detour_variance`."""
    occ = grid((5.0, 2.0, 5.05, 4.0))
    m = DetourMean(occ, {"1": BEACON}, RECEIVER_Z)
    maps = {}
    for on in (False, True):
        emap = RangeErrorMap(RangeErrorMapConfig(detour_variance=on), prior_mean=DetourMean(occ, {"1": BEACON},
                                                                                            RECEIVER_Z))
        survey(emap, lambda x, y: amplitude * m.excess("1", x, y, 2.5) + 0.02, xs=np.arange(0.3, 2.4, 0.2))
        emap.fit_prior()
        maps[on] = emap
    return m, maps


BEHIND = [(x, y) for x in (3.9, 4.3, 4.7) for y in (2.7, 3.1, 3.5)]  # 1.6-2.4 m east of the lead's last cells
LEAD_LINE = [(x, y) for x in np.arange(0.3, 2.4, 0.2) for y in (0.3, 0.7, 1.1)]  # mapped, in line of sight
SHADOWED_LEAD_LINE = [(x, y) for x in np.arange(0.7, 2.0, 0.2) for y in (2.7, 3.1)]  # mapped, in the shadow


def test_the_detour_variance_covers_the_detour_behind_a_wall_the_lead_did_not_map_behind():
    """Half the solid wall's detour: the fit takes no height (the solid wall's mean fits worse than none), so the map
    carries what the lead's cells saw of the detour, 0.1-0.3 m short of it behind the wall at a stated 0.02 m (z
    1.2-11). With the option the wall's detour for every height the cells leave possible, weighted by its
    probability, is the variance there: each error within 1.5 sigma, sigma at least 0.3 of the 2.5 m wall's excess.
    On the lead's line the variance stays about the GP's, and the means do not change anywhere."""
    m, maps = wall_maps(0.5)
    off, on = maps[False], maps[True]
    assert off.hyper["1"][3] is None and off.hyper["1"][5] is None
    assert on.hyper["1"][3] is None and on.hyper["1"][5]
    truth = {p: 0.5 * m.excess("1", *p, 2.5) + 0.02 for p in BEHIND}
    z_off = [abs(truth[p] - off.correction("1", *p)[0]) / math.sqrt(off.correction("1", *p)[1]) for p in BEHIND]
    assert sum(z > 3.0 for z in z_off) >= 6
    for p in BEHIND:
        mean, var, _ = on.correction("1", *p)
        assert mean == off.correction("1", *p)[0]
        assert abs(truth[p] - mean) <= 1.5 * math.sqrt(var)
        assert math.sqrt(var) >= 0.3 * m.excess("1", *p, 2.5)
    for p in LEAD_LINE:
        assert on.correction("1", *p)[0] == off.correction("1", *p)[0]
        assert on.correction("1", *p)[1] <= 1.1 * off.correction("1", *p)[1]
    # mapped cells in the shadow: the cells observe the detour there, so the variance grows far less than behind
    # the wall (the part the GP's smoothing of the cells misses of it, not the detour itself)
    for p in SHADOWED_LEAD_LINE:
        assert m.excess("1", *p, 2.5) > 0.03
        assert on.correction("1", *p)[1] <= 2.5 * off.correction("1", *p)[1]


def test_the_detour_variance_of_a_fitted_detour_is_the_share_its_error_is_on_the_lead_cells():
    """The fit takes the wall: the solid wall's own detour in the cells leaves no residual that grows with it, so
    the option adds nothing; 0.7 of it leaves 0.3 of the detour as the residual, and behind the wall the variance
    grows by a share of the detour's unobserved part."""
    _, exact = wall_maps(1.0)
    assert exact[True].hyper["1"][3] is not None and exact[True].hyper["1"][5][0][1] == 0.0
    pts = BEHIND + LEAD_LINE
    assert [exact[True].correction("1", *p) for p in pts] == [exact[False].correction("1", *p) for p in pts]
    _, open_wall = wall_maps(0.7)
    (param, share), = open_wall[True].hyper["1"][5]
    assert param == open_wall[True].hyper["1"][3] and 0.01 < share < 0.3 ** 2 * 1.5
    assert all(open_wall[True].correction("1", *p)[1] > 1.1 * open_wall[False].correction("1", *p)[1]
               for p in BEHIND)
