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
Cells off the occupancy grid and unknown cells block nothing. Per (beacon, lookup cell) the geometry is computed once
at the cell's centre (the GP's own grid), so the mean is piecewise constant like the map's lookups.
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

# lookup cells each side over which the mean is averaged: a 3 x 3 block of 0.2 m cells is a position spread of
# 0.6 / sqrt(12) = 0.17 m, the client's position error in warehouse-long (0.1-0.2 m RMS); a sharp shadow edge taken
# at a position that far off is a wrong correction with a small variance
BLUR_CELLS = 1
_Geometry = tuple[float, float, float, float, float, float]  # (D, z_r, z_b, s_1, s_2, around excess 3-D)


class DetourMean:
    """e_b(p) = shortest path over or around the mapped obstacles of height H - straight path. `values(beacon, pts,
    H)` at points (n x 2), `params(beacon)` the candidate heights (the first the null)."""

    def __init__(self, occupancy: OccupancyMap, beacons: Mapping[str, Sequence[float]], receiver_z: float,
                 cell: float = 0.2, heights: Sequence[float] = HEIGHTS, blur: int = BLUR_CELLS) -> None:
        if not (cell > 0 and math.isfinite(receiver_z)):
            raise ValueError(f"cell must be > 0 and receiver_z finite, got {cell}, {receiver_z}")
        self.occupancy = occupancy
        self.beacons = {str(k): (float(v[0]), float(v[1]), float(v[2])) for k, v in beacons.items()}
        self.receiver_z = float(receiver_z)
        self.cell = float(cell)
        self.heights = tuple(float(h) for h in heights)
        self.blur = int(blur)
        self._blurred: dict[tuple[str, int, int, float], tuple[float, float]] = {}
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
        self._geometry: dict[tuple[str, int, int], _Geometry | None] = {}

    def clear_caches(self) -> None:
        """Forget every cached geometry and mean."""
        self._geometry.clear()
        self._blurred.clear()

    def params(self, beacon: str) -> tuple[float, ...]:
        """Candidate obstacle heights (one for the map: the same for every beacon), the null (0 m) first."""
        return self.heights

    def values(self, beacon: str, pts: np.ndarray, height: float | None) -> np.ndarray:
        """The mean at points (n x 2) for obstacles `height` m high (None or 0: zero): the excess averaged over the
        `blur` cells around each point's cell, the receiver's position uncertainty."""
        return self._moments(beacon, pts, height)[:, 0]

    def variances(self, beacon: str, pts: np.ndarray, height: float | None) -> np.ndarray:
        """The spread of the excess over those cells: what the mean's error is where the position is uncertain
        by a cell or so across a shadow's edge."""
        return self._moments(beacon, pts, height)[:, 1]

    def _moments(self, beacon: str, pts: np.ndarray, height: float | None) -> np.ndarray:
        if not height or beacon not in self.beacons:
            return np.zeros((len(pts), 2))
        out = np.empty((len(pts), 2))
        k, c = self.blur, self.cell
        for i, (x, y) in enumerate(pts):
            ix, iy = math.floor(x / c), math.floor(y / c)
            key = (beacon, ix, iy, height)
            hit = self._blurred.get(key)
            if hit is None:
                v = np.array([self.excess(beacon, (ix + dx + 0.5) * c, (iy + dy + 0.5) * c, height)
                              for dx in range(-k, k + 1) for dy in range(-k, k + 1)])
                hit = self._blurred[key] = (float(v.mean()), float(v.var()))
            out[i] = hit
        return out

    def excess(self, beacon: str, x: float, y: float, height: float) -> float:
        """Shortest path over or around obstacles `height` m high minus the straight path, at (x, y)'s cell."""
        g = self.geometry(beacon, x, y)
        if g is None:
            return 0.0
        d, zr, zb, s1, s2, around = g
        if not (height > zr + (zb - zr) * s1 / d or height > zr + (zb - zr) * s2 / d):
            return 0.0
        return min(_over_the_top(d, zr, zb, s1, s2, height), around)

    def geometry(self, beacon: str, x: float, y: float) -> _Geometry | None:
        """The height-free part of the path at the centre of (x, y)'s cell, cached; None where nothing is in the
        way."""
        ix, iy = math.floor(x / self.cell), math.floor(y / self.cell)
        key = (beacon, ix, iy)
        if key not in self._geometry:
            self._geometry[key] = self._compute(beacon, (ix + 0.5) * self.cell, (iy + 0.5) * self.cell)
        return self._geometry[key]

    def _compute(self, beacon: str, px: float, py: float) -> _Geometry | None:
        bx, by, bz = self.beacons[beacon]
        d = math.hypot(bx - px, by - py)
        om = self.occupancy
        step = 0.5 * om.resolution
        if d < 2.0 * step:
            return None
        # samples along the floor segment, from half a lookup cell off the receiver (the cell's centre is not where
        # the robot stands to the cm, and a robot is never inside an obstacle) to the beacon's foot
        s = np.arange(0.5 * self.cell, d, step)
        rows, cols = om.world_to_cell(px + (bx - px) * s / d, py + (by - py) * s / d)
        inside = om.inside(rows, cols)
        hit = np.zeros(len(s), bool)
        hit[inside] = self._occupied[rows[inside], cols[inside]]
        if not hit.any():
            return None
        s_hit = s[hit]
        zr = self.receiver_z
        return (d, zr, bz, float(s_hit[0]), float(s_hit[-1]),
                self._around(px, py, bx, by, set(self._labels[rows[hit], cols[hit]].tolist()), d, bz - zr))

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


def _hull_points(pts: np.ndarray) -> np.ndarray:
    """The convex hull's vertices of a point set (all of them for a degenerate one)."""
    try:
        return pts[ConvexHull(pts).vertices]
    except QhullError:
        return pts


def _over_the_top(d: float, zr: float, zb: float, s1: float, s2: float, h: float) -> float:
    """Excess of the taut string from (0, zr) to (d, zb) over the edges (s1, h), (s2, h): upper hull length - chord."""
    pts = [(0.0, zr), (s1, h), (s2, h), (d, zb)]
    hull: list[tuple[float, float]] = []
    for q in pts:  # Andrew's monotone chain, upper half (the points are sorted by s)
        while len(hull) >= 2 and ((hull[-1][0] - hull[-2][0]) * (q[1] - hull[-2][1])
                                  - (hull[-1][1] - hull[-2][1]) * (q[0] - hull[-2][0])) >= 0.0:
            hull.pop()
        hull.append(q)
    length = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(hull, hull[1:]))
    return length - math.hypot(d, zb - zr)
