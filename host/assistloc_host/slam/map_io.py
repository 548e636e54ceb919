"""SLAM grids to and from map_server files (the codec is assistloc_host.maps.map_server)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from assistloc_host.maps.map_server import FREE_THRESH, OCCUPIED_THRESH, MapFormatError, read_map, write_map
from assistloc_host.slam.grid import OccupancyGrid

__all__ = ["MapFormatError", "load_map", "save_map"]


def save_map(grid: OccupancyGrid, yaml_path: str | Path) -> Path:
    """Write <name>.pgm next to yaml_path and the YAML describing it; returns the YAML path."""
    p = grid.probability()
    known = grid.known()
    return write_map(yaml_path, known & (p > OCCUPIED_THRESH), known & (p < FREE_THRESH), grid.resolution,
                     (float(grid.origin[0]), float(grid.origin[1])))


def load_map(yaml_path: str | Path, clamp: float = 3.5) -> OccupancyGrid:
    """Read a map_server map into a grid: occupied cells +clamp log-odds, free -clamp, unknown 0."""
    m = read_map(yaml_path)
    lo = np.zeros(m.probability.shape, np.float32)
    lo[m.occupied()] = clamp
    lo[m.free()] = -clamp
    return OccupancyGrid.from_logodds(lo, m.resolution, m.origin)
