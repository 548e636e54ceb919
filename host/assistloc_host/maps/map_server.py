"""The ROS map_server format: a PGM image (P5 or P2) plus a YAML file (image, resolution, origin, negate,
thresholds). One reader and one writer for the whole project.

Arrays here have row 0 at the bottom (smallest y), as the map frame; the image's top row is the largest y.
Written trinary like map_saver: occupied 0 (black), free 254, unknown 205.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from assistloc_host.errors import UserInputError

OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
OCCUPIED_PIXEL, FREE_PIXEL, UNKNOWN_PIXEL = 0, 254, 205


MAX_CELLS = 100_000_000  # 10 km x 10 km at 1 cm; a header beyond it is damage, not a map

class MapFormatError(UserInputError):
    """A map YAML or PGM file that cannot be understood; the message names the file."""


@dataclass(frozen=True)
class MapFile:
    """What a map file says: occupancy probability per cell (row 0 = bottom), resolution, origin, thresholds."""

    probability: np.ndarray
    resolution: float
    origin: tuple[float, float]
    occupied_thresh: float = OCCUPIED_THRESH
    free_thresh: float = FREE_THRESH

    def occupied(self) -> np.ndarray:
        return self.probability > self.occupied_thresh

    def free(self) -> np.ndarray:
        return self.probability < self.free_thresh


def write_map(yaml_path: str | Path, occupied: np.ndarray, free: np.ndarray, resolution: float,
              origin: tuple[float, float]) -> Path:
    """Write <yaml>.pgm and the YAML naming it from boolean occupied/free rasters (neither = unknown)."""
    yaml_path = Path(yaml_path)
    image = yaml_path.with_suffix(".pgm")
    image.write_bytes(encode_pgm(occupied, free))
    meta = {"image": image.name, "mode": "trinary", "resolution": float(resolution),
            "origin": [float(origin[0]), float(origin[1]), 0.0], "negate": 0,
            "occupied_thresh": OCCUPIED_THRESH, "free_thresh": FREE_THRESH}
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return yaml_path


def encode_pgm(occupied: np.ndarray, free: np.ndarray) -> bytes:
    """A trinary P5 image (top row = largest y) of boolean occupied/free rasters (row 0 = bottom)."""
    pixels = np.full(np.shape(occupied), UNKNOWN_PIXEL, np.uint8)
    pixels[np.asarray(free, bool)] = FREE_PIXEL
    pixels[np.asarray(occupied, bool)] = OCCUPIED_PIXEL
    rows, cols = pixels.shape
    return b"P5\n%d %d\n255\n" % (cols, rows) + pixels[::-1].tobytes()


def pixel_probability(pixels: np.ndarray, maxval: int, negate: bool = False) -> np.ndarray:
    """map_server's occupancy probability per cell, row 0 = bottom, of PGM pixels (top row first)."""
    p = (maxval - pixels.astype(float)) / maxval
    return (1.0 - p if negate else p)[::-1]


def read_map(yaml_path: str | Path) -> MapFile:
    """Read a map_server YAML and the PGM it names (trinary or scale mode; origin yaw must be 0)."""
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise MapFormatError(f"{yaml_path}: cannot read map YAML ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"{yaml_path}: not a YAML text file (byte {exc.start} is not UTF-8)") from None
    except yaml.YAMLError as exc:
        raise MapFormatError(f"{yaml_path}: cannot read map YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(meta, dict):
        raise MapFormatError(f"{yaml_path}: expected a mapping of map_server keys")
    missing = [k for k in ("image", "resolution", "origin") if k not in meta]
    if missing:
        raise MapFormatError(f"{yaml_path}: missing keys {missing}")
    origin = meta["origin"]
    if not isinstance(meta["image"], str) or not meta["image"]:
        raise MapFormatError(f"{yaml_path}: image must be a file name, got {meta['image']!r}")
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapFormatError(f"{yaml_path}: origin must be [x, y, yaw], got {origin!r}")
    numbers = {"resolution": meta["resolution"], "origin": origin,
               "occupied_thresh": meta.get("occupied_thresh", OCCUPIED_THRESH),
               "free_thresh": meta.get("free_thresh", FREE_THRESH), "negate": meta.get("negate", 0)}
    for key, value in numbers.items():
        for v in value if key == "origin" else [value]:
            if isinstance(v, bool) and key != "negate" or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise MapFormatError(f"{yaml_path}: {key} must be a finite number, got {value!r}")
    resolution = float(meta["resolution"])
    origin = [float(v) for v in origin]
    negate = int(numbers["negate"])
    occ_t, free_t = float(numbers["occupied_thresh"]), float(numbers["free_thresh"])
    if not resolution > 0:
        raise MapFormatError(f"{yaml_path}: resolution must be > 0 m, got {resolution}")
    if negate not in (0, 1):
        raise MapFormatError(f"{yaml_path}: negate must be 0 or 1, got {negate}")
    if not 0.0 <= free_t < occ_t <= 1.0:
        raise MapFormatError(f"{yaml_path}: thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, "
                             f"got {free_t}, {occ_t}")
    if abs(origin[2]) > 1e-9:
        raise MapFormatError(f"{yaml_path}: rotated maps (origin yaw {origin[2]}) are not supported")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale"):
        raise MapFormatError(f"{yaml_path}: mode {mode!r} is not supported (trinary or scale)")
    image = Path(str(meta["image"]))
    pixels, maxval = read_pgm(image if image.is_absolute() else yaml_path.parent / image)
    return MapFile(pixel_probability(pixels, maxval, bool(negate)), resolution, (origin[0], origin[1]), occ_t, free_t)


def read_pgm(path: str | Path) -> tuple[np.ndarray, int]:
    """Pixels (top row first) and maxval of a binary (P5) or ASCII (P2) PGM image."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read map image ({exc.strerror})") from exc
    return parse_pgm(raw, str(path))


def parse_pgm(raw: bytes, path: str = "<pgm>") -> tuple[np.ndarray, int]:
    """read_pgm on bytes already read; path only names them in errors."""
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:  # magic, width, height, maxval; '#' comments allowed between them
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
    except ValueError:
        raise MapFormatError(f"{path}: bad PGM header {tokens!r}") from None
    if magic not in (b"P5", b"P2") or not 0 < maxval < 65536 or cols <= 0 or rows <= 0:
        raise MapFormatError(f"{path}: not a PGM image (header {tokens!r})")
    if rows * cols > MAX_CELLS:
        raise MapFormatError(f"{path}: {cols}x{rows} pixels is more than the {MAX_CELLS} a map may have")
    if magic == b"P2":
        try:
            values = np.array([int(v) for v in raw[pos:].split()[:rows * cols]], dtype=np.int64)
        except (ValueError, OverflowError):
            raise MapFormatError(f"{path}: ASCII PGM pixels must be integers") from None
    else:
        dtype = np.dtype(np.uint8) if maxval < 256 else np.dtype(">u2")
        data = raw[pos + 1:pos + 1 + rows * cols * dtype.itemsize]   # one whitespace byte ends the header
        values = np.frombuffer(data[:len(data) - len(data) % dtype.itemsize], dtype=dtype)
    if values.size < rows * cols:
        raise MapFormatError(f"{path}: PGM has {values.size} pixels, header says {rows}x{cols}")
    values = values[:rows * cols].astype(np.int64)
    if values.size and (values.max() > maxval or values.min() < 0):
        raise MapFormatError(f"{path}: pixel value {int(values.max())} above the header's maxval {maxval}")
    return values.reshape(rows, cols), maxval
