"""Occupancy grid with map_server semantics (PGM + YAML): trinary cells, origin, resolution, thresholds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assistloc_host.maps.map_server import FREE_THRESH, OCCUPIED_THRESH, MapFormatError, read_map, write_map

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "MapFormatError", "OccupancyMap"]

FREE = 0
OCCUPIED = 100
UNKNOWN = -1


@dataclass(frozen=True)
class OccupancyMap:
    """Cells `data[row, col]` in {FREE, OCCUPIED, UNKNOWN}; row 0 is the bottom (smallest y) of the map.

    origin (x, y) is the map-frame position of the lower-left corner of cell (0, 0); resolution is metres per cell.
    """

    data: np.ndarray
    resolution: float
    origin: tuple[float, float]

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.size == 0:
            raise ValueError(f"occupancy data must be a non-empty 2-D array, got shape {self.data.shape}")
        if not self.resolution > 0:
            raise ValueError(f"resolution must be > 0, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @classmethod
    def from_occupied(cls, occupied: np.ndarray, resolution: float, origin: tuple[float, float]) -> "OccupancyMap":
        """Fully known map from a boolean raster (True = obstacle)."""
        data = np.where(np.asarray(occupied, bool), OCCUPIED, FREE).astype(np.int8)
        return cls(data, float(resolution), (float(origin[0]), float(origin[1])))

    @classmethod
    def from_probability(cls, p: np.ndarray, resolution: float, origin: tuple[float, float],
                         occupied_thresh: float = OCCUPIED_THRESH, free_thresh: float = FREE_THRESH) -> "OccupancyMap":
        """Trinary map from occupancy probabilities (NaN = never observed), thresholds as in map_server."""
        p = np.asarray(p, float)
        data = np.full(p.shape, UNKNOWN, np.int8)
        data[p > occupied_thresh] = OCCUPIED
        data[p < free_thresh] = FREE
        return cls(data, float(resolution), (float(origin[0]), float(origin[1])))

    @classmethod
    def load(cls, yaml_path: str | Path) -> "OccupancyMap":
        """Read a map_server map (YAML + the PGM it names)."""
        m = read_map(yaml_path)
        return cls.from_probability(m.probability, m.resolution, m.origin, m.occupied_thresh, m.free_thresh)

    def save(self, yaml_path: str | Path) -> None:
        """Write YAML + PGM next to it like map_saver: free 254, occupied 0, unknown 205."""
        write_map(yaml_path, self.data == OCCUPIED, self.data == FREE, self.resolution, self.origin)

    def world_to_cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) indices of the cells containing map-frame points (may lie outside the grid)."""
        col = np.floor((np.asarray(x, float) - self.origin[0]) / self.resolution).astype(int)
        row = np.floor((np.asarray(y, float) - self.origin[1]) / self.resolution).astype(int)
        return row, col

    def cell_center(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        """Map-frame centre of cells."""
        x = self.origin[0] + (np.asarray(col, float) + 0.5) * self.resolution
        y = self.origin[1] + (np.asarray(row, float) + 0.5) * self.resolution
        return x, y

    def inside(self, row, col) -> np.ndarray:
        rows, cols = self.data.shape
        row, col = np.asarray(row), np.asarray(col)
        return (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
