"""JSON schemas of the recorded and live messages (Foxglove well-known names where one fits) and builders for them.

Foxglove picks its panels by schema name: foxglove.PoseInFrame, foxglove.PosesInFrame, foxglove.LaserScan,
foxglove.SceneUpdate, foxglove.Grid and foxglove.FrameTransforms show in the 3D panel, foxglove.Log in the Log
panel; the assistloc.* schemas show in the raw-message and plot panels. The MCAP recorder and the live server
(assistloc_host.live) both take their schemas from here. The foxglove.* field names and enum numbers follow
Foxglove's published message schemas (JSON encoding: bytes as base64, enums as integers).
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence

import numpy as np

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"]}
_VECTOR3 = {"type": "object", "title": "foxglove.Vector3", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]}
_QUATERNION = {"type": "object", "title": "foxglove.Quaternion", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
    "required": ["x", "y", "z", "w"]}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
         "required": ["position", "orientation"]}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {
    "r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}},
    "required": ["r", "g", "b", "a"]}
_POINT3 = {"type": "object", "title": "foxglove.Point3", "properties": {
    "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]}
_DURATION = {**_TIME, "title": "duration"}
_PRIMITIVE = {"type": "array", "items": {"type": "object", "properties": {"pose": _POSE, "color": _COLOR}}}
_LINES = {"type": "array", "items": {"type": "object", "properties": {
    "type": {"type": "integer", "minimum": 0, "maximum": 2}, "pose": _POSE, "thickness": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _POINT3}, "color": _COLOR},
    "required": ["type", "pose", "thickness", "points", "color"]}}
_TEXTS = {"type": "array", "items": {"type": "object", "properties": {
    "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}},
    "required": ["pose", "text"]}}
# foxglove.NumericType
UINT8, FLOAT32 = 1, 7
# foxglove.Log levels
LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "CRITICAL": 5}
# Optional on every message an experiment recording replays: the exact time the agent was given (the stamp
# rounds to ns) and the write order, which replay follows (measurement times are not in processing order).
_REPLAY = {"t": {"type": "number"}, "seq": {"type": "integer", "minimum": 0}}

SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a frame; assistloc adds the "
        "optional 3x3 (x, y, yaw) covariance, row-major, and the estimator name.",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
            "covariance": {**_NUMBERS, "minItems": 9, "maxItems": 9}, "source": {"type": "string"}, **_REPLAY},
        "required": ["timestamp", "frame_id", "pose"]},
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame", "description": "An array of poses in a frame (e.g. a planned path)",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE},
            "nodes": {"type": "array", "items": _NUMBERS}, **_REPLAY},
        "required": ["timestamp", "frame_id", "poses"]},
    "foxglove.LaserScan": {
        "title": "foxglove.LaserScan", "description": "Evenly spaced ranges from a planar lidar",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
            "start_angle": {"type": "number"}, "end_angle": {"type": "number"},
            "ranges": _NUMBERS, "intensities": _NUMBERS},
        "required": ["timestamp", "frame_id", "pose", "start_angle", "end_angle", "ranges", "intensities"]},
    "assistloc.RawFrame": {
        "title": "assistloc.RawFrame", "description": "Bytes as received from a device, with host receive time",
        "type": "object", "properties": {
            "receive_time": {"type": "number"}, "source": {"type": "string"},
            "encoding": {"const": "base64"}, "data": {"type": "string", "contentEncoding": "base64"},
            "size": {"type": "integer", "minimum": 0}, **_REPLAY},
        "required": ["receive_time", "source", "encoding", "data", "size"]},
    "assistloc.LidarRevolution": {
        "title": "assistloc.LidarRevolution", "description": "One lidar revolution as measured: angles (rad, "
        "CCW in base_link), ranges (m, 0 = no return), qualities",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "angles": _NUMBERS, "ranges": _NUMBERS,
            "qualities": {"type": "array", "items": {"type": "integer"}}, "times": _NUMBERS, **_REPLAY},
        "required": ["timestamp", "frame_id", "angles", "ranges", "qualities"]},
    "assistloc.FingerprintUpdate": {
        "title": "assistloc.FingerprintUpdate", "description": "A GoT error measured at a map position (m)",
        "type": "object", "properties": {
            "timestamp": _TIME, "x": {"type": "number"}, "y": {"type": "number"},
            "err_x": {"type": "number"}, "err_y": {"type": "number"}},
        "required": ["timestamp", "x", "y", "err_x", "err_y"]},
    "assistloc.WheelCommand": {
        "title": "assistloc.WheelCommand", "description": "Wheel speed targets sent to a board (rad/s) and the "
        "command watchdog timeout (s)",
        "type": "object", "properties": {
            "timestamp": _TIME, "left": {"type": "number"}, "right": {"type": "number"},
            "timeout_s": {"type": "number", "minimum": 0}, **_REPLAY},
        "required": ["timestamp", "left", "right", "timeout_s"]},
    "assistloc.FingerprintTiles": {
        "title": "assistloc.FingerprintTiles", "description": "Fingerprint map tiles as shared over MQTT "
        "(assistloc_host.fingerprint.tiles snapshots, base64)",
        "type": "object", "properties": {
            "timestamp": _TIME, "source": {"type": "string"},
            "tiles": {"type": "array", "items": {"type": "object", "properties": {
                "tx": {"type": "integer"}, "ty": {"type": "integer"}, "version": {"type": "integer", "minimum": 0},
                "cells": {"type": "integer", "minimum": 0},
                "data": {"type": "string", "contentEncoding": "base64"}},
                "required": ["tx", "ty", "version", "data"]}}, **_REPLAY},
        "required": ["timestamp", "source", "tiles"]},
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate", "description": "Entities to add or replace in the 3D scene",
        "type": "object", "properties": {
            "deletions": {"type": "array"},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "arrows": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _POSE, "shaft_length": {"type": "number"}, "shaft_diameter": {"type": "number"},
                    "head_length": {"type": "number"}, "head_diameter": {"type": "number"}, "color": _COLOR}}},
                "cubes": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _POSE, "size": _VECTOR3, "color": _COLOR}}},
                "spheres": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _POSE, "size": _VECTOR3, "color": _COLOR}}},
                "cylinders": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _POSE, "size": _VECTOR3, "bottom_scale": {"type": "number"},
                    "top_scale": {"type": "number"}, "color": _COLOR}}},
                "lines": _LINES, "texts": _TEXTS},
                "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked"]}}},
        "required": ["deletions", "entities"]},
    "foxglove.Grid": {
        "title": "foxglove.Grid", "description": "A 2D grid of packed cells (row-major from the pose's origin)",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
            "column_count": {"type": "integer", "minimum": 0},
            "cell_size": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
                          "required": ["x", "y"]},
            "row_stride": {"type": "integer", "minimum": 0}, "cell_stride": {"type": "integer", "minimum": 0},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
                "type": {"type": "integer", "minimum": 0, "maximum": 8}}, "required": ["name", "offset", "type"]}},
            "data": {"type": "string", "contentEncoding": "base64"}},
        "required": ["timestamp", "frame_id", "pose", "column_count", "cell_size", "row_stride", "cell_stride",
                     "fields", "data"]},
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "description": "Transforms between coordinate frames",
        "type": "object", "properties": {"transforms": {"type": "array", "items": {
            "type": "object", "properties": {
                "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                "translation": _VECTOR3, "rotation": _QUATERNION},
            "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}}},
        "required": ["transforms"]},
    "foxglove.Log": {
        "title": "foxglove.Log", "description": "A log message",
        "type": "object", "properties": {
            "timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
            "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0}},
        "required": ["timestamp", "level", "message", "name"]},
    "assistloc.RangeErrorCells": {
        "title": "assistloc.RangeErrorCells", "description": "One of the lead's cell-GP maps as shared (the range "
        "errors, a channel per beacon; the magnetic map, a channel per field component): every cell's pooled sums "
        "(assistloc_host.ranging.error_map.CellSums)",
        "type": "object", "properties": {
            "timestamp": _TIME, "source": {"type": "string"},
            "cells": {"type": "array", "items": {"type": "object", "properties": {
                "beacon": {"type": "string"}, "ix": {"type": "integer"}, "iy": {"type": "integer"},
                "w": {"type": "number", "minimum": 0}, "we": {"type": "number"}, "we2": {"type": "number"},
                "n": {"type": "integer", "minimum": 0}, "t": {"type": "number"},
                "version": {"type": "integer", "minimum": 0},
                # the reference covariance's sums (CellSums.wrxx ..): absent in recordings from before them
                "wrxx": {"type": "number", "minimum": 0}, "wrxy": {"type": "number"},
                "wryy": {"type": "number", "minimum": 0}},
                "required": ["beacon", "ix", "iy", "w", "we", "we2", "n", "t", "version"]}}, **_REPLAY},
        "required": ["timestamp", "source", "cells"]},
    "assistloc.OccupancyMessage": {
        "title": "assistloc.OccupancyMessage", "description": "The lead's occupancy map message as a client received "
        "it (assistloc_host.nav.occupancy_codec bytes, base64) with its map version",
        "type": "object", "properties": {
            "timestamp": _TIME, "version": {"type": "integer", "minimum": 1},
            "data": {"type": "string", "contentEncoding": "base64"}, **_REPLAY},
        "required": ["timestamp", "version", "data"]},
    "assistloc.Json": {"title": "assistloc.Json", "description": "Any JSON object", "type": "object"},
}


def stamp(t: float) -> dict:
    """Foxglove time {sec, nsec} for t seconds (t >= 0)."""
    ns = time_ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def time_ns(t: float) -> int:
    """Integer nanoseconds for t seconds; ValueError for negative or non-finite t."""
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"time must be finite and >= 0 s, got {t!r}")
    return int(round(t * 1e9))


def _quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def _pose(x: float, y: float, yaw: float, z: float = 0.0) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)}, "orientation": _quaternion(yaw)}


def color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    """foxglove.Color, components 0..1."""
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def pose_in_frame(t: float, x: float, y: float, yaw: float, frame_id: str = "map",
                  covariance: Sequence[float] | np.ndarray | None = None, source: str | None = None) -> dict:
    """foxglove.PoseInFrame of a planar pose; covariance: 3x3 over (x, y, yaw)."""
    msg = {"timestamp": stamp(t), "frame_id": frame_id, "pose": _pose(x, y, yaw)}
    if covariance is not None:
        msg["covariance"] = [float(v) for v in np.asarray(covariance, float).ravel()]
    if source is not None:
        msg["source"] = source
    return msg


def poses_in_frame(t: float, points: Sequence[Sequence[float]], frame_id: str = "map") -> dict:
    """foxglove.PosesInFrame of (x, y) or (x, y, yaw) points (a path)."""
    return {"timestamp": stamp(t), "frame_id": frame_id,
            "poses": [_pose(p[0], p[1], p[2] if len(p) > 2 else 0.0) for p in points]}


def raw_frame(receive_time: float, data: bytes, source: str) -> dict:
    """assistloc.RawFrame: device bytes base64-encoded, with the host receive time (s)."""
    return {"receive_time": float(receive_time), "source": source, "encoding": "base64",
            "data": base64.b64encode(bytes(data)).decode("ascii"), "size": len(data)}


def raw_frame_bytes(msg: dict) -> bytes:
    """The bytes of an assistloc.RawFrame message."""
    return base64.b64decode(msg["data"])


def lidar_revolution(t: float, angles, ranges, qualities, frame_id: str = "laser") -> dict:
    """assistloc.LidarRevolution from arrays of equal length."""
    angles, ranges, qualities = np.asarray(angles, float), np.asarray(ranges, float), np.asarray(qualities, int)
    if not angles.shape == ranges.shape == qualities.shape or angles.ndim != 1:
        raise ValueError(f"angles, ranges and qualities must be 1-D of equal length, got "
                         f"{angles.shape}, {ranges.shape}, {qualities.shape}")
    return {"timestamp": stamp(t), "frame_id": frame_id, "angles": angles.tolist(), "ranges": ranges.tolist(),
            "qualities": qualities.tolist()}


def laser_scan(t: float, angles, ranges, beams: int = 360, frame_id: str = "laser") -> dict:
    """foxglove.LaserScan for display: the nearest return in each of `beams` equal angular bins (0 = none)."""
    angles, ranges = np.asarray(angles, float), np.asarray(ranges, float)
    out = np.full(beams, np.inf)
    valid = np.isfinite(ranges) & (ranges > 0)
    bins = (np.mod(angles[valid], 2.0 * math.pi) / (2.0 * math.pi) * beams).astype(int) % beams
    np.minimum.at(out, bins, ranges[valid])
    out[~np.isfinite(out)] = 0.0
    return {"timestamp": stamp(t), "frame_id": frame_id, "pose": _pose(0.0, 0.0, 0.0), "start_angle": 0.0,
            "end_angle": 2.0 * math.pi * (beams - 1) / beams, "ranges": out.tolist(), "intensities": []}


def wheel_command(t: float, left: float, right: float, timeout_s: float) -> dict:
    """assistloc.WheelCommand."""
    return {"timestamp": stamp(t), "left": float(left), "right": float(right), "timeout_s": float(timeout_s)}


def fingerprint_tiles(t: float, source: str, tiles: Sequence[tuple[tuple[int, int], int, int, bytes]]) -> dict:
    """assistloc.FingerprintTiles from (tile key, version, cell count, payload) tuples."""
    return {"timestamp": stamp(t), "source": source, "tiles": [
        {"tx": int(key[0]), "ty": int(key[1]), "version": int(version), "cells": int(cells),
         "data": base64.b64encode(bytes(payload)).decode("ascii")} for key, version, cells, payload in tiles]}


def range_error_cells(t: float, source: str, cells) -> dict:
    """assistloc.RangeErrorCells from (beacon, cell key, CellSums) tuples."""
    return {"timestamp": stamp(t), "source": source, "cells": [
        {"beacon": b, "ix": int(k[0]), "iy": int(k[1]), "w": float(c.w), "we": float(c.we), "we2": float(c.we2),
         "n": int(c.n), "t": float(c.t), "version": int(c.version), "wrxx": float(c.wrxx), "wrxy": float(c.wrxy),
         "wryy": float(c.wryy)} for b, k, c in cells]}


def occupancy_message(t: float, version: int, payload: bytes) -> dict:
    """assistloc.OccupancyMessage from the codec's bytes and their map version."""
    return {"timestamp": stamp(t), "version": int(version), "data": base64.b64encode(bytes(payload)).decode("ascii")}


def fingerprint_update(t: float, x: float, y: float, err_x: float, err_y: float) -> dict:
    """assistloc.FingerprintUpdate."""
    return {"timestamp": stamp(t), "x": float(x), "y": float(y), "err_x": float(err_x), "err_y": float(err_y)}


def frame_transform(t: float, parent: str, child: str, x: float, y: float, yaw: float, z: float = 0.0) -> dict:
    """One foxglove.FrameTransform (an element of foxglove.FrameTransforms) of a planar pose of child in parent."""
    return {"timestamp": stamp(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(x), "y": float(y), "z": float(z)}, "rotation": _quaternion(yaw)}


def log_message(t: float, level: str, message: str, name: str) -> dict:
    """foxglove.Log; level a Python logging level name."""
    return {"timestamp": stamp(t), "level": LOG_LEVELS.get(level, 0), "message": message, "name": name}


def grid(t: float, origin: Sequence[float], resolution: float, fields: dict[str, np.ndarray],
         frame_id: str = "map") -> dict:
    """foxglove.Grid of equal-shape 2-D arrays (rows = y, cols = x, row 0 at the origin), packed per cell.

    fields: name -> array; uint8 arrays are packed as UINT8, everything else as FLOAT32.
    """
    arrays = [np.asarray(a) for a in fields.values()]
    if not arrays or any(a.ndim != 2 or a.shape != arrays[0].shape for a in arrays):
        raise ValueError(f"grid fields must be 2-D arrays of one shape, got {[a.shape for a in arrays]}")
    dtypes = [np.dtype(np.uint8) if a.dtype == np.uint8 else np.dtype("<f4") for a in arrays]
    packed = np.empty(arrays[0].shape, dtype=np.dtype([(n, d) for n, d in zip(fields, dtypes)]))
    for name, a in zip(fields, arrays):
        packed[name] = a
    rows, cols = arrays[0].shape
    return {"timestamp": stamp(t), "frame_id": frame_id, "pose": _pose(origin[0], origin[1], 0.0),
            "column_count": int(cols), "cell_size": {"x": float(resolution), "y": float(resolution)},
            "row_stride": int(cols * packed.itemsize), "cell_stride": int(packed.itemsize),
            "fields": [{"name": n, "offset": int(packed.dtype.fields[n][1]), "type": UINT8 if d == np.uint8 else FLOAT32}
                       for n, d in zip(fields, dtypes)],
            "data": base64.b64encode(packed.tobytes()).decode("ascii")}


def scene_entity(t: float, entity_id: str, frame_id: str = "map", **primitives) -> dict:
    """foxglove.SceneEntity that lives until replaced; primitives: arrows, cubes, spheres, cylinders, lines, texts."""
    return {"timestamp": stamp(t), "frame_id": frame_id, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], **{k: list(v) for k, v in primitives.items()}}


def arrow(x: float, y: float, yaw: float, length: float, rgba: dict, z: float = 0.0) -> dict:
    """foxglove.ArrowPrimitive pointing along yaw from (x, y)."""
    return {"pose": _pose(x, y, yaw, z), "shaft_length": 0.7 * length, "shaft_diameter": 0.08 * length,
            "head_length": 0.3 * length, "head_diameter": 0.2 * length, "color": rgba}


def solid(x: float, y: float, yaw: float, size: Sequence[float], rgba: dict, z: float = 0.0) -> dict:
    """A foxglove cube, sphere or cylinder primitive (same fields) centred at (x, y, z)."""
    return {"pose": _pose(x, y, yaw, z), "size": {"x": float(size[0]), "y": float(size[1]), "z": float(size[2])},
            "color": rgba}


def line_strip(points: Sequence[Sequence[float]], rgba: dict, thickness: float = 0.02, loop: bool = False) -> dict:
    """foxglove.LinePrimitive through (x, y[, z]) points; a loop closes back to the first."""
    return {"type": 1 if loop else 0, "pose": _pose(0.0, 0.0, 0.0), "thickness": float(thickness),
            "scale_invariant": False, "color": rgba,
            "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2]) if len(p) > 2 else 0.0} for p in points]}


def text(x: float, y: float, z: float, label: str, rgba: dict, size: float = 14.0) -> dict:
    """foxglove.TextPrimitive facing the camera, size in pixels."""
    return {"pose": _pose(x, y, 0.0, z), "billboard": True, "font_size": float(size), "scale_invariant": True,
            "color": rgba, "text": label}
