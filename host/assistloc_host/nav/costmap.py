"""Costmap: the cells a robot centre must not enter, i.e. obstacles grown by the robot radius."""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
from scipy.ndimage import distance_transform_edt

from .occupancy import OCCUPIED, UNKNOWN, OccupancyMap


class Costmap:
    """Boolean `blocked[row, col]`: some obstacle cell lies closer than robot_radius + padding + half a cell.

    The half cell accounts for an obstacle reaching anywhere into its cell. Unknown cells are obstacles when
    unknown_is_obstacle is set (safe for a lead exploring), free otherwise. Cells outside the grid are blocked.
    """

    def __init__(self, occupancy: OccupancyMap, robot_radius: float, padding: float = 0.0,
                 unknown_is_obstacle: bool = False) -> None:
        if not robot_radius >= 0 or not padding >= 0:
            raise ValueError(f"robot_radius and padding must be >= 0, got {robot_radius}, {padding}")
        self.occupancy = occupancy
        self.resolution = occupancy.resolution
        self.origin = occupancy.origin
        self.inflation = robot_radius + padding + 0.5 * occupancy.resolution
        obstacle = occupancy.data == OCCUPIED
        if unknown_is_obstacle:
            obstacle |= occupancy.data == UNKNOWN
        self.obstacle = obstacle
        distance = distance_transform_edt(~obstacle) * self.resolution if obstacle.any() else \
            np.full(obstacle.shape, np.inf)
        self.blocked = distance < self.inflation - 1e-9
        reach = int(math.ceil(self.inflation / self.resolution))
        dr, dc = np.mgrid[-reach:reach + 1, -reach:reach + 1]
        inside = np.hypot(dr, dc) * self.resolution < self.inflation - 1e-9
        self._disk = (dr[inside], dc[inside])

    @property
    def shape(self) -> tuple[int, int]:
        return self.blocked.shape

    def world_to_cell(self, x, y):
        return self.occupancy.world_to_cell(x, y)

    def cell_center(self, row, col):
        return self.occupancy.cell_center(row, col)

    def is_blocked(self, x, y) -> np.ndarray:
        """True for map-frame points a robot centre must not occupy (outside the grid counts as blocked)."""
        row, col = self.world_to_cell(x, y)
        inside = self.occupancy.inside(row, col)
        out = np.ones(np.shape(row), bool)
        out[inside] = self.blocked[row[inside], col[inside]]
        return out

    def add_obstacles(self, x, y) -> int:
        """Mark map-frame points (e.g. lidar hits) as obstacles and inflate them; returns the number of new cells."""
        row, col = self.world_to_cell(np.ravel(x), np.ravel(y))
        keep = self.occupancy.inside(row, col)
        row, col = row[keep], col[keep]
        new = ~self.obstacle[row, col]
        row, col = row[new], col[new]
        if row.size == 0:
            return 0
        self.obstacle[row, col] = True
        rr = (row[:, None] + self._disk[0][None, :]).ravel()
        cc = (col[:, None] + self._disk[1][None, :]).ravel()
        ok = self.occupancy.inside(rr, cc)
        self.blocked[rr[ok], cc[ok]] = True
        return int(np.unique(row * self.shape[1] + col).size)

    def grown(self, extra: float) -> "Costmap":
        """A planning copy whose obstacles (the lidar marks included) are inflated extra metres more; the
        original is not changed. One Euclidean distance transform of the grid."""
        if not extra >= 0:
            raise ValueError(f"extra inflation must be >= 0, got {extra}")
        out = copy.copy(self)
        out.inflation = self.inflation + extra
        distance = distance_transform_edt(~self.obstacle) * self.resolution if self.obstacle.any() else \
            np.full(self.obstacle.shape, np.inf)
        out.blocked = (distance < out.inflation - 1e-9) | self.blocked
        return out

    def segment_free(self, a: Sequence[float], b: Sequence[float]) -> bool:
        """True if no cell touched by the straight segment a -> b is blocked."""
        rows, cols = self.shape
        for r, c in cells_on_segment(a, b, self.origin, self.resolution):
            if not (0 <= r < rows and 0 <= c < cols) or self.blocked[r, c]:
                return False
        return True

    def path_free(self, path: Sequence[Sequence[float]]) -> bool:
        """True if every segment of the polyline is free."""
        return all(self.segment_free(path[i], path[i + 1]) for i in range(len(path) - 1))


def cells_on_segment(a: Sequence[float], b: Sequence[float], origin: tuple[float, float],
                     resolution: float) -> list[tuple[int, int]]:
    """Every grid cell the segment a -> b passes through (Amanatides-Woo traversal; both cells at exact corners)."""
    gx0, gy0 = (a[0] - origin[0]) / resolution, (a[1] - origin[1]) / resolution
    gx1, gy1 = (b[0] - origin[0]) / resolution, (b[1] - origin[1]) / resolution
    c, r = math.floor(gx0), math.floor(gy0)
    c1, r1 = math.floor(gx1), math.floor(gy1)
    dx, dy = gx1 - gx0, gy1 - gy0
    step_c = 1 if dx > 0 else -1
    step_r = 1 if dy > 0 else -1
    t_dx = abs(1.0 / dx) if dx else math.inf
    t_dy = abs(1.0 / dy) if dy else math.inf
    t_x = ((c + 1 - gx0) if dx > 0 else (gx0 - c)) * t_dx if dx else math.inf
    t_y = ((r + 1 - gy0) if dy > 0 else (gy0 - r)) * t_dy if dy else math.inf
    cells = [(r, c)]
    for _ in range(abs(c1 - c) + abs(r1 - r) + 1):
        if (r, c) == (r1, c1) or min(t_x, t_y) > 1.0:
            break
        if abs(t_x - t_y) < 1e-12:
            cells.append((r, c + step_c))
            cells.append((r + step_r, c))
            c += step_c
            r += step_r
            t_x += t_dx
            t_y += t_dy
        elif t_x < t_y:
            c += step_c
            t_x += t_dx
        else:
            r += step_r
            t_y += t_dy
        cells.append((r, c))
    return cells
