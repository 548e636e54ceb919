"""2-D world geometry: boxes, segments and circles; vectorised ray casting, collision tests, rasters.

Every obstacle is reduced to line segments (box edges, free segments) and circles, so one ray caster serves
all of them. All functions take and return numpy arrays; scalars are accepted wherever arrays are.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# CSV kinds that are boxes (centre, size, yaw) and kinds that are cylinders (diameter = size_x).
BOX_KINDS = frozenset({"wall", "box", "cardboard_box", "cinder", "cinder_block"})
CIRCLE_KINDS = frozenset({"barrel", "barrel_cylinder", "cylinder", "circle"})

_RAY_CHUNK = 4096  # rays per block, keeps the (rays x segments) work arrays a few MB
_SEG_BLOCKS = (16, 32, 64, 128)  # segments done after each pass, nearest first; the rest in one last pass
# A ray stops looking once its hit is this share of the next segments' distance bound: the computed t of a
# grazing ray (|denom| down to 1e-12) is off by a relative ~1e-2 at most over a 10 m floor, so no skipped
# segment's computed hit can be nearer.
_SEG_BOUND_SHARE = 0.9


class WorldFormatError(ValueError):
    """A world file line that cannot be understood."""


@dataclass(frozen=True)
class Box:
    """Rectangle of size (sx, sy) along its own axes, centred at (cx, cy), rotated by yaw."""

    cx: float
    cy: float
    sx: float
    sy: float
    yaw: float = 0.0
    kind: str = "box"

    def corners(self) -> np.ndarray:
        """Corner points (4, 2), counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.sx / 2.0, self.sy / 2.0
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.cx, self.cy])


@dataclass(frozen=True)
class Circle:
    """Disc of radius r centred at (cx, cy)."""

    cx: float
    cy: float
    r: float
    kind: str = "circle"


@dataclass(frozen=True)
class Segment:
    """Zero-thickness wall from (x0, y0) to (x1, y1)."""

    x0: float
    y0: float
    x1: float
    y1: float
    kind: str = "segment"


class World:
    """Static obstacles in the map frame."""

    def __init__(self, boxes=(), circles=(), segments=()) -> None:
        self.boxes: tuple[Box, ...] = tuple(boxes)
        self.circles: tuple[Circle, ...] = tuple(circles)
        self.segments: tuple[Segment, ...] = tuple(segments)
        edges = [np.roll(b.corners(), -1, axis=0) for b in self.boxes]
        seg_rows = [np.hstack([b.corners(), e]) for b, e in zip(self.boxes, edges)]
        seg_rows += [np.array([[s.x0, s.y0, s.x1, s.y1]]) for s in self.segments]
        self._seg = np.vstack(seg_rows) if seg_rows else np.zeros((0, 4))
        # each segment's axis-aligned bounding box (xmin, ymin, xmax, ymax): a lower bound of its distance
        self._seg_box = np.column_stack([np.minimum(self._seg[:, 0], self._seg[:, 2]),
                                         np.minimum(self._seg[:, 1], self._seg[:, 3]),
                                         np.maximum(self._seg[:, 0], self._seg[:, 2]),
                                         np.maximum(self._seg[:, 1], self._seg[:, 3])])
        self._circ = np.array([[c.cx, c.cy, c.r] for c in self.circles]).reshape(-1, 3)
        # Box frames for point-in-box tests: centre, rotation and half sizes.
        self._box = np.array([[b.cx, b.cy, math.cos(b.yaw), math.sin(b.yaw), b.sx / 2, b.sy / 2]
                              for b in self.boxes]).reshape(-1, 6)

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_csv(cls, path: str | Path) -> "World":
        """Read `kind,cx,cy,size_x,size_y,yaw` rows (`#` comments); cylinders use size_x as diameter."""
        boxes, circles = [], []
        path = Path(path)
        with path.open(newline="") as f:
            rows = [(n, r) for n, r in enumerate(csv.reader(f), 1)
                    if r and not r[0].lstrip().startswith("#")]
        for lineno, row in rows:
            if row[0].strip() == "kind":
                continue
            if len(row) < 6:
                raise WorldFormatError(f"{path}:{lineno}: expected 6 fields kind,cx,cy,size_x,size_y,yaw, got {row}")
            kind = row[0].strip()
            try:
                cx, cy, sx, sy, yaw = (float(v) for v in row[1:6])
            except ValueError as exc:
                raise WorldFormatError(f"{path}:{lineno}: non-numeric field in {row}") from exc
            if kind in BOX_KINDS:
                boxes.append(Box(cx, cy, sx, sy, yaw, kind))
            elif kind in CIRCLE_KINDS:
                circles.append(Circle(cx, cy, sx / 2.0, kind))
            else:
                raise WorldFormatError(f"{path}:{lineno}: unknown obstacle kind {kind!r}")
        return cls(boxes, circles)

    # ---------------------------------------------------------------- queries
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Axis-aligned bounding box of all obstacles: (xmin, ymin, xmax, ymax)."""
        pts = [self._seg[:, 0:2], self._seg[:, 2:4],
               self._circ[:, :2] - self._circ[:, 2:3], self._circ[:, :2] + self._circ[:, 2:3]]
        allp = np.vstack(pts)
        if len(allp) == 0:
            return (0.0, 0.0, 0.0, 0.0)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def raycast(self, x, y, angles, max_range: float = np.inf) -> np.ndarray:
        """Distance along each ray to the first obstacle (ray-segment and ray-circle intersection); inf if none.

        x, y and angles broadcast against each other, so each ray may start from its own point.
        """
        x, y, angles = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(angles, float))
        shape = angles.shape
        px, py, th = x.ravel(), y.ravel(), angles.ravel()
        out = np.empty(th.size)
        for i in range(0, th.size, _RAY_CHUNK):
            sl = slice(i, i + _RAY_CHUNK)
            out[sl] = self._raycast_flat(px[sl], py[sl], th[sl])
        out[out > max_range] = np.inf
        return out.reshape(shape)

    def _raycast_flat(self, px: np.ndarray, py: np.ndarray, th: np.ndarray) -> np.ndarray:
        """Nearest hit of each ray: segments in passes, nearest first (by the distance from the rays' origins'
        bounding box to each segment's), each pass only for the rays whose hit so far is not nearer than every
        segment left; every t is the same formula on the same numbers as over all segments at once."""
        dx, dy = np.cos(th), np.sin(th)
        best = np.full(th.size, np.inf)
        if len(self._seg):
            order, bound = self._segments_nearest_first(px, py)
            rays = np.arange(th.size)
            start = 0
            for stop in (*_SEG_BLOCKS, len(order)):
                stop = min(stop, len(order))
                if stop <= start:
                    continue
                if start > 0:
                    rays = rays[best[rays] >= _SEG_BOUND_SHARE * bound[start]]
                    if not rays.size:
                        break
                best[rays] = np.minimum(best[rays], self._segment_hits(px[rays], py[rays], dx[rays], dy[rays],
                                                                       self._seg[order[start:stop]]))
                start = stop
        if len(self._circ):
            ddx, ddy = dx[:, None], dy[:, None]
            cx, cy, r = (self._circ[:, k][None, :] for k in range(3))
            ox, oy = cx - px[:, None], cy - py[:, None]
            along = ox * ddx + oy * ddy
            disc = r * r - (ox * ox + oy * oy - along * along)
            root = np.sqrt(np.maximum(disc, 0.0))
            near, far = along - root, along + root
            t = np.where(near >= 0.0, near, far)  # from inside a disc the ray exits through the far side
            hit = (disc >= 0.0) & (t >= 0.0)
            best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
        return best

    def _segments_nearest_first(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment indices by their distance bound from the points' bounding box, and those bounds (sorted)."""
        b = self._seg_box
        gx = np.maximum(np.maximum(b[:, 0] - px.max(), px.min() - b[:, 2]), 0.0)
        gy = np.maximum(np.maximum(b[:, 1] - py.max(), py.min() - b[:, 3]), 0.0)
        bound = np.hypot(gx, gy)
        order = np.argsort(bound, kind="stable")
        return order, bound[order]

    @staticmethod
    def _segment_hits(px: np.ndarray, py: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                      seg: np.ndarray) -> np.ndarray:
        """Nearest ray-segment intersection distance of each ray over the segments (inf if none)."""
        dx, dy = dx[:, None], dy[:, None]
        px, py = px[:, None], py[:, None]
        ax, ay, bx, by = (seg[:, k][None, :] for k in range(4))
        ex, ey = bx - ax, by - ay
        wx, wy = ax - px, ay - py
        denom = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * ey - wy * ex) / denom
            u = (wx * dy - wy * dx) / denom
        hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        return np.where(hit, t, np.inf).min(axis=1)

    def contains(self, x, y) -> np.ndarray:
        """True where the point lies inside (or on) an obstacle."""
        return self.clearance(x, y) <= 0.0

    def clearance(self, x, y) -> np.ndarray:
        """Distance from each point to the nearest obstacle surface; <= 0 inside an obstacle."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        px, py = x.ravel(), y.ravel()
        out = np.empty(px.size)
        for i in range(0, px.size, _RAY_CHUNK):
            sl = slice(i, i + _RAY_CHUNK)
            out[sl] = self._clearance_flat(px[sl], py[sl])
        return out.reshape(x.shape)

    def _clearance_flat(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        px, py = px[:, None], py[:, None]
        d = np.full(px.shape[0], np.inf)
        if len(self._seg):
            ax, ay, bx, by = (self._seg[:, k][None, :] for k in range(4))
            ex, ey = bx - ax, by - ay
            ll = np.maximum(ex * ex + ey * ey, 1e-18)
            u = np.clip(((px - ax) * ex + (py - ay) * ey) / ll, 0.0, 1.0)
            d = np.minimum(d, np.hypot(px - ax - u * ex, py - ay - u * ey).min(axis=1))
        if len(self._box):
            cx, cy, c, s, hx, hy = (self._box[:, k][None, :] for k in range(6))
            lx = (px - cx) * c + (py - cy) * s
            ly = -(px - cx) * s + (py - cy) * c
            inside = ((np.abs(lx) <= hx) & (np.abs(ly) <= hy)).any(axis=1)
            d = np.where(inside, -d, d)
        if len(self._circ):
            cx, cy, r = (self._circ[:, k][None, :] for k in range(3))
            d = np.minimum(d, (np.hypot(px - cx, py - cy) - r).min(axis=1))
        return d

    def disc_collides(self, x, y, radius: float) -> np.ndarray:
        """True where a robot disc of the given radius centred at (x, y) touches an obstacle."""
        return self.clearance(x, y) < radius

    def path_collides(self, x0: float, y0: float, x1: float, y1: float, radius: float,
                      step: float | None = None) -> bool:
        """True if a disc swept along the straight segment (x0, y0) -> (x1, y1) touches an obstacle."""
        length = math.hypot(x1 - x0, y1 - y0)
        step = step or max(radius / 2.0, 0.01)
        n = max(2, int(math.ceil(length / step)) + 1)
        s = np.linspace(0.0, 1.0, n)
        return bool(self.disc_collides(x0 + s * (x1 - x0), y0 + s * (y1 - y0), radius).any())

    def rasterize(self, resolution: float, origin: tuple[float, float] | None = None,
                  shape: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[float, float]]:
        """Occupancy raster (rows = y, cols = x): a cell is occupied if an obstacle reaches into it.

        "Reaches into" is tested as: the obstacle comes within half a cell of the cell centre (the cell's inscribed
        disc), so a 0.1 m wall is never lost between cell centres.

        Returns (bool array, origin) where origin is the map-frame position of the lower-left corner of cell (0, 0).
        Default: the bounds plus one cell of margin.
        """
        if origin is None or shape is None:
            xmin, ymin, xmax, ymax = self.bounds
            origin = (xmin - resolution, ymin - resolution)
            shape = (int(math.ceil((ymax - origin[1]) / resolution)) + 2,
                     int(math.ceil((xmax - origin[0]) / resolution)) + 2)
        rows, cols = shape
        xs = origin[0] + (np.arange(cols) + 0.5) * resolution
        ys = origin[1] + (np.arange(rows) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys)
        occ = self.clearance(gx, gy) <= resolution * 0.5
        return occ, (float(origin[0]), float(origin[1]))


# The thesis maze "maze_bug3" as shipped with the scenarios.
MAZE_CSV = Path(__file__).resolve().parent / "scenarios" / "maze_bug3_obstacles.csv"

# Lead robot route in the thesis maze (maze_bug3), map frame, metres. The thesis square (2,0),(2,2),(0,2),(0,0)
# crosses the wall at x = 0.97 (y -2.02..0.96), so the 2 x 2 m square is lifted 1.3 m to clear the wall end by
# 0.34 m; the lead drives it twice from its start (0, 0), then covers the maze (inner enclosure, left hall, bottom
# corridor, right corridor, top corridor) and returns to the start. Every leg keeps >= 0.28 m clearance to the
# obstacles for a robot centre line (checked by tests/test_world.py with a 0.15 m robot radius).
MAZE_LEAD_START = (0.0, 0.0, 0.0)
MAZE_LEAD_SQUARE = ((0.0, 1.3), (2.0, 1.3), (2.0, 3.3), (0.0, 3.3), (0.0, 1.3))
MAZE_LEAD_COVERAGE = ((2.0, 1.3), (2.0, -1.5), (4.2, -1.5), (4.2, 2.3), (4.0, -1.0), (1.8, -1.0), (1.8, 1.0),
                      (0.5, 1.5), (-1.5, 2.5), (-1.5, -3.5), (2.5, -3.5), (6.2, -3.5), (6.2, 4.2), (3.0, 4.2),
                      (-0.4, 4.5), (-0.4, 0.0), (0.0, 0.0))
MAZE_LEAD_ROUTE = MAZE_LEAD_SQUARE + MAZE_LEAD_SQUARE[1:] + MAZE_LEAD_COVERAGE
