"""Compact binary tile snapshots of the range-error map (little-endian, CRC-32 trailer); see docs/fleet.md.

The codec of every cell-GP map (ranging.error_map.CellGPMap: range errors per beacon, the magnetic map's field
components): a tile is one channel's (beacon's) `tile_cells` x `tile_cells` cells at (tx, ty), each cell its
pooled sums exactly as the lead holds them (float64), so a replica's map equals the lead's cell for cell.
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from assistloc_host.errors import UserInputError

from .error_map import CellKey, CellMapConfig, CellSums, RangeTileKey

MAGIC = b"ALR1"
_HEADER = struct.Struct("<4sHHiiQHB")  # magic, cell mm, cells per edge, tx, ty, version, count, beacon length
_CELL = struct.Struct("<HIddddQ")      # local index, n, sum w, sum w e, sum w e^2, t, version
_CRC = struct.Struct("<I")
MAX_CELLS = 0xFFFF                     # the count field's range
MAX_BEACON = 0xFF                      # bytes of the beacon name (UTF-8)
MAX_PAYLOAD = _HEADER.size + MAX_BEACON + MAX_CELLS * _CELL.size + _CRC.size  # checked before anything else
_VERSION_LIMIT = 2**63 - 1             # versions are SQLite INTEGERs


class RangeTileFormatError(UserInputError):
    """A range-error tile payload that is not a valid snapshot (bad magic, length, checksum or contents)."""


@dataclass
class RangeTile:
    key: RangeTileKey
    version: int
    cell: float          # m: cell edge
    tile_cells: int
    cells: dict[CellKey, CellSums]


def encode_range_tile(key: RangeTileKey, cells: dict[CellKey, CellSums], config: CellMapConfig,
                      version: int) -> bytes:
    """Serialise one beacon's tile (46 bytes a cell, 27 bytes of header plus the beacon name, 4 of CRC)."""
    beacon, (tx, ty) = key
    name = beacon.encode()
    if not 0 < len(name) <= MAX_BEACON:
        raise ValueError(f"beacon name {beacon!r} must be 1..{MAX_BEACON} bytes")
    n = config.tile_cells
    parts = [_HEADER.pack(MAGIC, int(round(config.cell * 1000)), n, tx, ty, version, len(cells), len(name)), name]
    for (ix, iy), c in sorted(cells.items()):
        li, lj = ix - tx * n, iy - ty * n
        if not (0 <= li < n and 0 <= lj < n):
            raise ValueError(f"cell {(ix, iy)} is outside tile {key}")
        parts.append(_CELL.pack(li * n + lj, c.n, c.w, c.we, c.we2, c.t, c.version))
    body = b"".join(parts)
    return body + _CRC.pack(zlib.crc32(body))


def decode_range_tile(payload: bytes) -> RangeTile:
    """Parse a tile; raises RangeTileFormatError naming what is wrong."""
    if len(payload) < _HEADER.size + 1 + _CRC.size:
        raise RangeTileFormatError(f"range tile too short: {len(payload)} bytes")
    if len(payload) > MAX_PAYLOAD:
        raise RangeTileFormatError(f"range tile too long: {len(payload)} bytes (at most {MAX_PAYLOAD})")
    body, (crc,) = payload[:-_CRC.size], _CRC.unpack(payload[-_CRC.size:])
    if zlib.crc32(body) != crc:
        raise RangeTileFormatError("range tile checksum mismatch")
    magic, cell_mm, n, tx, ty, version, count, name_len = _HEADER.unpack_from(body)
    if magic != MAGIC:
        raise RangeTileFormatError(f"bad range tile magic {magic!r}")
    start = _HEADER.size + name_len
    if len(body) != start + count * _CELL.size:
        raise RangeTileFormatError(f"range tile length {len(body)} does not match {count} cells")
    if n == 0 or cell_mm == 0 or count == 0 or count > n * n:
        raise RangeTileFormatError(f"bad range tile header ({count} cells, {n} per edge, cell {cell_mm} mm)")
    try:
        beacon = body[_HEADER.size:start].decode()
    except UnicodeDecodeError:
        raise RangeTileFormatError("range tile beacon name is not UTF-8") from None
    if not beacon or any(ch in beacon for ch in "/+#\0"):
        raise RangeTileFormatError(f"bad range tile beacon name {beacon!r}")
    if version > _VERSION_LIMIT:
        raise RangeTileFormatError(f"range tile version {version} out of range")
    cells: dict[CellKey, CellSums] = {}
    for li, cn, w, we, we2, t, cv in _CELL.iter_unpack(body[start:]):
        if li >= n * n:
            raise RangeTileFormatError(f"cell index {li} outside a {n}x{n} tile")
        if not all(math.isfinite(v) for v in (w, we, we2, t)):
            raise RangeTileFormatError(f"cell {li}: non-finite sums or time")
        if w <= 0.0 or we2 < 0.0 or cn == 0:
            raise RangeTileFormatError(f"cell {li}: weight {w}, squared sum {we2}, {cn} samples (need > 0, >= 0, > 0)")
        if cv > version:
            raise RangeTileFormatError(f"cell {li}: version {cv} above the tile's {version}")
        key = (tx * n + li // n, ty * n + li % n)
        if key in cells:
            raise RangeTileFormatError(f"cell index {li} occurs twice")
        cells[key] = CellSums(w, we, we2, cn, t, cv)
    return RangeTile((beacon, (tx, ty)), version, cell_mm / 1000.0, n, cells)
