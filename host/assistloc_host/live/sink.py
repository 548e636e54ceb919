"""The live view of a run: the experiment hooks (as the recorder gets them) and the simulator's steps, published.

`LiveSink` takes the same hook calls as `ExperimentRecorder` (pass both through `experiment.sinks.FanOut`), builds
the same messages (experiment/messages.py) and adds what only a watcher needs: the tracks so far, the SLAM and
fingerprint maps as grids, the frame transforms, the 3D scene, the VDA 5050 state and the event log. Every robot
that calls a hook is shown; nothing assumes how many there are or which roles they have.

Rates are chosen for watching, not for replay: estimates and transforms at the agents' record rate (10 Hz),
scene and ground truth at 10 Hz sim time, maps, tracks and VDA 5050 state at 1 Hz. Whatever is big is copied in
the run thread (a memcpy) and turned into a message in the publisher thread.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Mapping, Sequence

import numpy as np

from assistloc_host.agent.core import RobotAgent, WheelCommand
from assistloc_host.agent.estimators import FUSION_SENSORS, ROLE_VARIANTS
from assistloc_host.experiment import messages as M
from assistloc_host.fingerprint import FingerprintMap
from assistloc_host.link.codec import Message
from assistloc_host.record import catalog as T
from assistloc_host.record import schemas as S

from .server import LiveServer

log = logging.getLogger(__name__)

SCENE_PERIOD = 0.1  # s (sim or agent time)
SLOW_PERIOD = 1.0  # s: fingerprint map, VDA 5050 state, counters
# Tracks and the SLAM map are the big messages (a track is re-sent whole; the map is ~0.5 MB of JSON at 300x300
# cells): every 2 s, tracks thinned to TRACK_POSES, is what keeps --live within its overhead budget.
MAP_PERIOD = 2.0  # s: SLAM map, tracks
TRACK_POSES = 500
TRACKED = ("slam",)  # besides the filters: the sensor outputs whose track is a path, not a scatter
WORLD_PERIOD = 2.0  # s: the static scene, again for viewers that joined late


def robot_topics(robot: str, role: str, lidar: bool = True) -> list[tuple[str, str]]:
    """The live topics of one robot (so that they are advertised before its first message)."""
    variants = ROLE_VARIANTS.get(role, ())
    out = [(T.estimate_topic(robot, v), "foxglove.PoseInFrame") for v in variants]
    out += [(T.track_topic(robot, v), "foxglove.PosesInFrame") for v in variants if v in TRACKED or v in FUSION_SENSORS]
    out += [(T.control_topic(robot), "assistloc.WheelCommand"), (T.goals_topic(robot), "foxglove.PosesInFrame"),
            (T.truth_topic(robot), "foxglove.PoseInFrame"), (T.fingerprint_grid_topic(robot), "foxglove.Grid"),
            (T.vda_state_topic(robot), "assistloc.Json")]
    if lidar:
        out.append((T.scan_topic(robot), "foxglove.LaserScan"))
    if role == "lead":
        out.append((T.map_topic(robot), "foxglove.Grid"))
    return out


FLEET_TOPICS = [(T.WORLD_TOPIC, "foxglove.SceneUpdate"), (T.ROBOTS_TOPIC, "foxglove.SceneUpdate"),
                (T.TF_TOPIC, "foxglove.FrameTransforms"), (T.LOG_TOPIC, "foxglove.Log"),
                (T.STATS_TOPIC, "assistloc.Json"), (T.TILES_TOPIC, "assistloc.FingerprintTiles"),
                (T.CELLS_TOPIC, "assistloc.FingerprintUpdate")]


def sink_topics(scenario=None) -> list[tuple[str, str]]:
    """Every topic a LiveSink for this scenario publishes (fleet-wide, then each scenario robot's)."""
    out = list(FLEET_TOPICS)
    if scenario is not None:
        for r in scenario.robots:
            out += robot_topics(r.id, r.role, lidar="lidar" in r.sensors)
    return out


def _guarded(hook):
    """The live view must never take a run down: a hook that fails is counted (and logged thrice), not raised."""
    @functools.wraps(hook)
    def call(self, *args, **kwargs):
        try:
            hook(self, *args, **kwargs)
        except Exception:
            self.server.stats.errors += 1
            if self.server.stats.errors <= 3:
                log.exception("live: %s failed; the run goes on", hook.__name__)
    return call


class _Robot:
    """What the sink remembers per robot between hook calls."""

    def __init__(self) -> None:
        self.agent: RobotAgent | None = None
        self.fixes_sent: dict[str, int] = {}  # sensor-output track rows published so far
        self.next_tf = 0.0
        self.next_slow = 0.0
        self.next_map = 0.0
        self.map_version = -1
        self.fingerprint_version = -1
        self.estimate: tuple[float, float, float] | None = None


class LiveSink:
    """Experiment hooks -> live topics. scenario: draws the world and beacons and lets the simulator show ground
    truth (`watch`); vda: robot id -> the Vda5050Agent whose state to show (the agent shell's); without one a
    robot's state is made here from its driving estimate, with no order."""

    def __init__(self, server: LiveServer, scenario=None, vda: Mapping[str, object] | None = None) -> None:
        self.server = server
        self.scenario = scenario
        self._robots: dict[str, _Robot] = {}
        self._vda = dict(vda or {})
        self._own_vda: set[str] = set()
        self._vda_schemas = None
        self._next_scene = self._next_world = self._next_stats = 0.0
        self._world_joined = 0
        self._t = 0.0
        server.advertise(sink_topics(scenario))

    def show_vda(self, robot_id: str, vda) -> None:
        """Show this Vda5050Agent's state for the robot (the one that talks to the fleet manager)."""
        self._vda[robot_id] = vda
        self._own_vda.discard(robot_id)

    def _robot(self, robot_id: str) -> _Robot:
        r = self._robots.get(robot_id)
        if r is None:
            r = self._robots[robot_id] = _Robot()
        return r

    def _send(self, out: M.Out | None) -> None:
        if out is not None:
            self.server.publish(*out)

    def _lazy(self, topic: str, t: float, schema: str, build) -> None:
        """Publish build() (a tuple from experiment.messages) built in the publisher thread."""
        if self.server.wants(topic):
            self.server.publish(topic, t, lambda: (build() or (None, None, None))[2], schema)

    # ------------------------------------------------------------------ experiment hooks
    def device(self, robot_id: str, t: float, msg: Message) -> None:
        """Device frames are replay inputs, not shown live."""

    @_guarded
    def scan(self, robot_id: str, t: float, rev) -> None:
        topic = T.scan_topic(robot_id)
        if self.server.wants(topic):
            copy = _Revolution(np.array(rev.angles, float), np.array(rev.ranges, float))
            self._lazy(topic, t, "foxglove.LaserScan", lambda: M.scan(robot_id, t, copy, revolution=False)[0])

    @_guarded
    def control(self, robot_id: str, t: float, cmd: WheelCommand) -> None:
        if self.server.wants(T.control_topic(robot_id)):
            self._send(M.control(robot_id, t, cmd))

    @_guarded
    def goals(self, robot_id: str, t: float, nodes: Sequence[Sequence[float]]) -> None:
        self._send(M.goals(robot_id, t, nodes))

    @_guarded
    def tiles(self, lead_id: str, t: float, fmap: FingerprintMap) -> None:
        for out in M.tiles(lead_id, t, fmap):
            self._send(out)

    @_guarded
    def estimates(self, robot_id: str, t: float, agent: RobotAgent) -> None:
        """Called at the agent's record rate: its estimates, new GoT/SLAM fixes; transforms and maps at their rates."""
        self._t = max(self._t, t)
        r = self._robot(robot_id)
        r.agent = agent
        for out in M.estimates(robot_id, t, agent):
            self._send(out)
        for variant, track in agent.bank.tracks.items():
            if variant in agent.bank.filters:
                continue
            start = r.fixes_sent.get(variant, 0)
            rows = track.since(start)
            r.fixes_sent[variant] = track.added
            topic = T.estimate_topic(robot_id, variant)
            if rows and self.server.wants(topic):
                for tt, x, y, yaw in rows:
                    self._send(M.direct_fix(robot_id, variant, tt, x, y, yaw))
        p = agent.pose(t)
        r.estimate = (p.x, p.y, p.yaw)
        if t >= r.next_tf:
            r.next_tf = t + SCENE_PERIOD
            odom = agent.odom_pose
            laser = agent.cfg.slam.laser_pose
            self._send(M.transforms(robot_id, t, r.estimate, None if odom is None else tuple(odom), laser))
        if t >= r.next_slow:
            r.next_slow = t + SLOW_PERIOD
            self._slow(robot_id, r, t)
        if t >= r.next_map:
            r.next_map = t + MAP_PERIOD
            self._big(robot_id, r, t)
        if self.scenario is None:  # no simulator: the scene is the estimates alone
            self._scene(t, {})
        self._stats(t)

    def truth(self, robot_id: str, rows: np.ndarray) -> None:
        """The whole ground truth at the end of a run: shown live already (`watch`)."""

    # ------------------------------------------------------------------ simulator and log
    def watch(self, sim) -> None:
        """Show the simulator's ground truth and scene as it steps (a consumer after the experiment's)."""
        sim.add_consumer(lambda t: self.sim_step(t, sim))

    @_guarded
    def sim_step(self, t: float, sim) -> None:
        self._t = max(self._t, t)
        if t < self._next_scene:
            return
        truth = {rid: tuple(robot.pose) for rid, robot in sim.robots.items()}
        for rid, (x, y, yaw) in truth.items():
            if self.server.wants(T.truth_topic(rid)):
                self._send(M.truth(rid, t, x, y, yaw))
        self._scene(t, truth)
        self._stats(t)

    def _scene(self, t: float, truth: Mapping[str, tuple[float, float, float]]) -> None:
        if t < self._next_scene:
            return
        self._next_scene = t + SCENE_PERIOD
        if self.server.wants(T.ROBOTS_TOPIC):
            est = {rid: r.estimate for rid, r in self._robots.items() if r.estimate is not None}
            self._send(M.robots_scene(t, truth, est))
        self._world(t)

    def _world(self, t: float) -> None:
        """The static scene at once for a viewer that just subscribed (its outbox is still empty then), and again
        every WORLD_PERIOD in case a slow viewer's outbox dropped it."""
        joined = self.server.joined(T.WORLD_TOPIC)
        if (self.scenario is not None and self.server.wants(T.WORLD_TOPIC)
                and (t >= self._next_world or joined > self._world_joined)):
            self._next_world, self._world_joined = t + WORLD_PERIOD, joined
            self._send(M.world_scene(t, self.scenario))

    @_guarded
    def event(self, text: str, level: str = "INFO", name: str = "assistloc", t: float | None = None) -> None:
        """One line for the Log panel at time t (default: the latest run time seen)."""
        if self.server.wants(T.LOG_TOPIC):
            when = self._t if t is None else t
            self.server.publish(T.LOG_TOPIC, when, S.log_message(when, level, text, name), "foxglove.Log")

    def _stats(self, t: float) -> None:
        if t >= self._next_stats:
            self._next_stats = t + SLOW_PERIOD
            if self.server.wants(T.STATS_TOPIC):
                self.server.publish(T.STATS_TOPIC, t, {"t": t, **self.server.snapshot()}, "assistloc.Json")

    # ------------------------------------------------------------------ slow topics
    def _big(self, robot_id: str, r: _Robot, t: float) -> None:
        """The tracks of the filters and of SLAM (a GoT fix track is a scatter: its fixes are shown one by one),
        and the SLAM map when it changed."""
        agent = r.agent
        for variant, track in agent.bank.tracks.items():
            topic = T.track_topic(robot_id, variant)
            if (variant in agent.bank.filters or variant in TRACKED) and self.server.wants(topic):
                rows = track.since(0)
                self._lazy(topic, t, "foxglove.PosesInFrame",
                           lambda v=variant, rows=rows: M.track(robot_id, v, t, rows, max_poses=TRACK_POSES))
        slam = agent.slam
        if slam is not None and slam.grid.version != r.map_version and self.server.wants(T.map_topic(robot_id)):
            r.map_version = slam.grid.version
            g = slam.grid
            lo, res, origin = g.logodds.copy(), g.resolution, tuple(g.origin)
            self._lazy(T.map_topic(robot_id), t, "foxglove.Grid", lambda: M.slam_map(robot_id, t, lo, res, origin))

    def _slow(self, robot_id: str, r: _Robot, t: float) -> None:
        agent = r.agent
        # A client's replica wraps its map (and is filled from the MQTT thread: a copy that changed while being
        # read is tried again next time).
        fmap = getattr(agent.fingerprints, "map", agent.fingerprints)
        topic = T.fingerprint_grid_topic(robot_id)
        if fmap.version != r.fingerprint_version and self.server.wants(topic):
            try:
                self._send(M.fingerprint_grid(robot_id, t, fmap))
                r.fingerprint_version = fmap.version
            except RuntimeError:
                pass
        self._vda_state(robot_id, agent, t)

    def _vda_state(self, robot_id: str, agent: RobotAgent, t: float) -> None:
        topic = T.vda_state_topic(robot_id)
        if not self.server.wants(topic):
            return
        vda = self._vda.get(robot_id)
        if vda is None:
            vda = self._vda[robot_id] = self._make_vda(robot_id, agent)
            if vda is None:
                return
            self._own_vda.add(robot_id)
        if robot_id in self._own_vda:
            from assistloc_host.agent.orders import robot_status

            vda.update_robot(t, robot_status(agent, t))
        self.server.publish(topic, t, {"manufacturer": vda.manufacturer, "serialNumber": vda.serial_number,
                                       **json.loads(json.dumps(vda.state_body()))}, "assistloc.Json")

    def _make_vda(self, robot_id: str, agent: RobotAgent):
        from assistloc_host.fleet.vda5050.agent import Vda5050Agent
        from assistloc_host.fleet.vda5050.schemas import Vda5050Schemas

        try:
            if self._vda_schemas is None:
                self._vda_schemas = Vda5050Schemas()
        except (OSError, ValueError, KeyError) as exc:
            log.warning("live: no VDA 5050 state (schemas not found: %s)", exc)
            self._vda_schemas = False
        if not self._vda_schemas:
            return None
        return Vda5050Agent("assistloc", robot_id, agent.cfg.fleet, self._vda_schemas)

    # ------------------------------------------------------------------ end
    @_guarded
    def finish(self) -> None:
        """The last maps and tracks, whatever their period: a viewer ends with the run's final state."""
        for rid, r in self._robots.items():
            if r.agent is not None:
                r.map_version = r.fingerprint_version = -1
                self._slow(rid, r, self._t)
                self._big(rid, r, self._t)
        self._next_stats = 0.0
        self._stats(self._t)
        # a short run can end before the scene loop saw a late viewer's subscription
        self._next_world = 0.0
        self._world(self._t)


class _Revolution:
    def __init__(self, angles: np.ndarray, ranges: np.ndarray) -> None:
        self.angles, self.ranges = angles, ranges


class LiveLogHandler(logging.Handler):
    """Python log records (INFO and up by default) to the live Log panel, stamped with the run's clock."""

    def __init__(self, sink: LiveSink, clock, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.sink, self.clock = sink, clock

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.sink.event(record.getMessage(), record.levelname, record.name, t=self.clock())
        except Exception:  # the live view must never break logging
            self.handleError(record)
