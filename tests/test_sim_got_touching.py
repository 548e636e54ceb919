"""Touching footprints in the GoT NLOS model (issue 12z): a row of touching shelf bays is one obstacle, no sound
passes between or through them, and a face two boxes share is no mirror."""

import math

import numpy as np
import pytest

from assistloc_host.sim.got import TallObstacles, nlos_detour, reflection_paths
from assistloc_host.sim.scenario import load_scenario

HEIGHT = 2.5  # m, warehouse-small's pallet racking


def _boxes(*rects: tuple[float, float, float, float], height: float = HEIGHT) -> TallObstacles:
    """Axis-aligned boxes (x0, y0, x1, y1), one shape each, in the corner order scenario.py gives a box."""
    edges, ids = [], []
    for k, (x0, y0, x1, y1) in enumerate(rects):
        c = np.array([[x1, y1], [x0, y1], [x0, y0], [x1, y0]])
        edges.append(np.hstack([c, np.roll(c, -1, axis=0)]))
        ids += [k] * 4
    e = np.vstack(edges)
    return TallObstacles(e, np.full(len(e), height), np.array(ids))


# warehouse-small's lower shelf row: three 4 m bays touching at x = 6 and 10.
BAYS = _boxes((2.0, 2.8, 6.0, 3.8), (6.0, 2.8, 10.0, 3.8), (10.0, 2.8, 14.0, 3.8))
ROW = _boxes((2.0, 2.8, 14.0, 3.8))


def _over(r, b, xs_ys, height=HEIGHT):
    """Longest path r -> top edge point -> b over the given crossing points (x, y), minus the straight line."""
    return max(math.dist(r, (x, y, height)) + math.dist((x, y, height), b) for x, y in xs_ys) - math.dist(r, b)


def test_behind_the_middle_bay_the_detour_is_over_the_row_or_round_its_end_never_round_one_bay():
    """Receiver in the aisle behind the middle bay, beacon beyond the row's west end: the sound goes over the
    top or round the whole 12 m row's west end (its corner (2, 3.8)), whichever is shorter; round the middle bay
    alone (its corner (6, 3.8), then straight on) runs through the solid west bay."""
    r = np.array([8.5, 4.3, 0.2])
    wins, gaps = set(), []
    for b in (np.array([1.0, 1.5, 4.0]), np.array([1.0, 1.5, 0.5])):  # high: over wins; low: round the end
        direct = math.dist(r, b)
        y = lambda yy: (r[0] + (b[0] - r[0]) * (yy - r[1]) / (b[1] - r[1]), yy)  # noqa: E731
        over = _over(r, b, [y(3.8), y(2.8)])
        end = math.dist(r[:2], (2.0, 3.8)) + math.dist((2.0, 3.8), b[:2])
        around_row = math.hypot(end, b[2] - r[2]) - direct
        one_bay = math.dist(r[:2], (6.0, 3.8)) + math.dist((6.0, 3.8), b[:2])  # straight through the west bay
        around_bay = math.hypot(one_bay, b[2] - r[2]) - direct
        got = nlos_detour(BAYS, r, b)
        assert got == pytest.approx(min(over, around_row), abs=1e-9)
        wins.add(over < around_row)
        gaps.append(got - min(over, around_bay))  # against the per-bay value, round the middle bay's end
    assert wins == {True, False}  # both ways taken
    assert min(gaps) >= -1e-9 and max(gaps) > 0.3


def test_three_touching_bays_give_the_detour_of_one_12_m_row_everywhere():
    rng = np.random.default_rng(12)
    n = 0
    for _ in range(400):
        r = np.array([rng.uniform(0.0, 16.0), rng.choice([rng.uniform(0.0, 2.7), rng.uniform(3.9, 6.0)]), 0.2])
        b = np.array([rng.uniform(0.0, 16.0), rng.uniform(0.0, 10.0), rng.uniform(3.0, 6.0)])
        if 2.8 <= b[1] <= 3.8:
            continue
        row = nlos_detour(ROW, r, b)
        n += row > 0.0
        assert nlos_detour(BAYS, r, b) == pytest.approx(row, abs=1e-9)
    assert n > 100  # most pairs are blocked: the comparison is not vacuous


def test_warehouse_small_behind_the_middle_bay_beacons_201_and_203_go_over_the_row():
    """The issue's case: behind the middle bay of the lower row, b201 (2, 2, 4) and b203 (14, 2, 5) were heard
    round the middle bay's end through its neighbours; now over the top, shorter than round the row's end."""
    sc = load_scenario("warehouse-small")
    tall = sc.tall_obstacles(0.2)
    r = np.array([8.0, 4.3, 0.2])
    for bid in (201, 203):
        beacon = next(bc for bc in sc.beacons if bc.id == bid)
        b = np.array([beacon.x, beacon.y, beacon.z])
        corner = (2.0, 3.8) if beacon.x < 8.0 else (14.0, 3.8)
        end = math.dist(r[:2], corner) + math.dist(corner, b[:2])  # b at the row's end x, below it
        over = nlos_detour(tall, r, b, side_paths=False)
        assert over < math.hypot(end, b[2] - r[2]) - math.dist(r, b)
        assert nlos_detour(tall, r, b) == pytest.approx(over, abs=1e-12)
        assert over > 0.28


def _pair_beside_the_row(rng: np.random.Generator, north: float, beacon_z: tuple[float, float]):
    """A receiver (0.2 m up) and a beacon drawn either side of the row at y 2.8-3.8 m, never inside it."""
    r = np.array([rng.uniform(0.0, 16.0), rng.choice([rng.uniform(0.0, 2.7), rng.uniform(3.9, 6.0)]), 0.2])
    b = np.array([rng.uniform(0.0, 16.0), rng.choice([rng.uniform(0.0, 2.7), rng.uniform(3.9, north)]),
                  rng.uniform(*beacon_z)])
    return r, b


def test_separated_boxes_give_the_detour_they_gave_before_the_grouping():
    """Boxes 0.5 m apart are not joined: the detour is each box's own, added up, exactly as before issue 12z
    (side paths through the gap included)."""
    apart = _boxes((2.0, 2.8, 5.75, 3.8), (6.25, 2.8, 9.75, 3.8), (10.25, 2.8, 14.0, 3.8))
    singles = [_boxes(rect) for rect in ((2.0, 2.8, 5.75, 3.8), (6.25, 2.8, 9.75, 3.8), (10.25, 2.8, 14.0, 3.8))]
    assert len(set(apart.faces.group.values())) == 3
    rng = np.random.default_rng(3)
    n = 0
    for _ in range(300):
        r, b = _pair_beside_the_row(rng, 10.0, (3.0, 6.0))
        each = [nlos_detour(s, r, b) for s in singles]
        n += sum(d > 0.0 for d in each) > 1
        assert nlos_detour(apart, r, b) == sum(each, 0.0)
    assert n > 10  # pairs blocked by more than one box


def test_a_lone_box_is_unchanged():
    """A lone box 0.4 x 1.0 m taller than the beacon: round its corners (+-0.2, 0.5), as before."""
    r, b = np.array([-2.0, 0.0, 0.2]), np.array([2.0, 0.0, 3.0])
    tall = _boxes((-0.2, -0.5, 0.2, 0.5), height=10.0)
    flat = 2 * math.hypot(1.8, 0.5) + 0.4
    assert nlos_detour(tall, r, b) == pytest.approx(math.hypot(flat, 2.8) - math.dist(r, b), abs=1e-9)


def test_an_l_of_touching_boxes_lets_no_side_path_through_its_joint():
    """Two boxes touching in an L, the receiver inside the L's corner: round the vertical box alone would pass
    through the joint with the horizontal one. The detour is each box's over-the-top, added up."""
    a, v = (0.0, 0.0, 4.0, 1.0), (3.0, 1.0, 4.0, 4.0)
    ell = _boxes(a, v, height=2.0)
    r, b = np.array([2.0, 2.0, 0.2]), np.array([6.0, -1.0, 3.0])
    assert not ell.faces.convex[0]
    over_each = nlos_detour(_boxes(a, height=2.0), r, b, side_paths=False) + \
        nlos_detour(_boxes(v, height=2.0), r, b, side_paths=False)
    assert nlos_detour(ell, r, b) == pytest.approx(over_each, abs=1e-12)
    alone = nlos_detour(_boxes(v, height=2.0), r, b)  # round the vertical box's corner (3, 1): the joint
    assert 0.0 < alone < nlos_detour(_boxes(v, height=2.0), r, b, side_paths=False)


def test_a_face_two_touching_bays_share_is_no_mirror():
    """Receiver north of the middle bay, beacon south-east of the row's joint at x = 6: the west bay's east face
    (x = 6) would mirror the beacon if the middle bay were not there; with it, both legs' way is through the
    middle bay, so no such path; every reflection is one off the row's outer faces."""
    r, b = np.array([8.0, 4.3, 0.2]), np.array([7.0, 2.3, 2.0])
    internal = math.dist(r, (5.0, 2.3, 2.0))  # the beacon mirrored in x = 6
    west_alone = _boxes((2.0, 2.8, 6.0, 3.8))
    assert any(abs(p - internal) < 1e-9 for p in reflection_paths(west_alone, r, b))  # a real mirror alone
    assert not any(abs(p - internal) < 1e-9 for p in reflection_paths(BAYS, r, b))
    rng = np.random.default_rng(5)
    n = 0
    for _ in range(300):
        r, b = _pair_beside_the_row(rng, 6.0, (1.0, 4.0))
        row = reflection_paths(ROW, r, b)
        n += bool(row)
        assert reflection_paths(BAYS, r, b) == pytest.approx(row, abs=1e-9)
    assert n > 100


def test_a_ray_through_both_arms_of_a_u_goes_round_it_once():
    """A U of three touching boxes 10 m tall (open to the north), a ray crossing both arms low: the sound goes over each arm
    or once round the whole U, never round the hull once per arm crossed."""
    west, base, east = (0.0, 0.0, 1.0, 4.0), (1.0, 0.0, 5.0, 1.0), (5.0, 0.0, 6.0, 4.0)
    u = _boxes(west, base, east, height=10.0)
    r, b = np.array([-1.0, 2.0, 0.2]), np.array([7.0, 3.0, 3.5])
    assert not u.faces.convex[0]
    overs = sum(nlos_detour(_boxes(arm, height=10.0), r, b, side_paths=False) for arm in (west, east))
    flat = math.dist(r[:2], (0.0, 4.0)) + 6.0 + math.dist((6.0, 4.0), b[:2])  # round the north corners
    side = math.hypot(flat, b[2] - r[2]) - math.dist(r, b)
    assert min(nlos_detour(_boxes(arm, height=10.0), r, b, side_paths=False) for arm in (west, east)) > side
    assert nlos_detour(u, r, b) == pytest.approx(min(overs, side), abs=1e-9)
