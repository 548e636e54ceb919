"""The occupancy map as one message (docs/fleet.md): map_server fields as JSON, the trinary PGM zlib-compressed,
a CRC-32 trailer. Little-endian: magic "ALOG", u16 format version, u32 header length, header, body, CRC."""
from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from assistloc_host.errors import UserInputError
from assistloc_host.maps.map_server import (FREE_THRESH, OCCUPIED_THRESH, MapFormatError, encode_pgm, parse_pgm,
                                            pixel_probability)

from .occupancy import FREE, OCCUPIED, OccupancyMap

MAGIC = b"ALOG"
FORMAT_VERSION = 1
_HEAD = struct.Struct("<4sHI")   # magic, format version, header length
_CRC = struct.Struct("<I")
MAX_PAYLOAD = 4 * 2**20          # bytes: checked before anything is parsed
# 100 m x 100 m at 5 cm. The client builds a costmap and an A* over the whole grid; a header beyond this is damage
# (or a map no robot of this fleet could plan on), not a building.
MAX_CELLS = 4_000_000
_MAX_VERSION = 2**63 - 1         # versions are SQLite INTEGERs
_KEYS = ("map_version", "frame", "resolution", "origin", "occupied_thresh", "free_thresh", "negate", "mode",
         "width", "height")


class OccupancyFormatError(UserInputError):
    """A map message that is not a valid occupancy map (size, checksum, format version, header or image)."""


@dataclass(frozen=True)
class OccupancyMessage:
    version: int
    map: OccupancyMap
    occupied_thresh: float = OCCUPIED_THRESH
    free_thresh: float = FREE_THRESH


def encode_occupancy(omap: OccupancyMap, version: int, frame: str = "map") -> bytes:
    """One retained message of the map at this version (trinary: map_saver's pixels and thresholds)."""
    if not 0 < version <= _MAX_VERSION:
        raise ValueError(f"map version must be in 1..{_MAX_VERSION}, got {version}")
    rows, cols = omap.shape
    header = {"map_version": int(version), "frame": frame, "resolution": float(omap.resolution),
              "origin": [float(omap.origin[0]), float(omap.origin[1]), 0.0], "occupied_thresh": OCCUPIED_THRESH,
              "free_thresh": FREE_THRESH, "negate": 0, "mode": "trinary", "width": int(cols), "height": int(rows)}
    head = json.dumps(header, separators=(",", ":")).encode()
    body = zlib.compress(encode_pgm(omap.data == OCCUPIED, omap.data == FREE), 6)
    out = _HEAD.pack(MAGIC, FORMAT_VERSION, len(head)) + head + body
    return out + _CRC.pack(zlib.crc32(out))


def decode_occupancy(payload: bytes) -> OccupancyMessage:
    """The message's map; OccupancyFormatError naming what is wrong for anything else."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise OccupancyFormatError(f"map message must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD:
        raise OccupancyFormatError(f"map message of {len(payload)} bytes is more than the {MAX_PAYLOAD} allowed")
    if len(payload) < _HEAD.size + _CRC.size:
        raise OccupancyFormatError(f"map message of {len(payload)} bytes is shorter than its fixed fields")
    magic, fmt, head_len = _HEAD.unpack_from(payload)
    if magic != MAGIC:
        raise OccupancyFormatError(f"not an occupancy map message (magic {magic!r}, expected {MAGIC!r})")
    if fmt != FORMAT_VERSION:
        raise OccupancyFormatError(f"map message format version {fmt}, this reader takes {FORMAT_VERSION}")
    (crc,) = _CRC.unpack_from(payload, len(payload) - _CRC.size)
    if zlib.crc32(payload[:-_CRC.size]) != crc:
        raise OccupancyFormatError("map message checksum mismatch (corrupted in transit or truncated)")
    body_at = _HEAD.size + head_len
    if body_at > len(payload) - _CRC.size:
        raise OccupancyFormatError(f"map message header of {head_len} bytes runs past the message end")
    h = _header(payload[_HEAD.size:body_at])
    rows, cols = h["height"], h["width"]
    pgm = _inflate(payload[body_at:-_CRC.size], len(b"P5\n%d %d\n255\n" % (cols, rows)) + rows * cols)
    try:
        pixels, maxval = parse_pgm(pgm, f"map message v{h['map_version']}")
    except MapFormatError as exc:
        raise OccupancyFormatError(str(exc)) from None
    if pixels.shape != (rows, cols):
        raise OccupancyFormatError(f"map message image is {pixels.shape[1]}x{pixels.shape[0]}, its header says "
                                   f"{cols}x{rows}")
    p = pixel_probability(pixels, maxval, bool(h["negate"]))
    omap = OccupancyMap.from_probability(p, h["resolution"], tuple(h["origin"][:2]), h["occupied_thresh"],
                                         h["free_thresh"])
    return OccupancyMessage(h["map_version"], omap, h["occupied_thresh"], h["free_thresh"])


def _header(raw: bytes) -> dict:
    try:
        h = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise OccupancyFormatError(f"map message header is not JSON ({exc})") from None
    if not isinstance(h, dict):
        raise OccupancyFormatError("map message header must be a JSON object")
    missing = [k for k in _KEYS if k not in h]
    if missing:
        raise OccupancyFormatError(f"map message header lacks {missing}")
    for key in ("map_version", "width", "height", "negate"):
        if isinstance(h[key], bool) or not isinstance(h[key], int):
            raise OccupancyFormatError(f"map message {key} must be an integer, got {h[key]!r}")
    numbers = [h["resolution"], h["occupied_thresh"], h["free_thresh"]]
    origin = h["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise OccupancyFormatError(f"map message origin must be [x, y, yaw], got {origin!r}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
               for v in numbers + origin):
        raise OccupancyFormatError("map message resolution, origin and thresholds must be finite numbers")
    if not 0 < h["map_version"] <= _MAX_VERSION:
        raise OccupancyFormatError(f"map version {h['map_version']} is outside 1..{_MAX_VERSION}")
    if not h["resolution"] > 0:
        raise OccupancyFormatError(f"map resolution must be > 0 m, got {h['resolution']}")
    if abs(origin[2]) > 1e-9:
        raise OccupancyFormatError(f"rotated maps (origin yaw {origin[2]}) are not supported")
    if not 0.0 <= h["free_thresh"] < h["occupied_thresh"] <= 1.0:
        raise OccupancyFormatError(f"thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, got "
                                   f"{h['free_thresh']}, {h['occupied_thresh']}")
    if h["negate"] not in (0, 1) or h["mode"] != "trinary" or h["frame"] != "map":
        raise OccupancyFormatError(f"map message must be a trinary map of the map frame with negate 0 or 1, got "
                                   f"mode {h['mode']!r}, frame {h['frame']!r}, negate {h['negate']!r}")
    if h["width"] <= 0 or h["height"] <= 0 or h["width"] * h["height"] > MAX_CELLS:
        raise OccupancyFormatError(f"map of {h['width']}x{h['height']} cells: a map must have 1..{MAX_CELLS} cells")
    h["resolution"] = float(h["resolution"])
    h["origin"] = [float(v) for v in origin]
    return h


def _inflate(body: bytes, size: int) -> bytes:
    """The zlib body, never inflated beyond the size its header announces (a small message must not fill memory)."""
    d = zlib.decompressobj()
    try:
        out = d.decompress(body, size + 1)
    except zlib.error as exc:
        raise OccupancyFormatError(f"map message image is not zlib data ({exc})") from None
    if len(out) > size or d.unconsumed_tail:
        raise OccupancyFormatError(f"map message image inflates beyond the {size} bytes its header announces")
    if not d.eof:
        raise OccupancyFormatError("map message image is truncated")
    return out


def same_grid(a: OccupancyMap, b: OccupancyMap) -> bool:
    """Whether two maps cover the same cells (resolution, origin, shape)."""
    return (a.shape == b.shape and math.isclose(a.resolution, b.resolution)
            and np.allclose(a.origin, b.origin, atol=1e-9))
