"""The thesis experiment in the simulator: every robot's agent core on its emulated board, in lockstep.

The lead calibrates its magnetometer, drives its route while mapping (SLAM) and fingerprinting GoT against
its fused pose, then shares its maps over MQTT: the fingerprint, range-error and magnetic tiles and its SLAM
occupancy map. The client's board is powered all along, but its agent is started only once its replicas hold every
map (as a client switched on in a mapped building gets the retained messages at once): it calibrates its
magnetometer and drives its route, planned on the lead's occupancy map, patching each GoT fix.
Everything goes through the real framing, decoding and estimation code; the only shortcut is the clock: in
lockstep the emulated boards tick in sim time, so a message's device time is its measurement time. Boards and
lidars are reached over in-process serial lines (emulator://ROBOT, emulator://ROBOT-lidar: pyserial URLs, see
emulator/inprocess.py): what a step produced is readable when it returns, so one thread and a seed fix the run.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from assistloc_host.agent.config import AgentConfig, NavConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.agent.reference import ReferenceCheckConfig
from assistloc_host.fingerprint.map import FingerprintConfig
from assistloc_host.fingerprint.store import FingerprintStore
from assistloc_host.fleet.broker import EmbeddedBroker
from assistloc_host.fleet.mqtt import BrokerAddress
from assistloc_host.fleet.sharing import FingerprintReplica, ReplicaSubscriber, TilePublisher
from assistloc_host.lidar.driver import RPLidarA1
from assistloc_host.link.serial_link import Link
from assistloc_host.localization import Beacon, BeaconTable, OdometryConfig
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.nav.navigator import BLOCKED, DONE, FAILED
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.ranging.error_map_store import ErrorMapStore
from assistloc_host.sim.runner import Simulation
from assistloc_host.sim.scenario import RobotConfig, Scenario

log = logging.getLogger(__name__)

# The thesis' go_to_point controller and speeds (FACTS §3): lead 0.25 m/s, 0.4 rad/s; client 0.5 m/s, 0.7 rad/s.
# Turning in place at each waypoint keeps the robots on the straight legs the maze routes were laid out for.
ROLE_NAV = {"lead": NavConfig(controller="go_to_point", max_speed=0.25, max_turn_rate=0.4),
            "client": NavConfig(controller="go_to_point", max_speed=0.5, max_turn_rate=0.7)}
# The sim's systematic GoT error varies smoothly (the speed of sound): a wider kernel averages more cells.
FINGERPRINTS = FingerprintConfig(kernel_sigma=0.3, kernel_radius=0.9)
REFERENCE_CHECK = ReferenceCheckConfig()  # the lead's check before it maps (the agent's default)
BLOCKED_GIVE_UP_S = 30.0  # a robot blocked this long (sim time) ends its route as failed
# A route still not done after this many times its nominal time (legs at full speed, a quarter turn per waypoint)
# plus ROUTE_SLACK_S ends as failed: a robot lost in the honest worlds must not hold the run up for ever.
ROUTE_TIME_FACTOR = 3.0  # the thesis client needs about 2.5 x its nominal time (stops, ramps, settling)
ROUTE_SLACK_S = 60.0
CONTROL_PERIOD = 0.05
RECORD_PERIOD = 0.1
REPLICATION_TIMEOUT_S = 20.0  # wall clock


def agent_config(scenario: Scenario, robot: RobotConfig, out_dir: Path) -> AgentConfig:
    """What a robot's agent is configured with: the surveyed beacons, nominal geometry, the start pose."""
    d = robot.drive
    return AgentConfig(
        robot_id=robot.id, role=robot.role, fleet=scenario.name,
        beacons=BeaconTable(Beacon(b.id, b.x, b.y, b.z) for b in scenario.beacons),
        initial_pose=tuple(robot.start), receiver_z=robot.receiver_offset[2], receiver_xy=tuple(robot.receiver_offset[:2]),
        # Every range the receiver reports is used: its own gate (plus the 1 % the speed of sound may add).
        range_gate=(1.0, scenario.got.range_gate[1] * 1.02),
        odometry=OdometryConfig(wheel_radius_left=d.wheel_radius, wheel_radius_right=d.wheel_radius,
                                wheel_base=d.wheel_base, counts_per_rev=robot.counts_per_rev),
        nav=ROLE_NAV[robot.role], fingerprint=FINGERPRINTS, reference_check=REFERENCE_CHECK,
        fingerprint_db=str(out_dir / f"fingerprints-{robot.id}.sqlite"))


@dataclass
class RobotRun:
    """One robot in the experiment: its config, agent, link, lidar and phase times."""

    cfg: RobotConfig
    agent: RobotAgent
    link: Link
    lidar: RPLidarA1 | None
    route: tuple[tuple[float, float], ...]
    t_start: float | None = None  # began driving its route
    t_end: float | None = None  # reached its last waypoint
    active: bool = False  # the agent is fed (the client's starts after the map is shared)
    blocked_since: float | None = None
    next_control: float = 0.0
    next_record: float = 0.0
    commands: int = 0


@dataclass
class ExperimentResult:
    scenario: str
    sim_s: float
    wall_s: float
    robots: dict[str, RobotRun]
    truth: dict[str, object]
    fingerprint_version: int
    notes: list[str] = field(default_factory=list)


class LockstepExperiment:
    """Build with a scenario, `run()` it; the result holds each agent's tracks and the ground truth."""

    def __init__(self, scenario: Scenario, out_dir: str | Path | None = None, *, seed: int | None = None,
                 max_sim_s: float = 900.0, broker_port: int | None = None,
                 progress: Callable[[str], None] | None = None, recorder=None) -> None:
        self.scenario = scenario
        self.out_dir = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="assistloc-sim-"))
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.max_sim_s = max_sim_s
        self.progress = progress
        self.recorder = recorder  # experiment.recording.ExperimentRecorder or None
        self.notes: list[str] = []
        ids = frozenset(r.id for r in scenario.robots)
        self.sim = Simulation(scenario, agents=ids, seed=seed, transport="inprocess", lidar="inprocess",
                              skip_idle=True)
        self.runs: dict[str, RobotRun] = {}
        self.broker: EmbeddedBroker | None = None
        self.publisher: TilePublisher | None = None
        self.subscribers: list[ReplicaSubscriber] = []
        self.replicas: dict[str, FingerprintReplica] = {}
        self.store: FingerprintStore | None = None
        self.range_stores: dict[str, ErrorMapStore] = {}  # robot id -> its range-error map's SQLite file
        self.magnetic_stores: dict[str, ErrorMapStore] = {}  # robot id -> its magnetic map's SQLite file
        self._phase = "lead" if any(r.role == "lead" for r in scenario.robots) else "client"
        self._broker_port = broker_port
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
        # A run starts from no map: fingerprint databases left in the folder by an earlier run would be
        # taken for this run's (a replica refuses tiles older than what it holds).
        for pattern in ("fingerprints-*.sqlite*", "range-errors-*.sqlite*", "magnetic-*.sqlite*",
                        "occupancy-*.sqlite*"):
            for old in self.out_dir.glob(pattern):
                old.unlink()
        paths = self.sim.paths()
        lead_map = None
        for robot in self.scenario.robots:
            cfg = agent_config(self.scenario, robot, self.out_dir)
            fingerprints = None
            if robot.role == "client":
                replica = FingerprintReplica(cfg.fingerprint_db, cfg.fingerprint)
                self.replicas[robot.id] = replica
                fingerprints = replica
            self.range_stores[robot.id] = ErrorMapStore(self.out_dir / f"range-errors-{robot.id}.sqlite")
            self.magnetic_stores[robot.id] = ErrorMapStore(self.out_dir / f"magnetic-{robot.id}.sqlite",
                                                           kind=MagneticMap)
            agent = RobotAgent(cfg, fingerprints, RangeErrorMap(self.range_stores[robot.id].config),
                               MagneticMap(self.magnetic_stores[robot.id].config))
            if robot.role == "lead":
                lead_map = agent.fingerprints
                self.store = FingerprintStore(cfg.fingerprint_db, cfg.fingerprint)
            link = Link.open(paths[robot.id]["device"], threaded=False, handshake=False, ping_interval=None,
                             time_source=lambda: self.sim.t)
            lidar = None
            if paths[robot.id]["lidar"]:
                lidar = RPLidarA1(paths[robot.id]["lidar"], read_timeout=0.0, clock=lambda: self.sim.t)
                lidar.open()  # the line carries no DTR: the emulated motor spins from the start
                lidar.start_scan()
            # Opening the port discarded the boot HELLO, as opening a real one does: the run starts from the
            # first step's bytes.
            self.runs[robot.id] = RobotRun(robot, agent, link, lidar, robot.route.waypoints,
                                           active=robot.role == "lead")
        port = self._broker_port or _free_port()
        self.broker = EmbeddedBroker("127.0.0.1", port).start()
        address = BrokerAddress("127.0.0.1", port)
        fleet = self.scenario.name
        if lead_map is not None:
            self.publisher = TilePublisher(lead_map, fleet, address, client_id="lead")
        for rid, replica in self.replicas.items():
            self.subscribers.append(ReplicaSubscriber(replica, fleet, address, client_id=rid))
        self.sim.add_consumer(self._consume)

    # ------------------------------------------------------------------ the lockstep consumer
    def _consume(self, t: float) -> None:
        rec = self.recorder
        for rid, run in self.runs.items():
            agent = run.agent
            messages = run.link.poll()
            if not run.active:
                # The agent is not running yet: what the board says is not heard.
                if self._phase == "client":
                    run.active = True
                    self._say(f"t={t:6.1f} s  {rid}: agent started")
                continue
            for msg in messages:
                tm = msg.t_device if msg.t_device is not None else t
                agent.on_message(tm, msg)
                if rec is not None:
                    rec.device(rid, tm, msg)
            if run.lidar is not None:
                for rev in run.lidar.poll():
                    agent.on_scan(rev.end_time, rev)
                    if rec is not None:
                        rec.scan(rid, rev.end_time, rev)
            if t >= run.next_control:
                run.next_control = t + CONTROL_PERIOD
                self._phase_step(run, t)
                cmd = agent.control(t)
                run.link.send("CMD_WHEELS", left=cmd.left, right=cmd.right, timeout_ms=cmd.timeout_s)
                run.commands += 1
                if rec is not None:
                    rec.control(rid, t, cmd)
            if t >= run.next_record and agent.ready:
                run.next_record = t + RECORD_PERIOD
                agent.record(t)
                if rec is not None:
                    rec.estimates(rid, t, agent)

    def _phase_step(self, run: RobotRun, t: float) -> None:
        agent = run.agent
        nav = agent.navigator
        if run.t_start is None:
            if agent.ready and (run.cfg.role == "lead" or self._phase == "client"):
                agent.set_goals(run.route)
                run.t_start = t
                if self.recorder is not None:
                    self.recorder.goals(run.cfg.id, t, run.route)
                self._say(f"t={t:6.1f} s  {run.cfg.id}: driving {len(run.route)} waypoints")
        elif run.t_end is None:
            state = nav.progress.state
            run.blocked_since = (run.blocked_since or t) if state == BLOCKED else None
            gave_up = run.blocked_since is not None and t - run.blocked_since >= BLOCKED_GIVE_UP_S
            shift_over = t - run.t_start >= run.cfg.route.work_time and not gave_up and state != FAILED
            late = (not shift_over and state not in (DONE, FAILED)
                    and t - run.t_start > ROUTE_TIME_FACTOR * nominal_route_time(run) + ROUTE_SLACK_S)
            if state not in (DONE, FAILED) and not gave_up and not shift_over and not late:
                return
            run.t_end = t
            if shift_over:
                state = DONE  # worked its loops for the scenario's work_time
            if state != DONE:
                why = "out of time" if late else (nav.progress.error or state)
                # the navigator's watchdog words it "made no progress for N s at (x, y) (...)"
                who = f"robot {run.cfg.id}" if why.startswith("made no progress") else \
                    f"{run.cfg.id} did not finish its route:"
                self.notes.append(f"{who} {why} at node {nav.progress.node_index} of {len(run.route)}")
            self._say(f"t={t:6.1f} s  {run.cfg.id}: route {'done' if state == DONE else 'failed'}"
                      + (f" ({nav.progress.error})" if nav.progress.error else ""))
            if run.cfg.role == "lead":
                self._share_fingerprints()
                self._phase = "client"
                # The lead has mapped and shared: it parks, and its lidar stops (no one uses its SLAM any more).
                if run.cfg.id in self.sim.lidars:
                    self.sim.lidars[run.cfg.id].device.set_motor(False, t)

    def _share_range_map(self, lead: RobotRun) -> None:
        """The lead's range-error map and its magnetic map, each into its SQLite store and out as retained tiles
        on the fleet's broker, into every client's replica (its agent's map and its SQLite store), as the
        fingerprint tiles go; waits (wall clock) until every replica holds every tile."""
        from assistloc_host.fleet.range_sharing import MagneticReplica, MagneticTiles, RangeErrorReplica, RangeTiles

        t0 = time.perf_counter()
        placed = lead.agent.place_on_optimised_trajectory()  # FingerprintConfig.reference_optimised; else 0
        if placed:
            self._say(f"range-error map rebuilt from {placed} pings on the optimised trajectory "
                      f"({time.perf_counter() - t0:.2f} s)")
        self._share_cell_map(lead, "range", "range-error map", self.range_stores, RangeTiles, RangeErrorReplica,
                             lambda agent: agent.range_map, "range_cells")
        self._share_cell_map(lead, "magnetic", "magnetic map", self.magnetic_stores, MagneticTiles,
                             MagneticReplica, lambda agent: agent.magnetic_map, "magnetic_cells")

    def _share_cell_map(self, lead: RobotRun, tag: str, label: str, stores: dict[str, ErrorMapStore], channel,
                        replica_class, of_agent: Callable, record_hook: str) -> None:
        """One cell-GP map of the lead's: stored, recorded (record_hook), published as `channel`, replicated."""
        emap = of_agent(lead.agent)
        stores[lead.cfg.id].sync(emap)
        record = getattr(self.recorder, record_hook, None)  # a watching sink may take no map
        if record is not None:
            record(lead.cfg.id, self.sim.t, emap)
        replicas = {rid: replica_class(stores[rid], of_agent(run.agent))
                    for rid, run in self.runs.items() if run.cfg.role == "client"}
        if not replicas or self.broker is None:
            return
        tiles = {k: emap.tile_version(k) for k in emap.tiles()}
        self._replicate(lead, emap, channel, replicas, tag, label, tiles)
        cells = sum(len(c) for c in emap.cells.values())
        self._say(f"{label} shared: {len(emap.cells)} channels, {len(tiles)} tiles, {cells} cells")

    def _replicate(self, lead: RobotRun, source, channel, replicas: dict, tag: str, label: str,
                   tiles: dict) -> None:
        """Publish `source` as `channel` on the fleet's broker and wait (wall clock) until every replica holds
        every tile at its version; then flush the replicas on this thread (the one that reads the clients' maps)."""
        address, fleet = BrokerAddress(self.broker.host, self.broker.port), self.scenario.name
        publisher = TilePublisher(source, fleet, address, client_id=f"{lead.cfg.id}-{tag}", channel=channel)
        shells = [publisher] + [ReplicaSubscriber(rep, fleet, address, client_id=f"{rid}-{tag}")
                                for rid, rep in replicas.items()]
        deadline = time.monotonic() + REPLICATION_TIMEOUT_S
        try:
            while not publisher.connected.is_set() and time.monotonic() < deadline:
                time.sleep(0.01)
            publisher.publish_changed()
            while not all(rep.tile_version(k) >= v for rep in replicas.values() for k, v in tiles.items()):
                if time.monotonic() >= deadline:
                    self.notes.append(f"{label} replication timed out: the client drove with a partial map")
                    self._say(self.notes[-1])
                    break
                time.sleep(0.01)
        finally:
            for shell in shells:
                shell.close()
        for rep in replicas.values():
            rep.flush()

    def _share_occupancy(self, lead: RobotRun) -> None:
        """The lead's SLAM map as the fleet's occupancy message: stored, published retained, received into every
        client's replica (SQLite) and handed to its navigator, which plans its route on it."""
        from assistloc_host.fleet.occupancy_sharing import OccupancyChannel, OccupancyReplica, SharedOccupancy
        from assistloc_host.nav.occupancy_store import OccupancyStore

        omap = lead.agent.occupancy_map()
        clients = [rid for rid, run in self.runs.items() if run.cfg.role == "client"]
        if omap is None or not clients or self.broker is None:
            return
        store = OccupancyStore(self.out_dir / f"occupancy-{lead.cfg.id}.sqlite")
        replicas = {rid: OccupancyReplica.open(self.out_dir / f"occupancy-{rid}.sqlite") for rid in clients}
        try:
            shared = SharedOccupancy(store)
            shared.offer(omap)
            self._replicate(lead, shared, OccupancyChannel, replicas, "occupancy", "occupancy map",
                            {k: shared.tile_version(k) for k in shared.tiles()})
            record = getattr(self.recorder, "occupancy", None)  # a watching sink may take no map
            for rid, rep in replicas.items():
                received = rep.take_new()
                if received is not None:
                    if record is not None:
                        record(rid, self.sim.t, rep.version, rep.payload)
                    self.runs[rid].agent.use_map(received)
        finally:
            for rep in replicas.values():
                rep.close()
            store.close()
        rows, cols = omap.shape
        self._say(f"occupancy map shared: v{shared.version}, {cols}x{rows} cells of {omap.resolution} m, "
                  f"{len(shared.payload)} bytes")

    def _share_fingerprints(self) -> None:
        """Persist the lead's maps, publish the fix map's tiles and wait (wall clock) until every replica holds
        them."""
        lead = next(r for r in self.runs.values() if r.cfg.role == "lead")
        self._share_range_map(lead)
        self._share_occupancy(lead)
        fmap = lead.agent.fingerprints
        if self.store is not None:
            self.store.sync(fmap)
        if self.publisher is None:
            return
        deadline = time.monotonic() + REPLICATION_TIMEOUT_S
        while not self.publisher.connected.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        self.publisher.publish_changed()
        if self.recorder is not None:
            self.recorder.tiles(lead.cfg.id, self.sim.t, fmap)
        tiles = {k: fmap.tile_version(k) for k in fmap.tiles()}
        while time.monotonic() < deadline:
            if all(rep.tile_version(k) >= v for rep in self.replicas.values() for k, v in tiles.items()):
                self._say(f"fingerprint map shared: {len(tiles)} tiles, {len(fmap.cells())} cells")
                return
            time.sleep(0.01)
        self.notes.append("fingerprint replication timed out: the client drove with a partial map")
        self._say(self.notes[-1])

    def _say(self, text: str) -> None:
        log.info("%s", text)
        if self.progress is not None:
            self.progress(text)

    # ------------------------------------------------------------------ run
    def done(self) -> bool:
        return all(r.t_end is not None for r in self.runs.values())

    def run(self, tick: Callable[[float], None] | None = None) -> ExperimentResult:
        wall0 = time.monotonic()
        next_tick = 0.0
        while not self.done() and self.sim.t < self.max_sim_s:
            self.sim.step()
            if tick is not None and self.sim.t >= next_tick:
                next_tick = self.sim.t + 5.0
                tick(self.sim.t)
        if not self.done():
            self.notes.append(f"stopped at the {self.max_sim_s:.0f} s sim-time limit before every route ended")
        for run in self.runs.values():
            run.t_end = run.t_end if run.t_end is not None else self.sim.t
        wall = time.monotonic() - wall0
        truth = {rid: self.sim.truth.pose_array(rid) for rid in self.runs}
        if self.recorder is not None:
            for rid, rows in truth.items():
                self.recorder.truth(rid, rows)
        lead = [r for r in self.runs.values() if r.cfg.role == "lead"]
        version = lead[0].agent.fingerprints.version if lead else 0
        return ExperimentResult(self.scenario.name, self.sim.t, wall, self.runs, truth, version, list(self.notes))

    def close(self) -> None:
        for run in self.runs.values():
            try:
                run.link.send("STOP", latch=1)
            except Exception:  # the board may already be gone; closing must go on
                log.debug("STOP to %s failed", run.cfg.id, exc_info=True)
            run.link.close()
            if run.lidar is not None:
                run.lidar.close()
        for sub in self.subscribers:
            sub.close()
        if self.publisher is not None:
            self.publisher.close()
        for rep in self.replicas.values():
            rep.close()
        if self.store is not None:
            self.store.close()
        for store in (*self.range_stores.values(), *self.magnetic_stores.values()):
            store.close()
        if self.broker is not None:
            self.broker.stop()
        self.sim.close()

    def __enter__(self) -> "LockstepExperiment":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def nominal_route_time(run: RobotRun) -> float:
    """Seconds the route takes at the role's speeds: every leg at full speed, a quarter turn in place per waypoint."""
    nav = ROLE_NAV[run.cfg.role]
    pts = [run.cfg.start[:2]] + list(run.route)
    length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
    return length / nav.max_speed + len(run.route) * math.pi / 2 / nav.max_turn_rate


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
