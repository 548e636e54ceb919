"""Recording an experiment run to MCAP: every input of every agent, in processing order, plus what came out.

`ExperimentRecorder` implements the hooks `LockstepExperiment` calls. Inputs (device frames, lidar revolutions,
control ticks, goals, fingerprint tiles) and the filter estimates carry `seq`, the write order, and `t`, the exact
time the agent was given; `assistloc_host.experiment.replay` feeds them back in `seq` order and compares. The
topics and schemas are listed in docs/recording.md (record/catalog.py; the messages are built in
experiment/messages.py, as the live server's are).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np

import assistloc_host
import assistloc_protocol
from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import RobotAgent, WheelCommand
from assistloc_host.experiment import messages as M
from assistloc_host.fingerprint import FingerprintMap
from assistloc_host.link.codec import Message, ProtocolError
from assistloc_host.record import Recorder
from assistloc_host.record.catalog import (CELLS_TOPIC, MAGNETIC_CELLS_TOPIC, RANGE_CELLS_TOPIC,  # noqa: F401
                                          TILES_TOPIC,
                                          control_topic, device_topic, estimate_topic, goals_topic,
                                          received_occupancy_topic, revolution_topic, scan_topic, truth_topic)

log = logging.getLogger(__name__)

FORMAT = "assistloc-experiment/1"
RUN_METADATA = "assistloc.run"
CONFIG_METADATA = "assistloc.agent_config."  # + robot id
# Agent settings that say where I/O goes, not how it estimates: left out of the recorded configuration.
IO_FIELDS = frozenset({"device", "lidar", "fingerprint_db", "broker", "record"})
def config_fields(cfg: AgentConfig) -> dict[str, str]:
    """The agent configuration as field name -> repr, without the I/O settings (compared on replay)."""
    return {f.name: repr(getattr(cfg, f.name)) for f in fields(cfg) if f.name not in IO_FIELDS}


def source_digest() -> str:
    """SHA-256 (16 hex digits) of the host and protocol packages' Python sources: the code that made a run."""
    h = hashlib.sha256()
    for package in (assistloc_host, assistloc_protocol):
        root = Path(package.__file__).parent
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


class ExperimentRecorder:
    """MCAP recorder of one experiment run; pass it as `LockstepExperiment(..., recorder=...)`, close it after.

    scenario_name: what `load_scenario` takes to give this scenario back (a built-in name, or the TOML path of
    a scenario file), so that replay can rebuild the agents.
    """

    def __init__(self, path: str | Path, scenario_name: str, seed: int | None = None,
                 compression: str = "zstd") -> None:
        self.path = Path(path)
        self.scenario_name = scenario_name
        self.seed = seed
        self._source = source_digest()  # now, close to when the code was imported
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = Recorder(self.path, compression=compression)
        self._seq = 0
        self._agents: dict[str, RobotAgent] = {}
        self._robots: set[str] = set()
        self._last_t = 0.0  # the latest estimate time: the final maps are stamped with it
        self.unencodable = 0  # device messages the codec refused to re-encode (not recorded)

    # ------------------------------------------------------------------ hooks
    def device(self, robot_id: str, t: float, msg: Message) -> None:
        """One device message as the agent got it, re-encoded: the wire is integers, so these are its bytes."""
        try:
            out = M.device(robot_id, t, msg)
        except ProtocolError as exc:
            self.unencodable += 1
            log.warning("%s: %s message not recorded: %s", robot_id, msg.name, exc)
            return
        self._robots.add(robot_id)
        self._replayable(*out)

    def scan(self, robot_id: str, t: float, rev) -> None:
        """One lidar revolution: its angles, ranges and point times (any object carrying them)."""
        revolution, display = M.scan(robot_id, t, rev)
        self._robots.add(robot_id)
        self._replayable(*revolution)
        self._rec.write(*display)

    def control(self, robot_id: str, t: float, cmd: WheelCommand) -> None:
        self._replayable(*M.control(robot_id, t, cmd))

    def goals(self, robot_id: str, t: float, nodes: Sequence[Sequence[float]]) -> None:
        self._replayable(*M.goals(robot_id, t, nodes))

    def tiles(self, lead_id: str, t: float, fmap: FingerprintMap) -> None:
        """Every tile of the lead's map as shared; each cell's mean error too, for a heat map in Foxglove."""
        shared, *cells = M.tiles(lead_id, t, fmap)
        self._replayable(*shared)
        for out in cells:
            self._rec.write(*out)

    def range_cells(self, lead_id: str, t: float, emap) -> None:
        """Every cell of the lead's range-error map as shared (replay installs them in the clients' maps)."""
        self._replayable(*M.range_cells(lead_id, t, emap))

    def magnetic_cells(self, lead_id: str, t: float, mmap) -> None:
        """Every cell of the lead's magnetic map as shared (replay installs them in the clients' maps)."""
        self._replayable(*M.range_cells(lead_id, t, mmap, MAGNETIC_CELLS_TOPIC))

    def occupancy(self, robot_id: str, t: float, version: int, payload: bytes) -> None:
        """The occupancy map message a client's agent was handed, its bytes as received (replay hands it over)."""
        self._replayable(*M.received_occupancy(robot_id, t, version, payload))

    def estimates(self, robot_id: str, t: float, agent: RobotAgent) -> None:
        """Every filter variant's pose and (x, y, yaw) covariance at t, as the agent just recorded them."""
        self._agents.setdefault(robot_id, agent)
        self._last_t = max(self._last_t, t)
        for out in M.estimates(robot_id, t, agent):
            self._replayable(*out)
        # The frames, so that Foxglove places the scan as the live view does (not replayed).
        p, odom = agent.pose(t), agent.odom_pose
        self._rec.write(*M.transforms(robot_id, t, (p.x, p.y, p.yaw), None if odom is None else tuple(odom),
                                      agent.cfg.slam.laser_pose))

    def truth(self, robot_id: str, rows: np.ndarray) -> None:
        """Ground-truth rows t, x, y, yaw (simulation)."""
        for t, x, y, yaw in np.asarray(rows, float).reshape(-1, 4):
            self._rec.write(*M.truth(robot_id, t, x, y, yaw))

    # ------------------------------------------------------------------ writing
    def _replayable(self, topic: str, t: float, msg: dict, schema: str) -> None:
        msg["t"] = float(t)
        msg["seq"] = self._seq
        self._rec.write(topic, t, msg, schema)
        self._seq += 1

    def _direct_tracks(self) -> None:
        """The sensor-output variants (GoT fixes, SLAM poses): whole tracks, once, at the end (no seq)."""
        for robot_id, agent in self._agents.items():
            for topic, t, msg, schema in M.direct_fixes(robot_id, agent):
                msg["t"] = t
                self._rec.write(topic, t, msg, schema)

    def _final_maps(self) -> None:
        """Each agent's SLAM map and fingerprint map as they ended, as grids (the live view's topics)."""
        for robot_id, agent in self._agents.items():
            t = self._last_t
            if agent.slam is not None:
                g = agent.slam.grid
                self._rec.write(*M.slam_map(robot_id, t, g.logodds, g.resolution, tuple(g.origin)))
            grid = M.fingerprint_grid(robot_id, t, getattr(agent.fingerprints, "map", agent.fingerprints))
            if grid is not None:
                self._rec.write(*grid)

    def close(self) -> None:
        """Write the sensor-output tracks and the run metadata, then the MCAP summary."""
        if self._rec is None:
            return
        try:
            self._direct_tracks()
            self._final_maps()
            robots = {rid: a.role for rid, a in self._agents.items()}
            self._rec.add_metadata(RUN_METADATA, {
                "format": FORMAT, "scenario": self.scenario_name, "seed": json.dumps(self.seed),
                "robots": json.dumps(sorted(self._robots | set(robots))), "roles": json.dumps(robots),
                "events": str(self._seq), "unencodable_frames": str(self.unencodable), "source": self._source})
            for rid, agent in self._agents.items():
                self._rec.add_metadata(CONFIG_METADATA + rid, config_fields(agent.cfg))
        finally:
            self._rec.close()
            self._rec = None

    def __enter__(self) -> "ExperimentRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
