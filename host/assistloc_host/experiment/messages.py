"""What an experiment's hooks become on the wire: (topic, t, message, schema) for the recorder and the live server.

Both sinks build their messages here, so a recording and a live view of the same run carry the same bytes on the
same topics (record/catalog.py lists them).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np

from assistloc_host.agent.core import RobotAgent, WheelCommand
from assistloc_host.fingerprint import FingerprintMap, encode_tile
from assistloc_host.link.codec import Message, encode
from assistloc_host.record import schemas as S
from assistloc_host.record import catalog as T
from assistloc_host.slam.geometry import compose, inverse

Out = tuple[str, float, dict, str]  # topic, log time (s), message, schema name

ROBOT_RADIUS = 0.15  # m, drawn body of a robot in the scene
BEACON_SIZE = 0.12  # m


def device(robot: str, t: float, msg: Message) -> Out:
    """One device message re-encoded: the wire is integers, so these are its bytes (ProtocolError if not)."""
    frame = encode(msg.type_id, msg.seq, **msg.fields)
    receive = msg.t_host if msg.t_host is not None else t
    return (T.device_topic(robot), t, S.raw_frame(receive, frame, f"{robot}/device"), "assistloc.RawFrame")


def scan(robot: str, t: float, rev, revolution: bool = True) -> list[Out]:
    """A lidar revolution (angles, ranges, point times) as recorded, and binned into a LaserScan for display."""
    angles = np.asarray(rev.angles, float)
    ranges = np.nan_to_num(np.asarray(rev.ranges, float), nan=0.0, posinf=0.0, neginf=0.0)  # 0 = no return
    out = []
    if revolution:
        quality = getattr(rev, "quality", getattr(rev, "qualities", None))
        quality = np.zeros(len(angles), int) if quality is None else np.asarray(quality, int)
        msg = S.lidar_revolution(t, angles, ranges, quality, frame_id=T.frame(robot, "laser"))
        times = getattr(rev, "times", None)
        if times is not None:
            msg["times"] = np.asarray(times, float).tolist()
        out.append((T.revolution_topic(robot), t, msg, "assistloc.LidarRevolution"))
    out.append((T.scan_topic(robot), t, S.laser_scan(t, angles, ranges, frame_id=T.frame(robot, "laser")),
                "foxglove.LaserScan"))
    return out


def control(robot: str, t: float, cmd: WheelCommand) -> Out:
    return (T.control_topic(robot), t, S.wheel_command(t, cmd.left, cmd.right, cmd.timeout_s), "assistloc.WheelCommand")


def goals(robot: str, t: float, nodes: Sequence[Sequence[float]]) -> Out:
    msg = S.poses_in_frame(t, nodes)
    msg["nodes"] = [[float(v) for v in node] for node in nodes]
    return (T.goals_topic(robot), t, msg, "foxglove.PosesInFrame")


def tiles(lead: str, t: float, fmap: FingerprintMap) -> list[Out]:
    """Every tile of the lead's map as shared, then each cell's mean error at its centre (a heat map)."""
    shared = []
    for key in fmap.tiles():
        cells = fmap.tile_cells(key)
        version = fmap.tile_version(key)
        shared.append((key, version, len(cells), encode_tile(key, cells, fmap.config, version)))
    out = [(T.TILES_TOPIC, t, S.fingerprint_tiles(t, lead, shared), "assistloc.FingerprintTiles")]
    for key, cell in sorted(fmap.cells().items()):
        x, y = fmap.cell_centre(key)
        out.append((T.CELLS_TOPIC, t, S.fingerprint_update(t, x, y, cell.mx, cell.my), "assistloc.FingerprintUpdate"))
    return out


def range_cells(lead: str, t: float, emap, topic: str = T.RANGE_CELLS_TOPIC) -> Out:
    """Every cell of one of the lead's cell-GP maps as shared (replay installs them in the clients' maps): the
    range-error map (RANGE_CELLS_TOPIC, a channel per beacon) or the magnetic map (MAGNETIC_CELLS_TOPIC)."""
    cells = [(b, k, c) for b, cs in sorted(emap.cells.items()) for k, c in sorted(cs.items())]
    return (topic, t, S.range_error_cells(t, lead, cells), "assistloc.RangeErrorCells")


def received_occupancy(robot: str, t: float, version: int, payload: bytes) -> Out:
    """The occupancy map message a client received, as it travelled (replay hands it to the client's agent)."""
    return (T.received_occupancy_topic(robot), t, S.occupancy_message(t, version, payload),
            "assistloc.OccupancyMessage")


def estimates(robot: str, t: float, agent: RobotAgent) -> list[Out]:
    """Every filter variant's pose and (x, y, yaw) covariance at t."""
    out = []
    for variant, f in agent.bank.filters.items():
        p = f.pose_at(t)
        out.append((T.estimate_topic(robot, variant), t,
                    S.pose_in_frame(t, p.x, p.y, p.yaw, covariance=p.pose_cov, source=variant), "foxglove.PoseInFrame"))
    return out


def direct_fixes(robot: str, agent: RobotAgent) -> Iterator[Out]:
    """The sensor-output variants (GoT fixes, SLAM poses), one message per row."""
    for variant, track in agent.bank.tracks.items():
        if variant in agent.bank.filters:
            continue
        for t, x, y, yaw in track.since(0):
            yield direct_fix(robot, variant, t, x, y, yaw)


def direct_fix(robot: str, variant: str, t: float, x: float, y: float, yaw: float) -> Out:
    """One GoT fix or SLAM pose (yaw NaN when the sensor gives none: written as 0)."""
    return (T.estimate_topic(robot, variant), float(t),
            S.pose_in_frame(t, x, y, yaw if math.isfinite(yaw) else 0.0, source=variant), "foxglove.PoseInFrame")


def truth(robot: str, t: float, x: float, y: float, yaw: float) -> Out:
    return (T.truth_topic(robot), t, S.pose_in_frame(t, x, y, yaw, source="truth"), "foxglove.PoseInFrame")


def track(robot: str, variant: str, t: float, rows: np.ndarray, max_poses: int = 2000) -> Out:
    """A track so far as a path (every k-th row so that at most max_poses remain, the last always)."""
    rows = np.asarray(rows, float).reshape(-1, 4)
    if len(rows) > max_poses:
        keep = np.unique(np.r_[np.linspace(0, len(rows) - 1, max_poses).astype(int), len(rows) - 1])
        rows = rows[keep]
    yaw = np.nan_to_num(rows[:, 3])
    return (T.track_topic(robot, variant), t, S.poses_in_frame(t, np.column_stack([rows[:, 1:3], yaw])),
            "foxglove.PosesInFrame")


def transforms(robot: str, t: float, map_pose: Sequence[float], odom_pose: Sequence[float] | None,
               laser_pose: Sequence[float]) -> Out:
    """map -> odom -> base_link -> laser: base_link in odom is the dead-reckoned pose, map -> odom what the
    driving estimate says odometry has drifted by (REP-105)."""
    odom = np.asarray(odom_pose if odom_pose is not None else map_pose, float)
    map_odom = compose(np.asarray(map_pose, float), inverse(odom))
    return (T.TF_TOPIC, t, {"transforms": [
        S.frame_transform(t, "map", T.frame(robot, "odom"), *map_odom),
        S.frame_transform(t, T.frame(robot, "odom"), T.frame(robot, "base_link"), *odom),
        S.frame_transform(t, T.frame(robot, "base_link"), T.frame(robot, "laser"), *laser_pose)]},
        "foxglove.FrameTransforms")


def occupancy(logodds: np.ndarray) -> np.ndarray:
    """Probability of occupancy per cell, NaN where nothing was seen (Foxglove leaves NaN cells undrawn)."""
    p = (1.0 - 1.0 / (1.0 + np.exp(logodds.astype(float)))).astype(np.float32)
    p[logodds == 0.0] = np.nan
    return p


def slam_map(robot: str, t: float, logodds: np.ndarray, resolution: float, origin: Sequence[float]) -> Out:
    """The SLAM grid as a foxglove.Grid with one float32 field, `occupancy` (see `occupancy`)."""
    return (T.map_topic(robot), t, S.grid(t, origin, resolution, {"occupancy": occupancy(logodds)}), "foxglove.Grid")


def fingerprint_grid(robot: str, t: float, fmap: FingerprintMap) -> Out | None:
    """The cells of a fingerprint map (mean GoT error err_x, err_y and its norm, m; samples n) as a
    foxglove.Grid over their bounding box; cells never visited are NaN. None while the map is empty."""
    cells = fmap.cells()
    if not cells:
        return None
    keys = np.array(list(cells), int)
    lo, hi = keys.min(axis=0), keys.max(axis=0)
    shape = (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1)
    ex, ey, n = np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape)
    for (cx, cy), c in cells.items():
        r, k = cy - lo[1], cx - lo[0]
        ex[r, k], ey[r, k], n[r, k] = c.mx, c.my, c.n
    res = fmap.config.resolution
    return (T.fingerprint_grid_topic(robot), t,
            S.grid(t, (lo[0] * res, lo[1] * res), res, {"err": np.hypot(ex, ey), "err_x": ex, "err_y": ey, "n": n}),
            "foxglove.Grid")


ROBOT_COLOURS = [S.color(0.12, 0.47, 0.71), S.color(1.0, 0.5, 0.05), S.color(0.17, 0.63, 0.17),
                 S.color(0.84, 0.15, 0.16), S.color(0.58, 0.4, 0.74), S.color(0.55, 0.34, 0.29)]


def robots_scene(t: float, truth_poses: Mapping[str, Sequence[float]],
                 estimated: Mapping[str, Sequence[float]]) -> Out:
    """Each robot: a cylinder and arrow at its ground truth, a thinner arrow at its driving estimate, a label."""
    entities = []
    for i, robot in enumerate(sorted(set(truth_poses) | set(estimated))):
        c = ROBOT_COLOURS[i % len(ROBOT_COLOURS)]
        if robot in truth_poses:
            x, y, yaw = truth_poses[robot]
            entities.append(S.scene_entity(
                t, f"{robot}/truth", cylinders=[S.solid(x, y, yaw, (2 * ROBOT_RADIUS, 2 * ROBOT_RADIUS, 0.1),
                                                        {**c, "a": 0.5}, z=0.05)],
                arrows=[S.arrow(x, y, yaw, 0.3, c, z=0.1)],
                texts=[S.text(x, y, 0.35, f"{robot} truth", c)]))
        if robot in estimated:
            x, y, yaw = estimated[robot]
            entities.append(S.scene_entity(
                t, f"{robot}/estimate", arrows=[S.arrow(x, y, yaw, 0.3, S.color(0.1, 0.1, 0.1), z=0.12)],
                spheres=[S.solid(x, y, 0.0, (0.06, 0.06, 0.06), S.color(0.1, 0.1, 0.1), z=0.12)]))
    return (T.ROBOTS_TOPIC, t, {"deletions": [], "entities": entities}, "foxglove.SceneUpdate")


def world_scene(t: float, scenario) -> Out:
    """The scenario's walls and obstacles (boxes, circles, segments) and its GoT beacons (spheres, labelled)."""
    grey, wall_h = S.color(0.55, 0.55, 0.6, 0.8), 0.3
    w = scenario.world
    cubes = [S.solid(b.cx, b.cy, b.yaw, (b.sx, b.sy, wall_h), grey, z=wall_h / 2) for b in w.boxes]
    cylinders = [S.solid(c.cx, c.cy, 0.0, (2 * c.r, 2 * c.r, wall_h), grey, z=wall_h / 2) for c in w.circles]
    lines = [S.line_strip([(s.x0, s.y0, 0.05), (s.x1, s.y1, 0.05)], grey, thickness=0.03) for s in w.segments]
    gold = S.color(0.9, 0.7, 0.1)
    beacons = [S.solid(b.x, b.y, 0.0, (BEACON_SIZE,) * 3, gold, z=b.z) for b in scenario.beacons]
    labels = [S.text(b.x, b.y, b.z + 0.15, f"GoT {b.id}", gold) for b in scenario.beacons]
    return (T.WORLD_TOPIC, t, {"deletions": [], "entities": [
        S.scene_entity(t, "world", cubes=cubes, cylinders=cylinders, lines=lines),
        S.scene_entity(t, "beacons", spheres=beacons, texts=labels)]}, "foxglove.SceneUpdate")
