"""A stalled robot's contact as a measurement: which mapped obstacle its footprint touches, and where that puts it.

A robot whose wheels stall while it is told to drive forward (`nav.progress.STALLED`) is pressed against an
obstacle: its footprint, a disc of `robot_radius`, touches the surface on the side it drives to. On a map of
occupied cells that surface is a cell's edge, so the robot's centre is `robot_radius` + half a cell from the centre
of the cell it touches, within a cell. The candidate is the occupied cell nearest the estimated centre in the front
half-plane of the estimated heading (the contact's normal is within 90 degrees of the motion that it blocks),
widened by the heading's uncertainty; `RangeLocalizer.contact` takes the distance to it as the measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assistloc_host.nav.occupancy import OCCUPIED, OccupancyMap


@dataclass(frozen=True)
class Contact:
    """The obstacle point touched (m, map frame), the unit normal from it toward the estimated centre, the centre's
    distance to it (m) and how far that is beyond the standoff it must have (m; negative: closer); rival: the same
    offset of the nearest candidate on the other side (its normal more than 90 degrees from this one's: the far
    shelf of an aisle), None if there is none."""

    point: tuple[float, float]
    normal: tuple[float, float]
    distance: float
    offset: float
    rival: float | None = None


def obstacle_points(occupancy: OccupancyMap, x: float, y: float, reach: float) -> np.ndarray:
    """Centres (n x 2, map frame) of the occupied cells within `reach` (m) of (x, y)."""
    res = occupancy.resolution
    row, col = occupancy.world_to_cell(x, y)
    k = int(math.ceil(reach / res)) + 1
    rows, cols = occupancy.shape
    r0, r1 = max(int(row) - k, 0), min(int(row) + k + 1, rows)
    c0, c1 = max(int(col) - k, 0), min(int(col) + k + 1, cols)
    if r0 >= r1 or c0 >= c1:
        return np.zeros((0, 2))
    rr, cc = np.nonzero(occupancy.data[r0:r1, c0:c1] == OCCUPIED)
    px, py = occupancy.cell_center(rr + r0, cc + c0)
    near = np.hypot(px - x, py - y) <= reach
    return np.column_stack([px[near], py[near]])


def front_contact(points: np.ndarray, x: float, y: float, yaw: float, yaw_sigma: float, standoff: float,
                  reach: float, arc_sigmas: float = 2.0) -> Contact | None:
    """The nearest of `points` within `reach` of (x, y) whose direction from there is within 90 degrees +
    arc_sigmas x yaw_sigma of the heading yaw; None if there is none."""
    if len(points) == 0:
        return None
    d = np.asarray(points, float) - (x, y)
    dist = np.hypot(d[:, 0], d[:, 1])
    half = min(0.5 * math.pi + arc_sigmas * yaw_sigma, math.pi)
    # the angle to the heading within `half`: cos(angle) >= cos(half), with dist > 0
    ok = (dist <= reach) & (dist > 1e-9) & (d[:, 0] * math.cos(yaw) + d[:, 1] * math.sin(yaw)
                                            >= math.cos(half) * dist - 1e-12)
    if not ok.any():
        return None
    i = int(np.flatnonzero(ok)[np.argmin(dist[ok])])
    n = -d[i] / dist[i]
    other = ok & (-(d @ n) < 0.0)  # normals -d/|d| with a negative dot product with n
    rival = float(np.min(dist[other]) - standoff) if other.any() else None
    return Contact((float(points[i][0]), float(points[i][1])), (float(n[0]), float(n[1])), float(dist[i]),
                   float(dist[i] - standoff), rival)
