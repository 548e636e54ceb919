"""Offline replay of an experiment recording: rebuild every agent, re-feed its inputs in recorded order, compare.

The agents come from the scenario named in the recording, configured as `LockstepExperiment` configures them.
Device frames go back through the streaming decoder, so replay runs the same framing, decoding and estimation
code as the run did. Events are fed in `seq` (write) order, never sorted by time: several events share a step
and device messages carry measurement times earlier than the step they were processed in.
"""

from __future__ import annotations

import base64
import binascii
import heapq
import json
import math
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError

from assistloc_host.agent.core import RobotAgent
from assistloc_host.experiment import recording as R
from assistloc_host.experiment.lockstep import agent_config
from assistloc_host.fleet.sharing import FingerprintReplica
from assistloc_host.link.codec import StreamDecoder
from assistloc_host.nav.occupancy_codec import OccupancyFormatError, decode_occupancy
from assistloc_host.ranging.error_map import CellSums
from assistloc_host.record import RecordedMessage, RecordingError, iter_messages, metadata, topics
from assistloc_host.sim.scenario import Scenario, ScenarioError, load_scenario

DEFAULT_TOLERANCE = 0.001  # m: acceptance 4, client estimates reproduced to within 1 mm
MCAP_MAGIC = b"\x89MCAP0\r\n"
REORDER_WINDOW = 100_000  # events held back waiting for a missing seq before it is declared lost


class ReplayError(ValueError):
    """A recording that cannot be replayed: names the file and what is wrong with it."""


@dataclass
class Deviation:
    """How far the replayed estimates of one variant are from the recorded ones."""

    compared: int = 0
    max_position: float = 0.0  # m
    max_yaw: float = 0.0  # rad
    unmatched: int = 0  # recorded estimates with no replayed counterpart, or the other way round

    def add(self, dx: float, dy: float, dyaw: float | None = None) -> None:
        self.compared += 1
        self.max_position = max(self.max_position, math.hypot(dx, dy))
        if dyaw is not None:
            self.max_yaw = max(self.max_yaw, abs(math.atan2(math.sin(dyaw), math.cos(dyaw))))


@dataclass
class RobotReplay:
    role: str
    estimates: dict[str, Deviation] = field(default_factory=dict)
    commands: int = 0
    max_command_diff: float = 0.0  # rad/s, replayed wheel speed targets against the recorded ones
    frames: int = 0
    frames_dropped: int = 0  # recorded frames that did not decode (counted by reason in decoder)
    decoder: dict[str, int] = field(default_factory=dict)
    scans: int = 0
    maps: int = 0  # recorded occupancy map messages handed to the agent
    maps_refused: int = 0  # recorded occupancy map messages refused (damaged, wrong version, the lead's): not used


@dataclass
class ReplayResult:
    path: str
    scenario: str
    seed: int | None
    events: int
    robots: dict[str, RobotReplay]
    tiles_applied: int = 0  # fingerprint tiles installed in the clients' replicas
    notes: list[str] = field(default_factory=list)

    def worst(self, role: str) -> float:
        """Largest position deviation (m) over the estimates of every robot with this role."""
        return max((d.max_position for r in self.robots.values() if r.role == role for d in r.estimates.values()),
                   default=0.0)

    def reproduced(self, tolerance: float = DEFAULT_TOLERANCE) -> bool:
        """Every client estimate (every estimate, in a run without clients) within tolerance and matched one to
        one, and at least one compared."""
        judged = [r for r in self.robots.values() if r.role == "client"] or list(self.robots.values())
        devs = [d for r in judged for d in r.estimates.values()]
        return (sum(d.compared for d in devs) > 0
                and all(d.max_position <= tolerance and d.unmatched == 0 for d in devs))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RecordedRevolution:
    """A lidar revolution as recorded, in the shape the agent takes."""

    t: float
    angles: np.ndarray
    ranges: np.ndarray
    times: np.ndarray | None
    quality: np.ndarray


@dataclass
class _Robot:
    agent: RobotAgent
    replica: FingerprintReplica | None
    result: RobotReplay
    decoder: StreamDecoder = field(default_factory=StreamDecoder)
    last_estimate_seq: int = -2
    last_estimate_t: float = math.nan


# --------------------------------------------------------------------------------------------------- entry
def replay(path: str | Path, scenario: Scenario | None = None, check_config: bool = True) -> ReplayResult:
    """Re-run estimation from a recording made by ExperimentRecorder; deviations per robot and variant.

    scenario: the scenario to build the agents from (default: the one named in the recording, loaded by name).
    check_config: refuse when an agent's configuration differs from the recorded one (else only note it: to see
    what changed settings do to the recorded data).
    """
    path = Path(path)
    _check_complete(path)
    try:
        schemas = topics(path)
        meta = metadata(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    run = _run_info(path, meta)
    if scenario is None:
        try:
            scenario = load_scenario(run["scenario"])
        except (ScenarioError, FileNotFoundError) as exc:
            raise ReplayError(f"{path}: recorded scenario {run['scenario']!r} cannot be loaded: {exc}") from None
    routes = _routes(path, schemas)
    recorded = {robot for robot, kind, _ in routes.values() if kind not in ("tiles", "range_cells", "magnetic_cells")}
    by_id = {r.id: r for r in scenario.robots}
    unknown = sorted(recorded - set(by_id))
    if unknown:
        raise ReplayError(f"{path}: robots {unknown} are not in scenario {scenario.name!r} ({sorted(by_id)})")
    for rid, role in run["roles"].items():
        if rid in by_id and by_id[rid].role != role:
            raise ReplayError(f"{path}: robot {rid} was recorded as {role}, scenario has it as {by_id[rid].role}")
    result = ReplayResult(str(path), scenario.name, run["seed"], 0, {})
    robots: dict[str, _Robot] = {}
    with tempfile.TemporaryDirectory(prefix="assistloc-replay-") as tmp:
        try:
            for rid in sorted(recorded):
                robots[rid], differ = _build(scenario, by_id[rid], meta, Path(tmp))
                if differ:
                    text = (f"robot {rid}'s agent configuration differs from the recorded one in {differ} "
                            f"(scenario {scenario.name!r} or the defaults changed since recording)")
                    if check_config:
                        raise ReplayError(f"{path}: {text}")
                    result.notes.append(text)
            _feed(path, routes, robots, result)
            _compare_direct_tracks(path, routes, robots)
        finally:
            for r in robots.values():
                if r.replica is not None:
                    r.replica.close()
    for rid, r in robots.items():
        r.result.decoder = dict(r.decoder.counts)
        result.robots[rid] = r.result
    if result.events != run["events"]:
        result.notes.append(f"{run['events'] - result.events} of {run['events']} recorded events were missing")
    if run["source"] and run["source"] != R.source_digest():
        result.notes.append(f"recorded by other code (source digest {run['source']}, now {R.source_digest()}): "
                            "deviations may come from code changes since")
    if run["unencodable_frames"]:
        result.notes.append(f"{run['unencodable_frames']} device messages could not be recorded (re-encoding failed)")
    return result


def _run_info(path: Path, meta: dict[str, dict[str, str]]) -> dict:
    """The run metadata, parsed: scenario, seed, roles, events, unencodable_frames."""
    run = meta.get(R.RUN_METADATA)
    if run is None or run.get("format") != R.FORMAT:
        raise ReplayError(f"{path}: not an experiment recording (no {R.RUN_METADATA} metadata of format {R.FORMAT})")
    try:
        info = {"scenario": run["scenario"], "seed": json.loads(run["seed"]), "roles": json.loads(run["roles"]),
                "events": int(run["events"]), "unencodable_frames": int(run["unencodable_frames"]),
                "source": run.get("source", "")}
    except (KeyError, ValueError) as exc:
        raise ReplayError(f"{path}: bad {R.RUN_METADATA} metadata ({type(exc).__name__}: {exc})") from None
    if not isinstance(info["roles"], dict):
        raise ReplayError(f"{path}: bad {R.RUN_METADATA} metadata: roles is not a JSON object")
    return info


# --------------------------------------------------------------------------------------------------- set-up
def _check_complete(path: Path) -> None:
    """A finished MCAP file starts and ends with the magic; a run cut short lacks the end (and the summary)."""
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
            f.seek(max(0, size - len(MCAP_MAGIC)))
            tail = f.read()
    except OSError as exc:
        raise ReplayError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if size == 0:
        raise ReplayError(f"{path}: empty file, not a recording")
    if head != MCAP_MAGIC:
        raise ReplayError(f"{path}: not an MCAP recording (it does not start with the MCAP magic)")
    if tail != MCAP_MAGIC or size < 2 * len(MCAP_MAGIC):
        raise ReplayError(f"{path}: incomplete recording: it stops after {size} bytes without the MCAP footer "
                          "(was the run cut short or the file truncated?)")


def _routes(path: Path, schemas: dict[str, str]) -> dict[str, tuple[str, str, str]]:
    """Topic -> (robot, kind, variant) for every topic replay uses; display-only topics are left out."""
    out = {}
    for topic in schemas:
        if topic == R.TILES_TOPIC:
            out[topic] = ("", "tiles", "")
            continue
        if topic in (R.RANGE_CELLS_TOPIC, R.MAGNETIC_CELLS_TOPIC):
            out[topic] = ("", "range_cells" if topic == R.RANGE_CELLS_TOPIC else "magnetic_cells", "")
            continue
        parts = topic.strip("/").split("/")
        if len(parts) < 2:
            continue
        robot, rest = parts[0], "/".join(parts[1:])
        kinds = {R.device_topic(robot): "device", R.revolution_topic(robot): "scan",
                 R.control_topic(robot): "control", R.goals_topic(robot): "goals",
                 R.received_occupancy_topic(robot): "occupancy"}
        if topic in kinds:
            out[topic] = (robot, kinds[topic], "")
        elif rest.startswith("estimate/"):
            out[topic] = (robot, "estimate", rest[len("estimate/"):])
    if not any(kind == "device" for _, kind, _ in out.values()):
        raise ReplayError(f"{path}: no device frames in the recording: nothing to replay")
    return out


def _build(scenario: Scenario, robot, meta: dict, tmp: Path) -> tuple[_Robot, list[str]]:
    """The robot's agent as the lockstep experiment builds it (a client's replica starts empty in tmp), and the
    configuration fields that differ from the recorded ones."""
    cfg = agent_config(scenario, robot, tmp)
    recorded = meta.get(R.CONFIG_METADATA + robot.id)
    differ = []
    if recorded is not None:
        now = R.config_fields(cfg)
        differ = sorted(k for k in set(now) | set(recorded) if now.get(k) != recorded.get(k))
    replica = FingerprintReplica(cfg.fingerprint_db, cfg.fingerprint) if robot.role == "client" else None
    return _Robot(RobotAgent(cfg, replica), replica, RobotReplay(robot.role)), differ


# --------------------------------------------------------------------------------------------------- feeding
def _messages(path: Path, topics_: list[str]) -> Iterator[RecordedMessage]:
    """Recorded messages in file order; damage inside the file becomes a ReplayError."""
    try:
        yield from iter_messages(path, topics_, file_order=True)
    except json.JSONDecodeError as exc:
        raise ReplayError(f"{path}: damaged recording: a message is not valid JSON ({exc})") from None
    except (McapError, RecordingError, EOFError, ValueError, OSError) as exc:
        raise ReplayError(f"{path}: damaged recording: {exc or type(exc).__name__}") from None
    except Exception as exc:  # the decompressor's own errors (zstd, lz4) have no common base class
        if type(exc).__module__.split(".")[0] in ("zstandard", "lz4", "_zstd"):
            raise ReplayError(f"{path}: damaged recording: {exc}") from None
        raise


def _in_seq_order(path: Path, messages: Iterator[RecordedMessage]) -> Iterator[tuple[int, RecordedMessage]]:
    """(seq, message) in seq order; the file holds them in write order already, the heap only guards that."""
    heap: list[tuple[int, int, RecordedMessage]] = []
    expected = 0
    for k, m in enumerate(messages):
        seq = m.data.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise ReplayError(f"{path}: {m.topic} message at t={m.t:.3f} s has no integer seq")
        heapq.heappush(heap, (seq, k, m))
        while heap and (heap[0][0] <= expected or len(heap) > REORDER_WINDOW):
            seq, _, msg = heapq.heappop(heap)
            if seq < expected:
                raise ReplayError(f"{path}: event seq {seq} occurs twice ({msg.topic})")
            expected = seq + 1
            yield seq, msg
    while heap:
        seq, _, msg = heapq.heappop(heap)
        yield seq, msg


def _feed(path: Path, routes: dict[str, tuple[str, str, str]], robots: dict[str, _Robot],
          result: ReplayResult) -> None:
    replay_topics = [t for t, (_, kind, variant) in routes.items()
                     if kind != "estimate" or _is_filter(robots, t, routes)]
    clients = [r.replica for r in robots.values() if r.replica is not None]
    for seq, m in _in_seq_order(path, _messages(path, replay_topics)):
        result.events += 1
        robot_id, kind, variant = routes[m.topic]
        try:
            event = _parse(kind, m.data)
        except (KeyError, TypeError, ValueError, binascii.Error) as exc:
            raise ReplayError(f"{path}: {m.topic} event {seq}: malformed message ({type(exc).__name__}: {exc})") from None
        if kind == "tiles":
            for replica in clients:
                for payload in event:
                    replica.apply(payload)
            continue
        if kind in ("range_cells", "magnetic_cells"):
            for r in robots.values():
                if r.replica is not None:  # a client
                    cell_map = r.agent.range_map if kind == "range_cells" else r.agent.magnetic_map
                    for channel, key, sums in event:
                        cell_map.put_cell(channel, key, sums)
                    cell_map.fit_prior()
            continue
        r = robots[robot_id]
        agent = r.agent
        t = float(m.data["t"])
        if kind == "device":
            receive_time, frame = event
            messages = r.decoder.feed(frame, receive_time)
            r.result.frames += 1
            if not messages:
                r.result.frames_dropped += 1
            for msg in messages:
                agent.on_message(t, msg)
        elif kind == "scan":
            r.result.scans += 1
            agent.on_scan(t, event)
        elif kind == "control":
            cmd = agent.control(t)
            r.result.commands += 1
            r.result.max_command_diff = max(r.result.max_command_diff, abs(cmd.left - event[0]),
                                            abs(cmd.right - event[1]))
        elif kind == "goals":
            agent.set_goals(event)
        elif kind == "occupancy":
            _use_map(path, m.topic, seq, r, *event, result)
        else:
            _compare_estimate(r, seq, t, variant, event)
    for replica in clients:
        result.tiles_applied += replica.counters.applied
        refused = replica.counters.refused
        if refused:
            result.notes.append(f"{refused} recorded tiles were refused by a replica: {replica.counters.last_error}")


def _use_map(path: Path, topic: str, seq: int, r: _Robot, version: int, payload: bytes,
             result: ReplayResult) -> None:
    """Hand a recorded occupancy map message to a client's agent as the run did; one that does not decode, whose
    version is not the recorded one, or that went to the lead is counted and noted, and not handed over."""
    try:
        msg = decode_occupancy(payload)
        why = (f"it holds map version {msg.version}, recorded as {version}" if msg.version != version else
               "it went to the lead, which plans on no shared map" if r.replica is None else None)
    except OccupancyFormatError as exc:
        why = str(exc)
    if why is not None:
        r.result.maps_refused += 1
        result.notes.append(f"{path}: {topic} event {seq}: occupancy map message refused ({why}); the robot "
                            "replays without it")
        return
    r.agent.use_map(msg.map)
    r.result.maps += 1


def _is_filter(robots: dict[str, _Robot], topic: str, routes) -> bool:
    robot_id, _, variant = routes[topic]
    return variant in robots[robot_id].agent.bank.filters


def _parse(kind: str, d: dict):
    """The event's payload in the form the agent takes; KeyError/TypeError/ValueError if malformed."""
    float(d["t"])
    if kind == "device":
        if d.get("encoding") != "base64":
            raise ValueError(f"frame encoding {d.get('encoding')!r}, expected base64")
        return float(d["receive_time"]), base64.b64decode(d["data"], validate=True)
    if kind == "scan":
        times = d.get("times")
        rev = RecordedRevolution(float(d["t"]), np.asarray(d["angles"], float), np.asarray(d["ranges"], float),
                                 None if times is None else np.asarray(times, float), np.asarray(d["qualities"], int))
        arrays = [a for a in (rev.angles, rev.ranges, rev.times, rev.quality) if a is not None]
        if any(a.ndim != 1 or a.shape != rev.angles.shape for a in arrays):
            raise ValueError(f"revolution arrays of unequal length {[a.shape for a in arrays]}")
        return rev
    if kind == "control":
        return float(d["left"]), float(d["right"])
    if kind == "goals":
        nodes = tuple(tuple(float(v) for v in node) for node in d["nodes"])
        if not all(len(n) >= 2 and all(map(math.isfinite, n)) for n in nodes):
            raise ValueError(f"goal nodes must be finite (x, y, ...), got {nodes}")
        return nodes
    if kind == "occupancy":
        return int(d["version"]), base64.b64decode(d["data"], validate=True)
    if kind == "tiles":
        return [base64.b64decode(tile["data"], validate=True) for tile in d["tiles"]]
    if kind in ("range_cells", "magnetic_cells"):
        return [(str(c["beacon"]), (int(c["ix"]), int(c["iy"])),
                 CellSums(float(c["w"]), float(c["we"]), float(c["we2"]), int(c["n"]), float(c["t"]), int(c["version"]),
                          *(float(c.get(k, 0.0)) for k in ("wrxx", "wrxy", "wryy"))))
                for c in d["cells"]]
    position, q = d["pose"]["position"], d["pose"]["orientation"]
    return float(position["x"]), float(position["y"]), 2.0 * math.atan2(float(q["z"]), float(q["w"]))


def _compare_estimate(r: _Robot, seq: int, t: float, variant: str, recorded: tuple[float, float, float]) -> None:
    """One recorded filter estimate; the variants of one estimates() call are consecutive, so record(t) once."""
    if not (seq == r.last_estimate_seq + 1 and t == r.last_estimate_t):
        r.agent.record(t)
    r.last_estimate_seq, r.last_estimate_t = seq, t
    dev = r.result.estimates.setdefault(variant, Deviation())
    p = r.agent.bank.pose(t, variant)
    dev.add(p.x - recorded[0], p.y - recorded[1], p.yaw - recorded[2])


def _compare_direct_tracks(path: Path, routes: dict[str, tuple[str, str, str]], robots: dict[str, _Robot]) -> None:
    """GoT fixes and SLAM poses: the recorded tracks against the replayed ones, row by row."""
    for topic, (robot_id, kind, variant) in routes.items():
        if kind != "estimate" or _is_filter(robots, topic, routes):
            continue
        r = robots[robot_id]
        track = r.agent.bank.tracks.get(variant)
        dev = r.result.estimates.setdefault(variant, Deviation())
        rows = [(m.data["t"] if "t" in m.data else m.t, *_parse_pose(path, m)) for m in _messages(path, [topic])]
        mine = track.array() if track is not None else np.zeros((0, 4))
        n = min(len(rows), len(mine))
        dev.unmatched += abs(len(rows) - len(mine))
        for (t, x, y, yaw), (t2, x2, y2, yaw2) in zip(rows[:n], mine[:n]):
            if abs(t - t2) > 1e-6:
                dev.unmatched += 1
                continue
            dev.add(x2 - x, y2 - y, yaw2 - yaw if math.isfinite(yaw2) else None)


def _parse_pose(path: Path, m: RecordedMessage) -> tuple[float, float, float]:
    try:
        return _parse("estimate", {"t": m.t, **m.data})
    except (KeyError, TypeError, ValueError) as exc:
        raise ReplayError(f"{path}: {m.topic} at t={m.t:.3f} s: malformed pose ({exc})") from None
