"""Maps in the ROS map_server format: an 8-bit PGM image plus a YAML file (resolution, origin, thresholds).

Written trinary: occupied 0 (black), free 254, unknown 205, top image row = largest y. Read: any map_server map
with negate 0/1 (mode trinary or scale; the pixel's occupancy probability is compared with the thresholds).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from assistloc_host.slam.grid import OccupancyGrid

OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


class MapFormatError(ValueError):
    """A map file that is not a readable map_server map."""


def save_map(grid: OccupancyGrid, yaml_path: str | Path, image_name: str | None = None) -> Path:
    """Write <name>.pgm next to yaml_path and the YAML describing it; returns the YAML path."""
    yaml_path = Path(yaml_path)
    image_name = image_name or yaml_path.with_suffix(".pgm").name
    p = grid.probability()
    known = grid.known()
    img = np.full(p.shape, 205, np.uint8)
    img[known & (p > OCCUPIED_THRESH)] = 0
    img[known & (p < FREE_THRESH)] = 254
    img = img[::-1]  # image rows run top (max y) to bottom
    rows, cols = img.shape
    (yaml_path.parent / image_name).write_bytes(b"P5\n%d %d\n255\n" % (cols, rows) + img.tobytes())
    ox, oy = float(grid.origin[0]), float(grid.origin[1])
    yaml_path.write_text(
        f"image: {image_name}\nmode: trinary\nresolution: {grid.resolution:.6g}\n"
        f"origin: [{ox:.6f}, {oy:.6f}, 0.0]\nnegate: 0\noccupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n")
    return yaml_path


def _parse_yaml(text: str, where: Path) -> dict[str, str]:
    out = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise MapFormatError(f"{where}:{n}: expected 'key: value', got {line!r}")
        k, v = line.split(":", 1)
        out[k.strip()] = v.strip().strip("'\"")
    return out


def _read_pgm(path: Path) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read map image ({exc.strerror})") from exc
    # Header: magic, width, height, maxval, with '#' comments allowed between tokens.
    tokens, pos = [], 0
    tok = re.compile(rb"\s*(?:#[^\n]*\n\s*)*(\S+)")
    for _ in range(4):
        m = tok.match(data, pos)
        if not m:
            raise MapFormatError(f"{path}: truncated PGM header")
        tokens.append(m.group(1))
        pos = m.end()
    if tokens[0] != b"P5":
        raise MapFormatError(f"{path}: not a binary PGM (magic {tokens[0]!r}, want P5)")
    try:
        cols, rows, maxval = (int(t) for t in tokens[1:])
    except ValueError as exc:
        raise MapFormatError(f"{path}: bad PGM header {tokens}") from exc
    if maxval > 255:
        raise MapFormatError(f"{path}: 16-bit PGM not supported (maxval {maxval})")
    pix = data[pos + 1:pos + 1 + rows * cols]
    if len(pix) != rows * cols:
        raise MapFormatError(f"{path}: PGM has {len(pix)} pixel bytes, header says {rows}x{cols}")
    return np.frombuffer(pix, np.uint8).reshape(rows, cols).astype(float) / maxval


def load_map(yaml_path: str | Path, clamp: float = 3.5) -> OccupancyGrid:
    """Read a map_server map into a grid: occupied cells +clamp log-odds, free -clamp, unknown 0."""
    yaml_path = Path(yaml_path)
    try:
        meta = _parse_yaml(yaml_path.read_text(), yaml_path)
    except OSError as exc:
        raise MapFormatError(f"{yaml_path}: cannot read ({exc.strerror})") from exc
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapFormatError(f"{yaml_path}: missing '{key}'")
    try:
        res = float(meta["resolution"])
        origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
        negate = int(meta.get("negate", "0"))
        occ_t = float(meta.get("occupied_thresh", OCCUPIED_THRESH))
        free_t = float(meta.get("free_thresh", FREE_THRESH))
    except ValueError as exc:
        raise MapFormatError(f"{yaml_path}: bad number ({exc})") from exc
    if len(origin) != 3 or not res > 0:
        raise MapFormatError(f"{yaml_path}: origin must be [x, y, yaw] and resolution > 0")
    if abs(origin[2]) > 1e-9:
        raise MapFormatError(f"{yaml_path}: rotated map origins (yaw {origin[2]}) are not supported")
    image = Path(meta["image"])
    img = _read_pgm(image if image.is_absolute() else yaml_path.parent / image)[::-1]
    p = img if negate else 1.0 - img
    lo = np.zeros(p.shape, np.float32)
    lo[p > occ_t] = clamp
    lo[p < free_t] = -clamp
    return OccupancyGrid.from_logodds(lo, res, origin[:2])

