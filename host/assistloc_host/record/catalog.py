"""The topics of an experiment, with their schemas: one table for the MCAP recording and the live server.

`live` says whether the live server publishes the topic: the replay inputs that come hundreds of times a second
(device frames, raw revolutions) are for `assistloc replay`, not for watching; the display topics are made
for watching. Frames follow REP-105 per robot: `map` -> `{robot}/odom` -> `{robot}/base_link` -> `{robot}/laser`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .schemas import SCHEMAS


@dataclass(frozen=True)
class Topic:
    pattern: str  # str.format pattern over robot / variant
    schema: str
    live: bool
    what: str


TOPICS: dict[str, Topic] = {t.pattern: t for t in (
    Topic("/{robot}/device/frames", "assistloc.RawFrame", False, "device frames as received (replay input)"),
    Topic("/{robot}/lidar/revolution", "assistloc.LidarRevolution", False, "lidar revolutions (replay input)"),
    Topic("/{robot}/lidar/scan", "foxglove.LaserScan", True, "each revolution in 360 beams, frame {robot}/laser"),
    Topic("/{robot}/cmd_wheels", "assistloc.WheelCommand", True, "wheel speed targets of every control tick"),
    Topic("/{robot}/goals", "foxglove.PosesInFrame", True, "a route as it starts"),
    Topic("/{robot}/occupancy/received", "assistloc.OccupancyMessage", False,
          "the lead's occupancy map message as this client received it and handed it to its agent (replay input)"),
    Topic("/{robot}/estimate/{variant}", "foxglove.PoseInFrame", True, "each estimator's pose"),
    Topic("/{robot}/track/{variant}", "foxglove.PosesInFrame", True, "each estimator's track so far"),
    Topic("/{robot}/truth", "foxglove.PoseInFrame", True, "ground truth (simulation)"),
    Topic("/{robot}/map", "foxglove.Grid", True, "the SLAM occupancy map (lead)"),
    Topic("/{robot}/fingerprint/grid", "foxglove.Grid", True, "the robot's fingerprint map: mean GoT error per cell"),
    Topic("/{robot}/vda5050/state", "assistloc.Json", True, "the VDA 5050 state message"),
    Topic("/fleet/fingerprint/tiles", "assistloc.FingerprintTiles", True, "the lead's fingerprint tiles as shared"),
    Topic("/fleet/fingerprint/cells", "assistloc.FingerprintUpdate", True, "each shared cell's mean GoT error"),
    Topic("/fleet/range_errors/cells", "assistloc.RangeErrorCells", False,
          "the lead's per-beacon range-error map as shared (replay input)"),
    Topic("/fleet/magnetic/cells", "assistloc.RangeErrorCells", False,
          "the lead's magnetic map as shared, a channel per map-frame field component (replay input)"),
    Topic("/scene/world", "foxglove.SceneUpdate", True, "walls, obstacles and GoT beacons"),
    Topic("/scene/robots", "foxglove.SceneUpdate", True, "every robot: ground truth body, driving estimate"),
    Topic("/tf", "foxglove.FrameTransforms", True, "map -> odom -> base_link -> laser per robot"),
    Topic("/log", "foxglove.Log", True, "the agents' and the experiment's events"),
    Topic("/live/stats", "assistloc.Json", True, "the live server's counters: published, dropped, viewers"),
)}
assert all(t.schema in SCHEMAS for t in TOPICS.values())


def schema_of(pattern: str) -> str:
    return TOPICS[pattern].schema


def device_topic(robot: str) -> str:
    return f"/{robot}/device/frames"


def revolution_topic(robot: str) -> str:
    return f"/{robot}/lidar/revolution"


def scan_topic(robot: str) -> str:
    return f"/{robot}/lidar/scan"


def control_topic(robot: str) -> str:
    return f"/{robot}/cmd_wheels"


def goals_topic(robot: str) -> str:
    return f"/{robot}/goals"


def received_occupancy_topic(robot: str) -> str:
    return f"/{robot}/occupancy/received"


def estimate_topic(robot: str, variant: str) -> str:
    return f"/{robot}/estimate/{variant}"


def track_topic(robot: str, variant: str) -> str:
    return f"/{robot}/track/{variant}"


def truth_topic(robot: str) -> str:
    return f"/{robot}/truth"


def map_topic(robot: str) -> str:
    return f"/{robot}/map"


def fingerprint_grid_topic(robot: str) -> str:
    return f"/{robot}/fingerprint/grid"


def vda_state_topic(robot: str) -> str:
    return f"/{robot}/vda5050/state"


TILES_TOPIC = "/fleet/fingerprint/tiles"
CELLS_TOPIC = "/fleet/fingerprint/cells"
RANGE_CELLS_TOPIC = "/fleet/range_errors/cells"
MAGNETIC_CELLS_TOPIC = "/fleet/magnetic/cells"
WORLD_TOPIC = "/scene/world"
ROBOTS_TOPIC = "/scene/robots"
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
STATS_TOPIC = "/live/stats"


def frame(robot: str, name: str) -> str:
    """A robot's frame id: odom, base_link or laser under the robot's name."""
    return f"{robot}/{name}"
