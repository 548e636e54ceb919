"""Global planner: A* on the inflated costmap, then line-of-sight shortcutting of the cell path."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from .astar import astar
from .costmap import Costmap
from .waypoints import Point


class NoPathError(RuntimeError):
    """No collision-free path exists; the message says which end or why."""


def shortcut(points: Sequence[Point], visible: Callable[[Point, Point], bool]) -> list[Point]:
    """Greedy line-of-sight smoothing: from each kept point jump to the furthest next point still visible."""
    out = [points[0]]
    i = 0
    while i < len(points) - 1:
        j = i + 1
        while j + 1 < len(points) and visible(points[i], points[j + 1]):
            j += 1
        out.append(points[j])
        i = j
    return out


class GlobalPlanner:
    """Plans map-frame paths on a Costmap; a start or goal up to snap_distance inside the inflation is moved out."""

    def __init__(self, costmap: Costmap, snap_distance: float | None = None) -> None:
        self.costmap = costmap
        self.snap_distance = costmap.inflation if snap_distance is None else snap_distance

    def plan(self, start: Sequence[float], goal: Sequence[float]) -> list[Point]:
        """Polyline from start to goal (both included) whose segments touch no blocked cell after the snap."""
        cm = self.costmap
        s_cell = self._free_cell(start, "start")
        g_cell = self._free_cell(goal, "goal")
        cells = astar(cm.blocked, s_cell, g_cell)
        if cells is None:
            raise NoPathError(f"no path from ({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f})")
        rows = np.array([c[0] for c in cells])
        cols = np.array([c[1] for c in cells])
        xs, ys = cm.cell_center(rows, cols)
        points = [(float(start[0]), float(start[1]))] + list(zip(xs.tolist(), ys.tolist()))
        points.append((float(goal[0]), float(goal[1])))
        return shortcut(points, cm.segment_free)

    def _free_cell(self, p: Sequence[float], what: str) -> tuple[int, int]:
        """The cell under p, or the nearest free cell within snap_distance."""
        cm = self.costmap
        row, col = (int(v) for v in cm.world_to_cell(p[0], p[1]))
        rows, cols = cm.shape
        if 0 <= row < rows and 0 <= col < cols and not cm.blocked[row, col]:
            return row, col
        reach = int(math.ceil(self.snap_distance / cm.resolution))
        r0, r1 = max(row - reach, 0), min(row + reach + 1, rows)
        c0, c1 = max(col - reach, 0), min(col + reach + 1, cols)
        if r0 < r1 and c0 < c1:
            rr, cc = np.mgrid[r0:r1, c0:c1]
            xs, ys = cm.cell_center(rr, cc)
            d = np.hypot(xs - p[0], ys - p[1])
            d[cm.blocked[r0:r1, c0:c1] | (d > self.snap_distance)] = np.inf
            k = int(np.argmin(d))
            if math.isfinite(d.flat[k]):
                return int(rr.flat[k]), int(cc.flat[k])
        raise NoPathError(f"{what} ({p[0]:.2f}, {p[1]:.2f}) is inside an obstacle or off the map")
