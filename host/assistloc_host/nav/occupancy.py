"""Occupancy grid with map_server semantics (PGM + YAML): trinary cells, origin, resolution, thresholds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

FREE = 0
OCCUPIED = 100
UNKNOWN = -1


class MapFormatError(ValueError):
    """A map YAML or PGM file that cannot be understood."""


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
                         occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> "OccupancyMap":
        """Trinary map from occupancy probabilities (NaN = never observed), thresholds as in map_server."""
        p = np.asarray(p, float)
        data = np.full(p.shape, UNKNOWN, np.int8)
        data[p > occupied_thresh] = OCCUPIED
        data[p < free_thresh] = FREE
        return cls(data, float(resolution), (float(origin[0]), float(origin[1])))

    @classmethod
    def load(cls, yaml_path: str | Path) -> "OccupancyMap":
        """Read a map_server YAML file and the PGM image it names (origin yaw must be 0)."""
        yaml_path = Path(yaml_path)
        try:
            meta = yaml.safe_load(yaml_path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise MapFormatError(f"{yaml_path}: cannot read map YAML: {exc}") from exc
        if not isinstance(meta, dict):
            raise MapFormatError(f"{yaml_path}: expected a mapping of map_server keys")
        missing = [k for k in ("image", "resolution", "origin") if k not in meta]
        if missing:
            raise MapFormatError(f"{yaml_path}: missing keys {missing}")
        origin = meta["origin"]
        if not (isinstance(origin, list) and len(origin) == 3):
            raise MapFormatError(f"{yaml_path}: origin must be [x, y, yaw], got {origin!r}")
        if abs(float(origin[2])) > 1e-9:
            raise MapFormatError(f"{yaml_path}: rotated maps (origin yaw {origin[2]}) are not supported")
        mode = meta.get("mode", "trinary")
        if mode != "trinary":
            raise MapFormatError(f"{yaml_path}: only mode trinary is supported, got {mode!r}")
        pixels, maxval = read_pgm(yaml_path.parent / meta["image"])
        p = (maxval - pixels.astype(float)) / maxval
        if int(meta.get("negate", 0)):
            p = 1.0 - p
        return cls.from_probability(p[::-1], float(meta["resolution"]), (float(origin[0]), float(origin[1])),
                                    float(meta.get("occupied_thresh", 0.65)), float(meta.get("free_thresh", 0.196)))

    def save(self, yaml_path: str | Path) -> None:
        """Write YAML + PGM next to it like map_saver: free 254, occupied 0, unknown 205."""
        yaml_path = Path(yaml_path)
        image = yaml_path.with_suffix(".pgm")
        pixels = np.full(self.data.shape, 205, np.uint8)
        pixels[self.data == FREE] = 254
        pixels[self.data == OCCUPIED] = 0
        rows, cols = pixels.shape
        image.write_bytes(b"P5\n%d %d\n255\n" % (cols, rows) + pixels[::-1].tobytes())
        meta = {"image": image.name, "mode": "trinary", "resolution": self.resolution,
                "origin": [self.origin[0], self.origin[1], 0.0], "negate": 0,
                "occupied_thresh": 0.65, "free_thresh": 0.196}
        yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))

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


def read_pgm(path: str | Path) -> tuple[np.ndarray, int]:
    """Pixels (top row first) and maxval of a binary (P5) or ASCII (P2) PGM image."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read PGM: {exc}") from exc
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos:pos + 1].isspace():
            pos += 1
        if raw[pos:pos + 1] == b"#":
            pos = raw.find(b"\n", pos) + 1 or len(raw)
            continue
        end = pos
        while end < len(raw) and not raw[end:end + 1].isspace():
            end += 1
        if end == pos:
            raise MapFormatError(f"{path}: truncated PGM header")
        tokens.append(raw[pos:end])
        pos = end
    magic = tokens[0]
    try:
        cols, rows, maxval = (int(v) for v in tokens[1:4])
    except ValueError as exc:
        raise MapFormatError(f"{path}: bad PGM header {tokens!r}") from exc
    if magic not in (b"P5", b"P2") or not 0 < maxval < 65536 or cols <= 0 or rows <= 0:
        raise MapFormatError(f"{path}: not a PGM image (header {tokens!r})")
    if magic == b"P2":
        values = np.array(raw[pos:].split(), dtype=np.int64)
    else:
        dtype = np.uint8 if maxval < 256 else np.dtype(">u2")
        values = np.frombuffer(raw, dtype=dtype, offset=pos + 1)
    if values.size < rows * cols:
        raise MapFormatError(f"{path}: PGM has {values.size} pixels, header says {rows}x{cols}")
    return values[:rows * cols].reshape(rows, cols).astype(np.int64), maxval
