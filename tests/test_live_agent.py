"""`assistloc agent --live`'s path: the real-time agent shell against an emulated board reports to the live view
as it does to the recorder; a viewer that vanishes mid-run does not disturb the agent."""

import asyncio
import json
import threading
import time

import pytest

import foxglove_ws_client as C
from assistloc_host.agent.config import AgentConfig, BrokerConfig
from assistloc_host.agent.shell import AgentShell
from assistloc_host.emulator.board import EmulatedBoard
from assistloc_host.emulator.realtime import run_realtime
from assistloc_host.emulator.robot_model import SimpleRobot
from assistloc_host.live.server import LiveServer
from assistloc_host.live.sink import FLEET_TOPICS, LiveSink, robot_topics
from assistloc_host.localization import Beacon, BeaconTable, OdometryConfig
from assistloc_host.record import iter_messages
from assistloc_host.record.catalog import control_topic
from fleet_fixtures import free_port

pytestmark = [pytest.mark.emulator, pytest.mark.broker]


def _viewer(url: str, session: C.Session, **kwargs) -> threading.Thread:
    def run():
        try:
            asyncio.run(C.watch(url, session, until_closed_s=30, **kwargs))
        except asyncio.CancelledError:
            pass
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_the_agent_shows_its_commands_live_and_a_vanished_viewer_does_not_stop_it(tmp_path):
    robot = SimpleRobot()
    with EmulatedBoard(robot, {"board": "pico"}) as board:
        stop = threading.Event()
        runner = threading.Thread(target=run_realtime, args=(board, stop.is_set), daemon=True)
        runner.start()
        server = LiveServer("127.0.0.1", 0, topics=FLEET_TOPICS + robot_topics("r1", "client", lidar=False))
        try:
            sink = LiveSink(server)
            reading, vanishing = C.Session(), C.Session()
            viewers = [_viewer(server.url, reading), _viewer(server.url, vanishing, stop_reading_after=5)]
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not (
                    reading.channels and vanishing.channels
                    and server.snapshot()["subscriptions"] >= len(reading.channels) + len(vanishing.channels)):
                time.sleep(0.02)
            assert server.wants(control_topic("r1"))
            cfg = AgentConfig(
                robot_id="r1", role="client", device=board.device_path,
                beacons=BeaconTable(Beacon(i, x, y, z) for i, x, y, z in robot.beacons),
                odometry=OdometryConfig(wheel_radius_left=robot.r, wheel_radius_right=robot.r, wheel_base=robot.base),
                broker=BrokerConfig(url=f"embedded://127.0.0.1:{free_port()}"),
                fingerprint_db=str(tmp_path / "replica.sqlite"), record=str(tmp_path / "run.mcap"))
            shell = AgentShell(cfg, observers=[sink])
            try:
                sink.show_vda("r1", shell.vda.agent)
                t0 = time.monotonic()
                shell.run(duration=3.0)
                ran = time.monotonic() - t0
            finally:
                shell.close()
            sink.finish()
        finally:
            server.close()
            stop.set()
            runner.join()
        viewers[0].join(10)  # the reading one sees the server close; the other never reads again
    # The agent ran its whole time although one viewer stopped reading after 5 messages.
    assert 2.9 < ran < 4.0
    assert len(vanishing.messages) == 5
    recorded = {round(m.t * 1e9): {k: v for k, v in m.data.items() if k not in ("t", "seq")}
                for m in iter_messages(tmp_path / "run.mcap", [control_topic("r1")])}
    live = {m.log_time_ns: json.loads(m.payload) for m in reading.messages if m.topic == control_topic("r1")}
    assert len(recorded) > 40  # 20 Hz control for 3 s (less while the board starts)
    assert set(live) <= set(recorded) and len(live) >= 0.95 * len(recorded)
    assert all(live[ns] == recorded[ns] for ns in live)
    # The calibration spin is in the commands: the wheels turn opposite ways.
    assert any(c["left"] * c["right"] < 0 for c in live.values())
