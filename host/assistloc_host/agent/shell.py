"""The imperative shell of `assistloc agent`: a real board, lidar and broker around the RobotAgent core."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.agent.orders import GoalTracker, apply_init_position, robot_status, vda_agent
from assistloc_host.fingerprint.store import FingerprintStore
from assistloc_host.fleet.broker import EmbeddedBroker
from assistloc_host.fleet.mqtt import BrokerAddress
from assistloc_host.fleet.occupancy_sharing import OccupancyChannel, OccupancyReplica, SharedOccupancy
from assistloc_host.fleet.range_sharing import MagneticReplica, MagneticTiles, RangeErrorReplica, RangeTiles
from assistloc_host.fleet.sharing import FingerprintReplica, FingerprintTiles, ReplicaSubscriber, TilePublisher
from assistloc_host.fleet.vda5050.client import Vda5050Client
from assistloc_host.lidar.driver import RPLidarA1
from assistloc_host.link.serial_link import Link
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.nav.occupancy_store import OccupancyStore
from assistloc_host.ranging.error_map_store import ErrorMapStore

log = logging.getLogger(__name__)

PUBLISH_PERIOD = 1.0  # s between tile publications and database syncs (lead), replica flushes (client)
# s between snapshots of the lead's SLAM map offered to the fleet (each completes the map: every keyframe at its
# optimised pose, and a threshold pass over the grid); a new version goes out only if the map grew
OCCUPANCY_PERIOD = 10.0
RECORD_PERIOD = 0.1  # s between recorded estimates
EMBEDDED = "embedded"  # or embedded://host:port: a broker inside this agent


class AgentShell:
    """Owns the ports and sockets; feeds the core in a fixed-rate loop; stops the motors on every exit path."""

    def __init__(self, cfg: AgentConfig, observers=()) -> None:
        """observers: more sinks for the recorder hooks (experiment.sinks), e.g. the live view."""
        if not cfg.device:
            raise ValueError("agent config: 'device' (the board's serial port) is required")
        self.cfg = cfg
        self._observers = list(observers)
        self._closers: list = []
        self.broker = None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        cfg = self.cfg
        db = Path(cfg.fingerprint_db or f"fingerprints-{cfg.robot_id}.sqlite")
        range_db = db.with_name(f"range-errors-{cfg.robot_id}.sqlite")  # next to it: one folder holds the maps
        magnetic_db = db.with_name(f"magnetic-{cfg.robot_id}.sqlite")
        occupancy_db = db.with_name(f"occupancy-{cfg.robot_id}.sqlite")
        url = cfg.broker.url
        if url == EMBEDDED or url.startswith(EMBEDDED + "://"):
            where = BrokerAddress.from_url("mqtt" + url[len(EMBEDDED):]) if url != EMBEDDED else BrokerAddress()
            self.broker = EmbeddedBroker(where.host, where.port).start()
            self._closers.append(self.broker.stop)
            address = BrokerAddress(where.host, where.port, cfg.broker.username, cfg.broker.password)
        else:
            address = BrokerAddress.from_url(url)
            if cfg.broker.username:
                address = BrokerAddress(address.host, address.port, cfg.broker.username, cfg.broker.password)
        # lead: (store, map, publisher) of each map it shares; client: the range and magnetic replicas its loop
        # installs
        self._outgoing: list[tuple] = []
        self.range_replica: RangeErrorReplica | None = None
        self.magnetic_replica: MagneticReplica | None = None
        self.occupancy: SharedOccupancy | None = None      # lead: its map as the fleet has it
        self.occupancy_replica: OccupancyReplica | None = None  # client: the lead's map it plans on
        self._next_occupancy = 0.0
        if cfg.role == "lead":
            if cfg.fingerprint.reference_optimised:
                # its store and replicas would keep the cells a rebuild empties, and its pings would pile up unused
                raise ValueError("fingerprint.reference_optimised: a deployed lead does not re-place its range map's "
                                 "pings yet (lockstep experiment only; docs/localization.md)")
            store, range_store = FingerprintStore(db, cfg.fingerprint), ErrorMapStore(range_db)
            magnetic_store = ErrorMapStore(magnetic_db, kind=MagneticMap)
            self._closers += [store.close, range_store.close, magnetic_store.close]
            self.agent = RobotAgent(cfg, store.load(), range_store.load(), magnetic_store.load())
            for st, source, suffix, channel in ((store, self.agent.fingerprints, "", FingerprintTiles),
                                                (range_store, self.agent.range_map, "-range", RangeTiles),
                                                (magnetic_store, self.agent.magnetic_map, "-magnetic",
                                                 MagneticTiles)):
                publisher = TilePublisher(source, cfg.fleet, address, cfg.robot_id + suffix, channel)
                self._closers.append(publisher.close)
                self._outgoing.append((st, source, publisher))
            occupancy_store = OccupancyStore(occupancy_db)
            self._closers.append(occupancy_store.close)
            self.occupancy = SharedOccupancy(occupancy_store)
            self._occupancy_publisher = TilePublisher(self.occupancy, cfg.fleet, address, cfg.robot_id + "-occupancy",
                                                      OccupancyChannel)
            self._closers.append(self._occupancy_publisher.close)
        else:
            replica = FingerprintReplica(db, cfg.fingerprint)
            self._closers.append(replica.close)
            # The agent reads its range map without a lock: tiles are queued by the subscriber's thread and
            # installed by this loop's (`share`).
            self.range_replica = RangeErrorReplica.open(range_db)
            self.magnetic_replica = MagneticReplica.open(magnetic_db)
            self.occupancy_replica = OccupancyReplica.open(occupancy_db)
            self._closers += [self.range_replica.close, self.magnetic_replica.close, self.occupancy_replica.close]
            self.agent = RobotAgent(cfg, replica, self.range_replica.map, self.magnetic_replica.map)
            for rep, suffix in ((replica, ""), (self.range_replica, "-range"), (self.magnetic_replica, "-magnetic"),
                                (self.occupancy_replica, "-occupancy")):
                sub = ReplicaSubscriber(rep, cfg.fleet, address, client_id=cfg.robot_id + suffix)
                self._closers.append(sub.close)
        core = vda_agent(cfg)
        # The state sent on connect must already say what the robot is busy with (calibrating), not the
        # core's blank "no status yet"
        now = time.time()
        core.update_robot(now, robot_status(self.agent, now))
        self.vda = Vda5050Client(core, address)
        self._closers.append(self.vda.close)
        self.goals = GoalTracker()
        self.recorder = None
        if cfg.record:
            from assistloc_host.experiment.recording import ExperimentRecorder

            # A robot's recording opens in Foxglove; `assistloc replay` rebuilds agents from simulator scenarios.
            self.recorder = ExperimentRecorder(cfg.record, f"agent:{cfg.robot_id}")
            self._closers.append(self.recorder.close)
        if self._observers:
            from assistloc_host.experiment.sinks import FanOut

            self.recorder = FanOut.of(self.recorder, *self._observers)
        self._next_record = 0.0
        self.link = Link.open(cfg.device)
        self._closers.append(self.link.close)
        self.link.request("STOP", latch=0)  # a STOP latched by the last run's exit would keep the wheels still
        self.lidar = None
        if cfg.lidar:
            self.lidar = RPLidarA1(cfg.lidar)
            self.lidar.open()
            self._closers.append(self.lidar.close)
            self.lidar.ensure_healthy()
            self.lidar.start_motor()
            self.lidar.start_scan()
        log.info("%s (%s): board %s on %s", cfg.robot_id, cfg.role, self.link.hello["board"], cfg.device)

    def _time(self, msg) -> float:
        """Host time of a measurement: the device clock mapped by PING/PONG, else the receive time."""
        if msg.t_device is not None:
            t = self.link.clock.to_host(msg.t_device)
            if t is not None:
                return t
        return msg.t_host

    def step(self, now: float) -> None:
        agent, rec, rid = self.agent, self.recorder, self.cfg.robot_id
        for msg in self.link.poll():
            t = self._time(msg)
            agent.on_message(t, msg)
            if rec is not None:
                rec.device(rid, t, msg)
        if self.lidar is not None:
            for rev in self.lidar.poll():
                agent.on_scan(rev.end_time, rev)
                if rec is not None:
                    rec.scan(rid, rev.end_time, rev)
        # State goes out from the moment the broker connects, also while the magnetometer calibrates; goals
        # only move the robot once it is ready (orders are refused until then).
        goal = self.vda.step(robot_status(agent, now))
        if agent.ready:
            self.goals.apply(agent, goal)
        with self.vda.lock:
            apply_init_position(agent, self.vda.agent)
        cmd = agent.control(now)
        self.link.send("CMD_WHEELS", left=cmd.left, right=cmd.right, timeout_ms=cmd.timeout_s)
        if rec is not None:
            rec.control(rid, now, cmd)
            if agent.ready and now >= self._next_record:
                self._next_record = now + RECORD_PERIOD
                agent.record(now)
                rec.estimates(rid, now, agent)

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        """The control loop at control_rate_hz until stop is set, duration passes or Ctrl-C."""
        stop = stop or threading.Event()
        period = 1.0 / self.cfg.control_rate_hz
        start = next_publish = time.monotonic()
        try:
            while not stop.is_set() and (duration is None or time.monotonic() - start < duration):
                now = time.monotonic()
                self.step(now)
                if now >= next_publish:
                    next_publish = now + PUBLISH_PERIOD
                    self.share(now)
                stop.wait(max(0.0, period - (time.monotonic() - now)))
        finally:
            self.stop_motors()

    def share(self, now: float) -> None:
        """Lead: commit its maps and publish their changed tiles, and its occupancy map when it grew. Client:
        install the range and magnetic tiles received, and plan on a newer occupancy map."""
        for store, source, publisher in self._outgoing:
            store.maybe_sync(source, now)
            publisher.publish_changed()
        if self.occupancy is not None:
            if now >= self._next_occupancy:
                self._next_occupancy = now + OCCUPANCY_PERIOD
                omap = self.agent.occupancy_map()
                if omap is not None:
                    self.occupancy.offer(omap)
            self._occupancy_publisher.publish_changed()
        for replica in (self.range_replica, self.magnetic_replica):
            if replica is not None:
                replica.flush(background=True)  # the prior's fit would hold the control loop for seconds
        if self.occupancy_replica is not None:
            omap = self.occupancy_replica.take_new()
            if omap is not None:
                # the range map's prior is refitted to the map's detours on the replica's worker thread
                self.agent.use_map(omap, refit=self.range_replica is None)
                if self.range_replica is not None:
                    self.range_replica.refit()

    def stop_motors(self) -> None:
        """Zero the wheels and latch STOP; the board's command watchdog is the backstop if this is lost."""
        try:
            self.link.send("CMD_WHEELS", left=0.0, right=0.0, timeout_ms=0.05)
            self.link.send("STOP", latch=1)
        except Exception:  # the device may be gone: its watchdog stops the motors by itself
            log.warning("%s: could not send STOP; relying on the board's command watchdog", self.cfg.robot_id)

    def close(self) -> None:
        for close in reversed(self._closers):
            try:
                close()
            except Exception:
                log.exception("closing %r", close)
        self._closers.clear()
