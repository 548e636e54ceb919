"""Physical mean of a beacon's range-error GP from the lidar occupancy map: the excess length of the shortest path.

Ultrasound that cannot go straight from a ceiling beacon to the receiver arrives first along the shortest path that
bends over the top edge of the obstacle in the way or around its side (diffraction at an edge), so the range the
receiver measures is that path's length, not the straight one. A 2-D lidar map shows where the obstacles stand but
not how high they are: the height H (m above the floor) is a hyperparameter of the mean, one for the map (every
beacon sees the same obstacles), chosen with the GP's other hyperparameters (`CellGPMap.fitted_prior`, type-II
maximum likelihood summed over the beacons, with a BIC charge against H = 0, the zero mean).

Geometry, for a receiver at p (height z_r) and a beacon b (height z_b), D the horizontal distance, s the horizontal
distance from p along the segment p->b projected on the floor:
- the occupied cells the segment crosses give s_1 (the first) and s_2 (the last);
- the straight ray is at height z_r + (z_b - z_r) s / D; it is blocked when H exceeds it at s_1 or at s_2 (the ray is
  straight, so in between it is blocked only if it is at one of the ends);
- over the top: in the vertical plane of the segment, the taut string from (0, z_r) to (D, z_b) above the edges
  (s_1, H) and (s_2, H), the upper convex hull of the four points;
- around the side: the shortest floor path from p to b around the convex hull of the obstacles the segment crosses
  (connected occupied cells), either way round, lifted to 3-D as sqrt(L^2 + (z_b - z_r)^2) (the path climbs evenly
  along the unrolled side of a vertical obstacle); none when p or b lies inside that hull;
- the mean is min(over, around) - |p b| when blocked, else 0.
`per_obstacle` (off by default) passes each obstacle the segment crosses on its own, as multiple-edge diffraction
is approximated (Epstein-Peterson: each obstacle between its neighbours, the losses added): per obstacle (connected
occupied cells) its own s_1, s_2, the test whether it blocks, over its top and around its own hull, the shorter of
the two, each against the straight ray, and the excesses of the obstacles added up. The one path over the first and
last crossings, or around the hull of all of them together, sends a ray that clips one shelf row's end and then
crosses the next row over both rows from the first edge (warehouse-small: +0.81 m against the simulator's +0.04 m;
docs/localization.md, "The detour mean per obstacle crossed").
Cells off the occupancy grid and unknown cells block nothing. Per (beacon, lookup cell) the geometry is computed once
at the cell's centre (the GP's own grid), so the mean is piecewise constant like the map's lookups. The geometry does
not depend on H: the excess for every candidate height is computed from it at once, over arrays of cells and
heights, and a map version's mean takes over the previous version's paths around (a convex hull each, the costly
part) where no cell they depend on changed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from ..nav.occupancy import OCCUPIED, OccupancyMap

# m above the floor: the obstacle heights the fit chooses from; 0 is the null (an obstacle of no height blocks no
# receiver above the floor: the zero mean). Up to a room's height; the beacons of the built-ins hang at 4.8-6 m.
HEIGHTS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)

# the share of the solid obstacle's detour that the first arrival takes, the fit chooses from (1: a solid obstacle).
# A lidar map shows a footprint, not what it is made of: racking, shelving, tables and partitions are open in
# places, and sound through a gap or round a bay's end arrives before the string over the top. Fitted with the
# height, one for the map (warehouse-long seed 1: the solid-obstacle mean is 0.07 m too long on average behind the
# shelf rows at the clients, 0.13 m RMS); the BIC charges it as a second parameter unless it is 1. Not the default:
# measured on four warehouse-long clients it helped three and hurt one (docs/localization.md, the warehouse-long
# budget), so DetourMean fits the solid obstacle only (AMPLITUDES) unless given OPEN_AMPLITUDES.
OPEN_AMPLITUDES = (0.25, 0.5, 0.75, 1.0, 1.25)
AMPLITUDES = (1.0,)

# lookup cells each side over which the mean is averaged: a 3 x 3 block of 0.2 m cells is a position spread of
# 0.6 / sqrt(12) = 0.17 m, the client's position error in warehouse-long (0.1-0.2 m RMS); a sharp shadow edge taken
# at a position that far off is a wrong correction with a small variance
BLUR_CELLS = 1
_Geometry = tuple[float, float, float, float, float, float]  # (D, z_r, z_b, s_1, s_2, around excess 3-D)
# one per obstacle crossed, in the order of their first crossings, with `per_obstacle`
_Geometries = tuple[_Geometry, ...]


class DetourMean:
    """e_b(p) = shortest path over or around the mapped obstacles of height H - straight path. `values(beacon, pts,
    H)` at points (n x 2), `params(beacon)` the candidate heights (the first the null).

    `previous`: the mean of the occupancy map's last version; each path geometry it holds is taken over (its path
    around, the one costly part) where the new version changed no cell the segment samples and no cell of an
    obstacle the segment crosses (the lead offers its map every 10 s while it maps; most of it stays the same).
    `per_obstacle`: each obstacle crossed passed on its own and the excesses added up (the module's docstring; off:
    one path for all of them)."""

    def __init__(self, occupancy: OccupancyMap, beacons: Mapping[str, Sequence[float]], receiver_z: float,
                 cell: float = 0.2, heights: Sequence[float] = HEIGHTS, blur: int = BLUR_CELLS,
                 previous: DetourMean | None = None, amplitudes: Sequence[float] = AMPLITUDES,
                 per_obstacle: bool = False) -> None:
        if not (cell > 0 and math.isfinite(receiver_z)):
            raise ValueError(f"cell must be > 0 and receiver_z finite, got {cell}, {receiver_z}")
        self.occupancy = occupancy
        self.beacons = {str(k): (float(v[0]), float(v[1]), float(v[2])) for k, v in beacons.items()}
        self.receiver_z = float(receiver_z)
        self.cell = float(cell)
        self.heights = tuple(float(h) for h in heights)
        self.amplitudes = tuple(float(a) for a in amplitudes)
        self.blur = int(blur)
        self.per_obstacle = bool(per_obstacle)
        # beacon -> cell -> (mean, variance) of the averaged excess for every height of `heights`
        self._blurred: dict[str, dict[tuple[int, int], tuple[tuple[float, float], ...]]] = {}
        occupied = occupancy.data == OCCUPIED
        self._occupied = occupied
        # 8-connected obstacles; each one's convex hull (of its cells' corners) for the path around it
        self._labels, count = ndimage.label(occupied, structure=np.ones((3, 3), bool))
        self._corners: list[np.ndarray] = [np.empty((0, 2))]
        res, (ox, oy) = occupancy.resolution, occupancy.origin
        for sl, lab in zip(ndimage.find_objects(self._labels), range(1, count + 1)):
            rows, cols = np.nonzero(self._labels[sl] == lab)
            rows, cols = rows + sl[0].start, cols + sl[1].start
            pts = np.concatenate([np.column_stack([ox + (cols + i) * res, oy + (rows + j) * res])
                                  for i in (0, 1) for j in (0, 1)])
            self._corners.append(_hull_points(pts))
        self._geometry: dict[tuple[str, int, int], _Geometry | _Geometries | None] = {}
        self._inherited = self._changes_since(previous) if previous is not None else None

    def clear_caches(self) -> None:
        """Forget every cached geometry and mean (and what was taken over from the previous map)."""
        self._geometry.clear()
        self._blurred.clear()
        self._inherited = None

    def params(self, beacon: str) -> tuple:
        """Candidate parameters (one for the map: the same for every beacon), the null (0 m) first, then every
        (obstacle height, amplitude) pair of `heights` and `amplitudes`."""
        return (self.heights[0],) + tuple((h, a) for h in self.heights[1:] for a in self.amplitudes)

    @staticmethod
    def free_parameters(param) -> int:
        """What the fit charges a parameter (the BIC's count): the height, and the amplitude unless it is 1."""
        if not isinstance(param, tuple):
            return 1 if param else 0
        return 1 + (param[1] != 1.0) if param[0] else 0

    @staticmethod
    def _split(param) -> tuple[float | None, float]:
        """(height, amplitude) of a parameter: a pair, or a height alone (amplitude 1)."""
        return param if isinstance(param, tuple) else (param, 1.0)

    def values(self, beacon: str, pts: np.ndarray, param) -> np.ndarray:
        """The mean at points (n x 2) for obstacles `param` = (height m, amplitude) or a height alone (amplitude 1;
        None or 0 m: zero): the amplitude times the excess averaged over the `blur` cells around each point's
        cell, the receiver's position uncertainty."""
        height, amplitude = self._split(param)
        return amplitude * self._moments(beacon, pts, height)[:, 0]

    def variances(self, beacon: str, pts: np.ndarray, param) -> np.ndarray:
        """The spread of the (scaled) excess over those cells: what the mean's error is where the position is
        uncertain by a cell or so across a shadow's edge."""
        height, amplitude = self._split(param)
        return amplitude * amplitude * self._moments(beacon, pts, height)[:, 1]

    def _moments(self, beacon: str, pts: np.ndarray, height: float | None) -> np.ndarray:
        pts = np.asarray(pts, float).reshape(-1, 2)
        if not height or beacon not in self.beacons:
            return np.zeros((len(pts), 2))
        c = self.cell
        keys = [(math.floor(x / c), math.floor(y / c)) for x, y in pts.tolist()]
        height = float(height)
        if height not in self.heights:  # not one the fit chooses from: computed, not cached
            return self._block_moments(beacon, keys, (height,))[:, 0, :]
        j = self.heights.index(height)
        cache = self._blurred.setdefault(beacon, {})
        missing = [k for k in dict.fromkeys(keys) if k not in cache]
        if missing:  # every height at once: the geometry is the same for all of them
            rows = self._block_moments(beacon, missing, self.heights).tolist()
            # tuples of floats: the garbage collector stops tracking them (lists it would walk on every full pass)
            cache.update((k, tuple(map(tuple, r))) for k, r in zip(missing, rows))
        return np.array([cache[k][j] for k in keys], float).reshape(len(keys), 2)

    def _block_moments(self, beacon: str, keys: list[tuple[int, int]], heights: Sequence[float]) -> np.ndarray:
        """(mean, variance) of the excess over the (2 blur + 1)^2 cells around each cell, per height: (n, H, 2)."""
        k = self.blur
        block = [(dx, dy) for dx in range(-k, k + 1) for dy in range(-k, k + 1)]
        cells = [(ix + dx, iy + dy) for ix, iy in keys for dx, dy in block]
        g, valid, owner = self._geometries(beacon, cells)
        if not valid.any():  # the open floor: nothing in the way of any
            return np.zeros((len(keys), len(heights), 2))
        v = self._summed(_excess(g, valid, np.asarray(heights, float)), owner, len(cells))
        v = v.reshape(len(keys), len(block), len(heights))
        mean = v.sum(axis=1) / len(block)
        spread = v - mean[:, None, :]
        return np.stack([mean, (spread * spread).sum(axis=1) / len(block)], axis=-1)

    def excess(self, beacon: str, x: float, y: float, height: float) -> float:
        """Shortest path over or around obstacles `height` m high minus the straight path, at (x, y)'s cell."""
        key = (math.floor(x / self.cell), math.floor(y / self.cell))
        g, valid, owner = self._geometries(beacon, [key])
        return float(self._summed(_excess(g, valid, np.array([float(height)])), owner, 1)[0, 0])

    def _summed(self, v: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
        """The excess (n, H) of each cell from its rows' (`_geometries`): with `per_obstacle` the sum over the
        obstacles its segment crosses, else its one row."""
        if not self.per_obstacle:
            return v
        out = np.zeros((n, v.shape[1]))
        np.add.at(out, owner, v)
        return out

    def geometry(self, beacon: str, x: float, y: float) -> _Geometry | _Geometries | None:
        """The height-free part of the path at the centre of (x, y)'s cell, cached (with `per_obstacle`, one per
        obstacle crossed); None where nothing is in the way."""
        key = (math.floor(x / self.cell), math.floor(y / self.cell))
        self._geometries(beacon, [key])
        return self._geometry[(beacon, *key)]

    def _geometries(self, beacon: str, cells: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cells' geometries as rows (D, z_r, z_b, s_1, s_2, around), whether each row has one (the others are
        placeholders) and the cell each row is of (with `per_obstacle` a row per obstacle crossed, else one per
        cell), the missing ones computed together."""
        missing = list(dict.fromkeys(c for c in cells if (beacon, *c) not in self._geometry))
        if missing:
            self._compute(beacon, missing)
        geo = [self._geometry[(beacon, *c)] for c in cells]
        if self.per_obstacle:
            parts = [(_NO_PATH,) if g is None else g for g in geo]
            owner = np.repeat(np.arange(len(cells)), [len(p) for p in parts])
            geo = [r for p in parts for r in p]
            valid = np.array([r is not _NO_PATH for r in geo], bool)
        else:
            owner = np.arange(len(cells))
            valid = np.array([g is not None for g in geo], bool)
            geo = [_NO_PATH if g is None else g for g in geo]
        return np.array(geo, float).reshape(len(geo), 6), valid, owner

    def _compute(self, beacon: str, cells: list[tuple[int, int]]) -> None:
        """The geometries of these cells' centres: the floor segments of all of them sampled at once."""
        bx, by, bz = self.beacons[beacon]
        om = self.occupancy
        step = 0.5 * om.resolution
        c = self.cell
        centres = [((ix + 0.5) * c, (iy + 0.5) * c) for ix, iy in cells]
        ds = [math.hypot(bx - px, by - py) for px, py in centres]
        # samples along each floor segment, from half a lookup cell off the receiver (the cell's centre is not where
        # the robot stands to the cm, and a robot is never inside an obstacle) to the beacon's foot
        runs = [np.arange(0.5 * c, d, step) if d >= 2.0 * step else np.empty(0) for d in ds]
        lengths = np.array([len(r) for r in runs])
        seg = np.repeat(np.arange(len(cells)), lengths)
        s = np.concatenate(runs)
        px, py, d = (np.array(v, float)[seg] for v in ([p[0] for p in centres], [p[1] for p in centres], ds))
        rows, cols = om.world_to_cell(px + (bx - px) * s / d, py + (by - py) * s / d)
        inside = om.inside(rows, cols)
        hit = np.zeros(len(s), bool)
        hit[inside] = self._occupied[rows[inside], cols[inside]]
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        zr = self.receiver_z
        for i, (ix, iy) in enumerate(cells):
            lo, hi = bounds[i], bounds[i + 1]
            at = lo + np.flatnonzero(hit[lo:hi])
            if not len(at):
                self._geometry[(beacon, ix, iy)] = None
                continue
            r, q = rows[at], cols[at]
            (cx, cy), dist = centres[i], ds[i]
            around = self._taken_over(beacon, ix, iy, rows[lo:hi], cols[lo:hi], inside[lo:hi], r, q)
            labels = self._labels[r, q]
            if not self.per_obstacle:
                if around is None:
                    around = self._around(cx, cy, bx, by, set(labels.tolist()), dist, bz - zr)
                self._geometry[(beacon, ix, iy)] = (dist, zr, bz, float(s[at[0]]), float(s[at[-1]]), around)
                continue
            parts = []
            for k, lab in enumerate(dict.fromkeys(labels.tolist())):  # in the order the segment meets them
                mine = at[labels == lab]
                own = self._around(cx, cy, bx, by, {lab}, dist, bz - zr) if around is None else around[k]
                parts.append((dist, zr, bz, float(s[mine[0]]), float(s[mine[-1]]), own))
            self._geometry[(beacon, ix, iy)] = tuple(parts)

    def _changes_since(self, previous: DetourMean) -> tuple | None:
        """What `_taken_over` needs of the previous map: its geometries, its obstacles, the cells that changed and
        the obstacles (old and new) holding one; None if the two cannot be compared (another frame or grid)."""
        om, old = self.occupancy, previous.occupancy
        if (previous.beacons != self.beacons or previous.receiver_z != self.receiver_z or previous.cell != self.cell
                or previous.per_obstacle != self.per_obstacle
                or old.resolution != om.resolution or tuple(old.origin) != tuple(om.origin)
                or old.shape[0] > om.shape[0] or old.shape[1] > om.shape[1]):
            return None
        was = np.zeros(om.shape, bool)  # the SLAM grid only grows: the old cells in the new frame, the rest free
        was[:old.shape[0], :old.shape[1]] = previous._occupied
        changed = was != self._occupied
        old_labels = np.zeros(om.shape, previous._labels.dtype)
        old_labels[:old.shape[0], :old.shape[1]] = previous._labels
        return (previous._geometry, old_labels, changed, set(old_labels[changed & was].tolist()),
                set(self._labels[changed & self._occupied].tolist()))

    def _taken_over(self, beacon: str, ix: int, iy: int, rows: np.ndarray, cols: np.ndarray, inside: np.ndarray,
                    hit_rows: np.ndarray, hit_cols: np.ndarray) -> float | tuple[float, ...] | None:
        """The previous map's path around for this cell's segment if it still holds (the same cells sampled, the
        obstacles crossed the same in both maps: with `per_obstacle` the same ones met in the same order, so their
        paths around, one each, still hold in order); None: compute it."""
        inherited = self._inherited  # read once: clear_caches may drop it on another thread
        if inherited is None:
            return None
        geometries, old_labels, changed, old_tainted, new_tainted = inherited
        g = geometries.get((beacon, ix, iy))
        if g is None or changed[rows[inside], cols[inside]].any():
            return None
        if not old_tainted.isdisjoint(old_labels[hit_rows, hit_cols].tolist()) \
                or not new_tainted.isdisjoint(self._labels[hit_rows, hit_cols].tolist()):
            return None
        return tuple(part[5] for part in g) if self.per_obstacle else g[5]

    def _around(self, px: float, py: float, bx: float, by: float, labels: set[int], d: float, dz: float) -> float:
        """3-D excess of the shortest floor path around the hull of these obstacles; inf if p or b is inside it."""
        pts = np.concatenate([[[px, py], [bx, by]]] + [self._corners[lab] for lab in labels])
        try:
            hull = ConvexHull(pts)
        except QhullError:
            return math.inf
        ring = list(hull.vertices)  # counter-clockwise
        if 0 not in ring or 1 not in ring:
            return math.inf
        i, j = ring.index(0), ring.index(1)
        loop = pts[ring + ring[:1]]
        edges = np.hypot(*np.diff(loop, axis=0).T)
        a, b = min(i, j), max(i, j)
        one_way = float(edges[a:b].sum())
        floor_path = min(one_way, float(edges.sum()) - one_way)
        return math.hypot(floor_path, dz) - math.hypot(d, dz)


_NO_PATH = (1.0, 0.0, 1.0, 0.5, 0.5, math.inf)  # a placeholder row where nothing is in the way (masked out)


def _excess(g: np.ndarray, valid: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """The excess (n, H) of n geometries (rows D, z_r, z_b, s_1, s_2, around) for each obstacle height: where H
    exceeds the straight ray at s_1 or s_2, min(over the top, around), else 0."""
    d, zr, zb, s1, s2, around = (g[:, i:i + 1] for i in range(6))
    h = heights[None, :]
    blocked = valid[:, None] & ((h > zr + (zb - zr) * s1 / d) | (h > zr + (zb - zr) * s2 / d))
    return np.where(blocked, np.minimum(_over_the_top(d, zr, zb, s1, s2, h), around), 0.0)


def _hull_points(pts: np.ndarray) -> np.ndarray:
    """The convex hull's vertices of a point set (all of them for a degenerate one)."""
    try:
        return pts[ConvexHull(pts).vertices]
    except QhullError:
        return pts


def _over_the_top(d, zr, zb, s1, s2, h):
    """Excess of the taut string from (0, zr) to (d, zb) over the edges (s1, h), (s2, h) (arrays, broadcast): the
    upper hull's length - the chord. Andrew's monotone chain on the four points sorted by s, unrolled: (s1, h)
    stays when (s2, h) comes if it is above the line to it, and so on (the edges being level, the cross products
    and the flat edge's length reduce to the products and the difference below, exactly)."""
    up, down, rise = h - zr, zb - h, zb - zr
    run = s2 - s1
    keep1 = s1 * up - up * s2 < 0.0  # (s1, h) above the line from the receiver to (s2, h)
    keep2 = run * down < 0.0  # then (s2, h) above the line from (s1, h) to the beacon: the beacon below h
    updown = up * d
    keep1_alone = s1 * rise - updown < 0.0  # (s1, h) above the chord
    keep2_alone = s2 * rise - updown < 0.0  # (s2, h) above the chord
    chord = np.hypot(d, rise)
    climb, descent = np.hypot(s1, up), np.hypot(d - s2, down)
    length = np.where(keep1, np.where(keep2, climb + run + descent,
                                      np.where(keep1_alone, climb + np.hypot(d - s1, down), chord)),
                      np.where(keep2_alone, np.hypot(s2, up) + descent, chord))
    return length - chord
