"""Compact binary tile snapshots of the range-error map (little-endian, CRC-32 trailer); see docs/fleet.md.

The codec of every cell-GP map (ranging.error_map.CellGPMap: range errors per beacon, the magnetic map's field
components): a tile is one channel's (beacon's) `tile_cells` x `tile_cells` cells at (tx, ty), each cell its
pooled sums exactly as the lead holds them (float64), so a replica's map equals the lead's cell for cell. A tile
whose cells carry the reference covariance's sums (`CellSums.wrxx` ..) is "ALR2", each cell 24 bytes longer; one
without (the magnetic map's, a lead from before) stays "ALR1", which decodes with those sums 0.
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from assistloc_host.errors import UserInputError

from .error_map import CellKey, CellMapConfig, CellSums, RangeTileKey

MAGIC = b"ALR1"                        # cells without the reference covariance
MAGIC_REFERENCE = b"ALR2"              # cells with it
_HEADER = struct.Struct("<4sHHiiQHB")  # magic, cell mm, cells per edge, tx, ty, version, count, beacon length
_CELL = struct.Struct("<HIddddQ")      # local index, n, sum w, sum w e, sum w e^2, t, version
_CELL_REFERENCE = struct.Struct("<HIddddQddd")  # the same, then sum w r_xx, sum w r_xy, sum w r_yy
_CELLS = {MAGIC: _CELL, MAGIC_REFERENCE: _CELL_REFERENCE}
_CRC = struct.Struct("<I")
MAX_CELLS = 0xFFFF                     # the count field's range
MAX_BEACON = 0xFF                      # bytes of the beacon name (UTF-8)
MAX_PAYLOAD = _HEADER.size + MAX_BEACON + MAX_CELLS * _CELL_REFERENCE.size + _CRC.size  # checked before anything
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
    """Serialise one beacon's tile (46 bytes a cell, 70 with the reference covariance, 27 bytes of header plus the
    beacon name, 4 of CRC)."""
    beacon, (tx, ty) = key
    name = beacon.encode()
    if not 0 < len(name) <= MAX_BEACON:
        raise ValueError(f"beacon name {beacon!r} must be 1..{MAX_BEACON} bytes")
    n = config.tile_cells
    reference = any(c.has_reference for c in cells.values())
    magic = MAGIC_REFERENCE if reference else MAGIC
    parts = [_HEADER.pack(magic, int(round(config.cell * 1000)), n, tx, ty, version, len(cells), len(name)), name]
    for (ix, iy), c in sorted(cells.items()):
        li, lj = ix - tx * n, iy - ty * n
        if not (0 <= li < n and 0 <= lj < n):
            raise ValueError(f"cell {(ix, iy)} is outside tile {key}")
        sums = (li * n + lj, c.n, c.w, c.we, c.we2, c.t, c.version)
        parts.append(_CELL_REFERENCE.pack(*sums, c.wrxx, c.wrxy, c.wryy) if reference else _CELL.pack(*sums))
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
    layout = _CELLS.get(magic)
    if layout is None:
        raise RangeTileFormatError(f"bad range tile magic {magic!r}")
    start = _HEADER.size + name_len
    if len(body) != start + count * layout.size:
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
    for li, cn, w, we, we2, t, cv, *reference in layout.iter_unpack(body[start:]):
        if li >= n * n:
            raise RangeTileFormatError(f"cell index {li} outside a {n}x{n} tile")
        if not all(math.isfinite(v) for v in (w, we, we2, t, *reference)):
            raise RangeTileFormatError(f"cell {li}: non-finite sums or time")
        if reference and (reference[0] < 0.0 or reference[2] < 0.0
                          or reference[1] ** 2 > reference[0] * reference[2] * (1.0 + 1e-9)):
            raise RangeTileFormatError(f"cell {li}: reference covariance sums {reference} not a covariance's")
        if w <= 0.0 or we2 < 0.0 or cn == 0:
            raise RangeTileFormatError(f"cell {li}: weight {w}, squared sum {we2}, {cn} samples (need > 0, >= 0, > 0)")
        if cv > version:
            raise RangeTileFormatError(f"cell {li}: version {cv} above the tile's {version}")
        key = (tx * n + li // n, ty * n + li % n)
        if key in cells:
            raise RangeTileFormatError(f"cell index {li} occurs twice")
        cells[key] = CellSums(w, we, we2, cn, t, cv, *reference)
    return RangeTile((beacon, (tx, ty)), version, cell_mm / 1000.0, n, cells)
