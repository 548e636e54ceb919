"""The real-time agent shell against an emulated board: it drives the robot and stops it on the way out."""

import math
import threading
import time

import numpy as np
import pytest

from assistloc_host.agent.config import AgentConfig, BrokerConfig
from assistloc_host.agent.shell import AgentShell
from assistloc_host.emulator.board import EmulatedBoard
from assistloc_host.experiment.recording import control_topic, device_topic
from assistloc_host.fleet.occupancy_sharing import SharedOccupancy
from assistloc_host.emulator.realtime import run_realtime
from assistloc_host.emulator.robot_model import SimpleRobot
from assistloc_host.link.serial_link import Link
from assistloc_host.localization import Beacon, BeaconTable, OdometryConfig
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.nav.occupancy_store import OccupancyStore
from assistloc_host.record import iter_messages
from assistloc_protocol import schema
from fleet_fixtures import free_port

pytestmark = [pytest.mark.emulator, pytest.mark.broker]


def test_shell_runs_the_robot_and_latches_stop_on_exit(tmp_path):
    robot = SimpleRobot()
    with EmulatedBoard(robot, {"board": "pico"}) as board:
        stop = threading.Event()
        runner = threading.Thread(target=run_realtime, args=(board, stop.is_set), daemon=True)
        runner.start()
        try:
            cfg = AgentConfig(
                robot_id="r1", role="client", device=board.device_path,
                beacons=BeaconTable(Beacon(i, x, y, z) for i, x, y, z in robot.beacons),
                odometry=OdometryConfig(wheel_radius_left=robot.r, wheel_radius_right=robot.r,
                                        wheel_base=robot.base),
                broker=BrokerConfig(url=f"embedded://127.0.0.1:{free_port()}"),
                fingerprint_db=str(tmp_path / "replica.sqlite"), record=str(tmp_path / "run.mcap"))
            shell = AgentShell(cfg)
            try:
                spun = []
                watcher = threading.Thread(target=lambda: [spun.append(abs(robot.omega[0])) or time.sleep(0.05)
                                                           for _ in range(60)], daemon=True)
                watcher.start()
                shell.run(duration=3.0)
                watcher.join()
                agent = shell.agent
                assert agent.counters.odom > 100 and agent.counters.mag > 50
                # The start-up magnetometer calibration spins the robot on the spot.
                assert max(spun) > 1.0
            finally:
                shell.close()
            # The run was recorded: raw device frames and wheel commands, readable as MCAP.
            topics = {m.topic for m in iter_messages(tmp_path / "run.mcap")}
            assert {device_topic("r1"), control_topic("r1")} <= topics, topics
            # After the run the wheels stand still and STOP is latched on the board.
            time.sleep(0.3)
            assert max(abs(w) for w in robot.omega) < 0.05
            with Link.open(board.device_path) as link:
                deadline = time.monotonic() + 3.0
                status = None
                while status is None and time.monotonic() < deadline:
                    status = next((m for m in link.poll() if m.name == "STATUS"), None)
                    time.sleep(0.05)
                assert status is not None and status["flags"] & schema.ST_STOP_LATCHED
        finally:
            stop.set()
            runner.join()


def test_shell_reports_vda5050_state_and_factsheet_while_calibrating(tmp_path):
    import json

    from assistloc_host.fleet.mqtt import BrokerAddress, make_client
    from assistloc_host.fleet.topics import vda_topic
    from assistloc_host.fleet.vda5050 import Vda5050Schemas

    robot = SimpleRobot()
    schemas = Vda5050Schemas()
    with EmulatedBoard(robot, {"board": "pico"}) as board:
        stop = threading.Event()
        runner = threading.Thread(target=run_realtime, args=(board, stop.is_set), daemon=True)
        runner.start()
        port = free_port()
        try:
            cfg = AgentConfig(
                robot_id="r1", role="client", device=board.device_path,
                beacons=BeaconTable(Beacon(i, x, y, z) for i, x, y, z in robot.beacons),
                odometry=OdometryConfig(wheel_radius_left=robot.r, wheel_radius_right=robot.r,
                                        wheel_base=robot.base),
                broker=BrokerConfig(url=f"embedded://127.0.0.1:{port}"),
                fingerprint_db=str(tmp_path / "replica.sqlite"))
            shell = AgentShell(cfg)
            got: dict[str, list] = {}
            master = make_client(BrokerAddress("127.0.0.1", port), "master")
            master.on_message = lambda c, u, m: got.setdefault(m.topic.rsplit("/", 1)[1], []).append(
                json.loads(m.payload))
            try:
                master.connect("127.0.0.1", port)
                master.subscribe([(vda_topic("assistloc", "r1", s), 1) for s in ("state", "factsheet")])
                master.loop_start()
                time.sleep(0.5)
                order = {"headerId": 1, "timestamp": "2026-12-15T00:00:00.000Z", "version": "2.0.0",
                         "manufacturer": "assistloc", "serialNumber": "r1", "orderId": "o1", "orderUpdateId": 0,
                         "nodes": [{"nodeId": "n0", "sequenceId": 0, "released": True, "actions": [],
                                    "nodePosition": {"x": 0.0, "y": 0.0, "mapId": "default"}}], "edges": []}
                master.publish(vda_topic("assistloc", "r1", "order"), json.dumps(order), qos=1)
                shell.run(duration=2.5)            # the start-up calibration takes far longer
                assert not shell.agent.ready
            finally:
                master.loop_stop()
                master.disconnect()
                shell.close()
        finally:
            stop.set()
            runner.join()
    # The retained factsheet and a state at 1 Hz at least, all valid, while the robot calibrates. One factsheet:
    # the same message may arrive twice (QoS 1 is at least once; a subscription that the broker registers while the
    # retained message is being published gets it live and as retained: seen once in the suite), never two.
    factsheets = {json.dumps(f, sort_keys=True) for f in got.get("factsheet", [])}
    assert len(factsheets) == 1 and schemas.errors("factsheet", got["factsheet"][0]) == []
    states = got.get("state", [])
    assert len(states) >= 3 and all(schemas.errors("state", s) == [] for s in states)
    for s in states:
        assert s["agvPosition"]["positionInitialized"] is False
        assert "magnetometerCalibration" in [i["infoType"] for i in s["information"]]
    refused = [e for s in states for e in s["errors"] if e["errorType"] == "orderError"]
    assert refused and "position not initialized" in refused[-1]["errorDescription"]


def test_lead_shell_shares_its_range_error_map_with_a_client_shell(tmp_path):
    """The lead's stored range-error map and magnetic map go out as tiles; the client's agent corrects with the
    replicas."""
    from assistloc_host.localization.magnetic_map import MagneticMap
    from assistloc_host.ranging.error_map import RangeErrorMap
    from assistloc_host.ranging.error_map_store import ErrorMapStore

    (tmp_path / "lead").mkdir()
    (tmp_path / "r1").mkdir()
    survey = RangeErrorMap()
    for i in range(400):   # beacon 2: +0.2 m over 3 x 1 m (two tiles)
        survey.add_error("2", i * 0.1, 0.3 + (i % 40) * 0.075, 0.2 + (i // 40) * 0.08, 0.2, 0.03 ** 2)
    store = ErrorMapStore(tmp_path / "lead" / "range-errors-lead.sqlite")
    store.sync(survey)
    store.close()
    field = MagneticMap()   # a field turned 10 degrees from map +y, over the same patch
    for i in range(400):
        field.add_field(i * 0.1, 0.3 + (i % 40) * 0.075, 0.2 + (i // 40) * 0.08, 0.0,
                        -0.17 * math.sin(math.radians(10)), 0.17 * math.cos(math.radians(10)), 0.003 ** 2)
    store = ErrorMapStore(tmp_path / "lead" / "magnetic-lead.sqlite", kind=MagneticMap)
    store.sync(field)
    store.close()
    occupied = np.zeros((40, 60), bool)   # a 3 x 2 m room with a box in it
    occupied[[0, -1], :] = occupied[:, [0, -1]] = occupied[15:25, 25:35] = True
    room = OccupancyMap.from_occupied(occupied, 0.05, (0.0, 0.0))
    store = OccupancyStore(tmp_path / "lead" / "occupancy-lead.sqlite")
    assert SharedOccupancy(store).offer(room)
    store.close()
    port = free_port()
    robots = [SimpleRobot(), SimpleRobot()]
    with EmulatedBoard(robots[0], {"board": "pico"}) as lead_board, \
            EmulatedBoard(robots[1], {"board": "pico"}) as client_board:
        stop = threading.Event()
        runners = [threading.Thread(target=run_realtime, args=(b, stop.is_set), daemon=True)
                   for b in (lead_board, client_board)]
        for r in runners:
            r.start()
        shells = []
        try:
            for rid, role, board, url in (("lead", "lead", lead_board, f"embedded://127.0.0.1:{port}"),
                                          ("r1", "client", client_board, f"mqtt://127.0.0.1:{port}")):
                robot = robots[0]
                shells.append(AgentShell(AgentConfig(
                    robot_id=rid, role=role, device=board.device_path,
                    beacons=BeaconTable(Beacon(i, x, y, z) for i, x, y, z in robot.beacons),
                    odometry=OdometryConfig(wheel_radius_left=robot.r, wheel_radius_right=robot.r,
                                            wheel_base=robot.base),
                    broker=BrokerConfig(url=url), fingerprint_db=str(tmp_path / rid / "fingerprints.sqlite"))))
            lead, client = shells
            assert len(lead.agent.range_map.tiles()) == 2      # the lead starts from its stored map
            deadline = time.monotonic() + 10.0
            while client.range_replica.counters.applied < 2 and time.monotonic() < deadline:
                lead.share(time.monotonic())        # nothing goes out before the lead's broker connection is up
                time.sleep(0.05)
            assert client.range_replica.counters.applied == 2
            assert client.agent.range_map.cells == {}            # installed by the client's own loop only
            client.share(time.monotonic())
            assert client.agent.range_map is client.range_replica.map
            got = {k: c.as_tuple() for k, c in client.agent.range_map.cells["2"].items()}
            assert got == {k: c.as_tuple() for k, c in survey.cells["2"].items()}
            assert client.agent.range_map.correction("2", 1.5, 0.5)[0] == pytest.approx(0.2, abs=0.01)
            while client.magnetic_replica.counters.applied < 4 and time.monotonic() < deadline:
                lead.share(time.monotonic())
                time.sleep(0.05)
            client.share(time.monotonic())
            while client.magnetic_replica.fitting() and time.monotonic() < deadline:
                time.sleep(0.05)
            client.share(time.monotonic())          # the background fit's prior goes in
            assert client.agent.magnetic_map is client.magnetic_replica.map and client.agent.magnetic_map.ready
            yaw, _ = client.agent.magnetic_map.heading(1.5, 0.5, 0.0, 0.17, 0.003 ** 2)  # field along body +y
            assert yaw == pytest.approx(math.radians(10), abs=math.radians(1))
            while client.occupancy_replica.tile_version() < 1 and time.monotonic() < deadline:
                lead.share(time.monotonic())
                time.sleep(0.05)
            client.share(time.monotonic())                     # handed over by the client's own loop
            assert np.array_equal(client.agent.navigator.costmap.occupancy.data, room.data)
        finally:
            for shell in reversed(shells):
                shell.close()
            stop.set()
            for r in runners:
                r.join()
    replica = ErrorMapStore(tmp_path / "r1" / "range-errors-r1.sqlite")  # the client stored what it received
    assert {k: c.as_tuple() for k, c in replica.load().cells["2"].items()} == got
    replica.close()
    store = OccupancyStore(tmp_path / "r1" / "occupancy-r1.sqlite")   # a restarted client plans on it
    stored = store.load()
    store.close()
    assert stored.version == 1 and np.array_equal(stored.map.data, room.data)
