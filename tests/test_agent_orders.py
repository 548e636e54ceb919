"""A client robot takes a VDA 5050 order through a real broker, drives it in the simulator and reports it done."""

import json
import math
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from assistloc_host.agent.core import RobotAgent
from assistloc_host.agent.orders import GoalTracker, robot_status
from assistloc_host.experiment.lockstep import agent_config
from assistloc_host.fleet.mqtt import BrokerAddress, make_client
from assistloc_host.fleet.topics import vda_topic
from assistloc_host.fleet.vda5050 import Vda5050Agent, Vda5050Client, Vda5050Schemas
from assistloc_host.link.serial_link import Link
from assistloc_host.sim.runner import Simulation
from assistloc_host.sim.scenario import parse_scenario
from fleet_fixtures import mosquitto  # noqa: F401

pytestmark = [pytest.mark.broker, pytest.mark.emulator]

# The 0.1 m node check was written for the benign world: the honest error sources (issue 11) are off here, as
# this tests the VDA 5050 order flow, not the localisation (bench/worlds.py measures that in the honest worlds).
ROOM = """
name = "order-room"
[sources]
building_field = false
motor_field = false
wheel_systematic = false
slip_model = false
got_side_paths = false
got_reflections = false
got_temperature_drift = false
[run]
seed = 3
[world]
segments = [
  { points = [[-3.0, -3.0], [3.0, -3.0]], height = 2.5 },
  { points = [[3.0, -3.0], [3.0, 3.0]], height = 2.5 },
  { points = [[3.0, 3.0], [-3.0, 3.0]], height = 2.5 },
  { points = [[-3.0, 3.0], [-3.0, -3.0]], height = 2.5 },
]
[got]
sigma = 0.03
[[beacons]]
id = 1
position = [-2.5, -2.5, 3.0]
[[beacons]]
id = 2
position = [2.5, -2.5, 3.0]
[[beacons]]
id = 3
position = [2.5, 2.5, 3.0]
[[beacons]]
id = 4
position = [-2.5, 2.5, 3.0]
[[robots]]
id = "r1"
role = "client"
sensors = ["encoders", "magnetometer", "got"]
start = [-1.0, -1.0, 0.0]
[robots.drive]
radius_error = [0.004, -0.003]
base_error = 0.01
[robots.magnetometer]
hard_iron = [0.05, -0.04, 0.0]
"""

# VDA 5050 §6.6: a new order's first node must be trivially reachable, so it is where the robot starts.
NODES = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
MAP_ID = "order-room"


def order_message(nodes, deviation: float) -> dict:
    return {
        "headerId": 1, "timestamp": "2026-12-13T00:00:00.00Z", "version": "2.0.0", "manufacturer": "assistloc",
        "serialNumber": "r1", "orderId": "order-1", "orderUpdateId": 0,
        "nodes": [{"nodeId": f"n{i}", "sequenceId": 2 * i, "released": True, "actions": [],
                   "nodePosition": {"x": x, "y": y, "mapId": MAP_ID, "allowedDeviationXy": deviation}}
                  for i, (x, y) in enumerate(nodes)],
        "edges": [{"edgeId": f"e{i}", "sequenceId": 2 * i + 1, "released": True, "actions": [],
                   "startNodeId": f"n{i}", "endNodeId": f"n{i + 1}"} for i in range(len(nodes) - 1)],
    }


def test_client_drives_a_vda5050_order_and_reports_it_complete(mosquitto, tmp_path: Path):  # noqa: F811
    scenario = parse_scenario(tomllib.loads(ROOM), tmp_path / "room.toml")
    robot = scenario.robots[0]
    cfg = agent_config(scenario, robot, tmp_path)
    states: list[dict] = []

    master = make_client(BrokerAddress(mosquitto.host, mosquitto.port, "master", mosquitto.password("master")),
                         "master")
    master.on_message = lambda c, u, m: states.append(json.loads(m.payload))
    master.connect(mosquitto.host, mosquitto.port)
    master.subscribe(vda_topic("assistloc", "r1", "state"), qos=1)
    master.loop_start()

    with Simulation(scenario, agents=frozenset({"r1"})) as sim:
        vda = Vda5050Client(Vda5050Agent("assistloc", "r1", MAP_ID, Vda5050Schemas()),
                            BrokerAddress(mosquitto.host, mosquitto.port, "r1", mosquitto.password("r1")),
                            clock=lambda: sim.t)
        agent = RobotAgent(cfg)
        link = Link.open(sim.paths()["r1"]["device"], threaded=False, handshake=False, ping_interval=None,
                         time_source=lambda: sim.t)
        goals = GoalTracker()
        traversed: dict[str, tuple[float, float, float]] = {}  # node -> (t, x, y of the estimate then)
        try:
            assert vda.connected.wait(10), "the robot did not reach the broker"
            # A master sends the order once the robot reports its position initialized (after calibration).
            next_control = 0.0
            while not agent.ready and sim.t < 60.0:
                sim.step()
                for msg in link.poll():
                    agent.on_message(msg.t_device if msg.t_device is not None else sim.t, msg)
                if sim.t >= next_control:
                    next_control = sim.t + 0.05
                    vda.step(robot_status(agent, sim.t))
                    cmd = agent.control(sim.t)
                    link.send("CMD_WHEELS", left=cmd.left, right=cmd.right, timeout_ms=cmd.timeout_s)
            assert agent.ready, "the magnetometer calibration did not finish"
            vda.step(robot_status(agent, sim.t))
            master.publish(vda_topic("assistloc", "r1", "order"), json.dumps(order_message(NODES, 0.1)), qos=1)
            deadline = time.monotonic() + 10
            while vda.agent.order_id != "order-1" and time.monotonic() < deadline:
                time.sleep(0.01)
            assert vda.agent.order_id == "order-1", f"the order was not taken: {vda.agent.errors}"
            # The first node is traversed on acceptance: the robot stands on it.
            assert vda.agent.last_node_id == "n0"
            p = agent.pose(sim.t)
            traversed["n0"] = (sim.t, p.x, p.y)

            while sim.t < 150.0 and len(traversed) < len(NODES):
                sim.step()
                t = sim.t
                for msg in link.poll():
                    agent.on_message(msg.t_device if msg.t_device is not None else t, msg)
                if t >= next_control:
                    next_control = t + 0.05
                    before = vda.agent.last_node_id
                    if agent.ready:
                        goals.apply(agent, vda.step(robot_status(agent, t)))
                    after = vda.agent.last_node_id
                    if after and after != before:
                        p = agent.pose(t)
                        traversed[after] = (t, p.x, p.y)
                    cmd = agent.control(t)
                    link.send("CMD_WHEELS", left=cmd.left, right=cmd.right, timeout_ms=cmd.timeout_s)
            # Each node was reported traversed when the robot's estimate stood within the order's 0.1 m of it (all a
            # robot can know), and truly within that plus a client's localisation error (issue 12's 0.05 m).
            assert list(traversed) == [f"n{i}" for i in range(len(NODES))]
            for i, (x, y) in enumerate(NODES):
                t, ex, ey = traversed[f"n{i}"]
                tx, ty, _ = sim.truth.pose_at("r1", t)
                off = math.hypot(ex - x, ey - y)
                assert off <= 0.1 + 1e-9, f"node n{i}: estimate {off:.3f} m away"
                assert math.hypot(tx - x, ty - y) <= 0.15, f"node n{i}: robot {math.hypot(tx - x, ty - y):.3f} m away"
            assert not sim.truth.collisions.get("r1")
            # The master sees the completion: last node, nothing left to drive.
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                done = [s for s in states if s["lastNodeId"] == f"n{len(NODES) - 1}" and not s["nodeStates"]]
                if done:
                    break
                sim.step()
                goals.apply(agent, vda.step(robot_status(agent, sim.t)))
                time.sleep(0.01)
            assert done, "no state reported the order complete"
            assert done[-1]["orderId"] == "order-1" and done[-1]["errors"] == []
        finally:
            link.close()
            vda.close()
            master.loop_stop()
            master.disconnect()


def _ready_agent(role: str = "client", yaw: float = math.pi / 2) -> RobotAgent:
    from assistloc_host.agent.config import AgentConfig
    from assistloc_host.localization import Beacon, BeaconTable, MagCalibration

    cfg = AgentConfig(robot_id="r1", role=role, beacons=BeaconTable([Beacon(1, 0.0, 0.0, 2.5)]),
                      initial_pose=(0.0, 0.0, yaw), magnetometer=MagCalibration(radius_gauss=0.5).to_dict())
    return RobotAgent(cfg)


def _drive_straight(agent: RobotAgent, seconds: float, t0: float = 0.0, speed: float = 0.2) -> float:
    """Both wheels at `speed` m/s from t0 for `seconds`, 100 Hz of cumulative counts; returns the last time."""
    o = agent.cfg.odometry
    per_s = speed / (2 * math.pi * o.wheel_radius_left) * o.counts_per_rev
    t = t0
    for k in range(0 if t0 == 0.0 else 1, int(seconds * 100) + 1):
        t = t0 + k / 100
        agent.on_odometry(t, int(per_s * t), int(per_s * t))
    return t


def test_velocity_is_reported_in_vehicle_coordinates():
    # Heading north (yaw = pi/2) at 0.2 m/s: VDA 5050 velocity is vx forward, vy left, in the vehicle frame.
    agent = _ready_agent(yaw=math.pi / 2)
    t = _drive_straight(agent, 1.0)
    status = robot_status(agent, t)
    assert status.vx == pytest.approx(0.2, abs=0.02) and status.vy == 0.0
    assert status.y == pytest.approx(0.2, abs=0.03)            # the pose itself is in the map frame
    cov = agent.pose(t).cov[:2, :2]
    assert status.deviation_range == pytest.approx(2 * math.sqrt(max(np.linalg.eigvalsh(cov))))
    assert 0.0 < status.localization_score < 1.0
    assert status.information[0][0] == "waitingForFingerprints"   # a client without tiles says so
    agent.battery_v = 7.4                                         # V, from the board's BATTERY frame
    status = robot_status(agent, t)
    assert (status.battery_voltage, status.battery_charge) == (7.4, pytest.approx(50.0))


def test_status_during_calibration_says_so():
    from assistloc_host.agent.config import AgentConfig
    from assistloc_host.localization import Beacon, BeaconTable

    agent = RobotAgent(AgentConfig(robot_id="r1", role="lead", beacons=BeaconTable([Beacon(1, 0.0, 0.0, 2.5)]),
                                   initial_pose=(1.0, 2.0, 0.0)))
    status = robot_status(agent, 0.0)
    assert status.position_initialized is False and (status.x, status.y) == (1.0, 2.0)
    assert [kind for kind, _ in status.information] == ["magnetometerCalibration"]


def test_init_position_resets_the_estimate_and_the_lead_refuses():
    from assistloc_host.agent.orders import apply_init_position, vda_agent
    from assistloc_host.fleet.vda5050 import RobotStatus

    agent = _ready_agent(yaw=0.0)
    t = _drive_straight(agent, 0.5)
    vda = vda_agent(agent.cfg)
    vda.update_robot(t, RobotStatus())
    topic = vda_topic("assistloc", "r1", "instantActions")
    message = {"headerId": 1, "timestamp": "2026-12-15T00:00:00.000Z", "version": "2.0.0",
               "manufacturer": "assistloc", "serialNumber": "r1",
               "actions": [{"actionId": "i1", "actionType": "initPosition", "blockingType": "HARD",
                            "actionParameters": [{"key": "x", "value": 1.5}, {"key": "y", "value": -0.5},
                                                 {"key": "theta", "value": 1.0},
                                                 {"key": "mapId", "value": "default"}]}]}
    assert vda.receive(topic, json.dumps(message).encode(), t)
    assert vda.action_states[-1]["actionStatus"] == "INITIALIZING" and vda.goal() is None
    apply_init_position(agent, vda)
    assert vda.action_states[-1]["actionStatus"] == "FINISHED"
    t2 = _drive_straight(agent, 0.5, t0=t)
    p = agent.pose(t2)
    # From (1.5, -0.5) heading 1 rad, 0.5 s at 0.2 m/s: 0.1 m along that heading.
    assert (p.x, p.y) == (pytest.approx(1.5 + 0.1 * math.cos(1.0), abs=0.02),
                          pytest.approx(-0.5 + 0.1 * math.sin(1.0), abs=0.02))

    lead = _ready_agent(role="lead")
    vda = vda_agent(lead.cfg)
    vda.update_robot(0.0, RobotStatus())
    message["actions"][0]["actionId"] = "i2"
    assert vda.receive(topic, json.dumps(message).encode(), 0.0)
    apply_init_position(lead, vda)
    assert vda.action_states[-1]["actionStatus"] == "FAILED"
    assert "SLAM map" in vda.errors[-1]["errorDescription"]



def test_safety_stop_is_reported_as_field_violation():
    agent = _ready_agent(role="lead", yaw=0.0)
    agent.set_goals([(2.0, 0.0)])
    clear = np.array([[3.0, 2.0]])                       # lidar points in base_link
    blocked = np.array([[0.25, 0.0], [0.3, 0.05]])       # inside robot radius + safety distance, dead ahead
    for k in range(10):
        agent.navigator.update(k * 0.05, (0.0, 0.0, 0.0), clear)
    assert robot_status(agent, 0.5).field_violation is False
    agent.navigator.update(0.55, (0.0, 0.0, 0.0), blocked)
    assert agent.safety_stopped and robot_status(agent, 0.55).field_violation is True
