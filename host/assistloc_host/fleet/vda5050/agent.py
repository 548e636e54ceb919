"""VDA 5050 v2.0 AGV side as a functional core: messages and robot status in, navigation goals and messages out.

Feed `receive(topic, payload, t)` with what arrives on order/instantActions and `update_robot(t, status)` with
the robot's pose, velocity and battery; drive to `goal()`; publish what `poll(t)` returns. Times `t` are UNIX
seconds (the simulator may start at 0); they become the header timestamps. Every outgoing message is checked
against the official schema; an incoming message that fails the schema or the order rules is reported in
`state.errors` and never acted on.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import NamedTuple

from ..topics import VDA_INTERFACE, VDA_VERSION, vda_topic
from .schemas import Vda5050Schemas

PI_SCHEMA = 3.14159265359      # the schema's bound on theta
MAX_ERRORS = 10
MAX_ACTION_STATES = 20
JITTER = 1e-3                  # a period counts as elapsed this much early (float times, jittery loops)


class Outgoing(NamedTuple):
    topic: str
    payload: bytes
    qos: int
    retain: bool


@dataclass
class RobotStatus:
    """What the robot reports: map-frame pose (m, rad), body velocity (m/s, rad/s), battery, localization."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0
    battery_charge: float = 100.0        # percent
    battery_voltage: float | None = None
    charging: bool = False
    localization_score: float = 1.0      # 0..1
    position_initialized: bool = True


class NavGoal(NamedTuple):
    node_id: str
    sequence_id: int
    x: float
    y: float
    theta: float | None
    allowed_deviation_xy: float


class Vda5050Agent:
    """One AGV's VDA 5050 state machine (orders, pause, cancel, progress, errors)."""

    def __init__(self, manufacturer: str, serial_number: str, map_id: str, schemas: Vda5050Schemas,
                 interface: str = VDA_INTERFACE, state_period: float = 1.0, visualization_period: float = 0.1,
                 default_deviation_xy: float = 0.2) -> None:
        self.manufacturer, self.serial_number, self.map_id = manufacturer, serial_number, map_id
        self.schemas = schemas
        self.state_period, self.visualization_period = state_period, visualization_period
        self.default_deviation_xy = default_deviation_xy
        self._topic = {sub: vda_topic(manufacturer, serial_number, sub, interface)
                       for sub in ("order", "instantActions", "state", "visualization", "connection")}
        self._header_ids = dict.fromkeys(self._topic, 0)
        self.status = RobotStatus()
        self.order_id, self.order_update_id = "", 0
        self.last_node_id, self.last_node_sequence_id = "", 0
        self._progress = -1                  # sequenceId of the last node traversed in the current order
        self.nodes: list[dict] = []          # not yet traversed, by sequenceId
        self.edges: list[dict] = []
        self.paused = False
        self.errors: list[dict] = []
        self.action_states: list[dict] = []
        self._changed = True
        self._last_state = self._last_vis = -math.inf

    # ----- topics ------------------------------------------------------------------------------------------
    @property
    def subscriptions(self) -> list[str]:
        return [self._topic["order"], self._topic["instantActions"]]

    def connection(self, state: str, t: float) -> Outgoing:
        """connection message (retained, QoS 1): ONLINE, OFFLINE, or CONNECTIONBROKEN for the last will."""
        return self._message("connection", {"connectionState": state}, t, qos=1, retain=True)

    # ----- inputs ------------------------------------------------------------------------------------------
    def update_robot(self, t: float, status: RobotStatus) -> None:
        """New robot status; marks the goal node traversed once the robot is within its allowed deviation."""
        moved = status.position_initialized != self.status.position_initialized
        self.status = status
        goal = self.goal()
        if goal is not None and math.hypot(status.x - goal.x, status.y - goal.y) <= goal.allowed_deviation_xy:
            self._traverse(self.nodes[0])
        self._changed |= moved

    def receive(self, topic: str, payload: bytes, t: float) -> bool:
        """Handle an incoming message; False (and an error in state) if it was rejected."""
        kind = next((k for k in ("order", "instantActions") if topic == self._topic[k]), None)
        if kind is None:
            return self._reject("validationError", f"message on unexpected topic {topic}", topic)
        try:
            message = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return self._reject("validationError", f"{kind}: not JSON ({exc})", topic)
        problems = self.schemas.errors(kind, message)
        if problems:
            return self._reject("validationError", f"{kind} violates the schema: {'; '.join(problems[:3])}",
                                topic, message)
        if (message["manufacturer"], message["serialNumber"]) != (self.manufacturer, self.serial_number):
            return self._reject("validationError", f"{kind} addressed to {message['manufacturer']}/"
                                f"{message['serialNumber']}", topic, message)
        return self._order(message, topic) if kind == "order" else self._instant_actions(message)

    # ----- orders ------------------------------------------------------------------------------------------
    def _order(self, order: dict, topic: str) -> bool:
        for node in order["nodes"]:
            pos = node.get("nodePosition")
            if pos is None:
                return self._reject("orderError", f"node {node['nodeId']} has no nodePosition", topic, order)
            if pos["mapId"] != self.map_id:
                return self._reject("orderError", f"node {node['nodeId']} is on map {pos['mapId']}, "
                                    f"the AGV is on {self.map_id}", topic, order)
        if order["orderId"] == self.order_id:
            if order["orderUpdateId"] < self.order_update_id:
                return self._reject("orderUpdateError", f"orderUpdateId {order['orderUpdateId']} older than "
                                    f"{self.order_update_id}", topic, order)
            if order["orderUpdateId"] == self.order_update_id:
                return True                       # the same order again: nothing to do
            keep_after = self._progress
        elif self.nodes:
            return self._reject("orderUpdateError", f"order {self.order_id} is still active; cancel it first",
                                topic, order)
        else:
            keep_after = -1
        self.errors.clear()
        if order["orderId"] != self.order_id:
            self._progress = -1
        self.order_id, self.order_update_id = order["orderId"], order["orderUpdateId"]
        self.nodes = sorted((n for n in order["nodes"] if n["sequenceId"] > keep_after),
                            key=lambda n: n["sequenceId"])
        self.edges = sorted((e for e in order["edges"] if e["sequenceId"] > keep_after),
                            key=lambda e: e["sequenceId"])
        self._changed = True
        self.update_robot(0.0, self.status)
        return True

    def _traverse(self, node: dict) -> None:
        self.nodes.pop(0)
        self.last_node_id, self.last_node_sequence_id = node["nodeId"], node["sequenceId"]
        self._progress = node["sequenceId"]
        self.edges = [e for e in self.edges if e["sequenceId"] > node["sequenceId"]]
        self._changed = True

    def goal(self) -> NavGoal | None:
        """The next released node to drive to, or None (no order, finished, paused)."""
        if self.paused or not self.nodes or not self.nodes[0]["released"]:
            return None
        node = self.nodes[0]
        pos = node["nodePosition"]
        return NavGoal(node["nodeId"], node["sequenceId"], pos["x"], pos["y"], pos.get("theta"),
                       pos.get("allowedDeviationXy") or self.default_deviation_xy)

    # ----- instant actions ---------------------------------------------------------------------------------
    def _instant_actions(self, message: dict) -> bool:
        for action in message["actions"]:
            kind = action["actionType"]
            status = "FINISHED"
            if kind == "cancelOrder":
                self.nodes, self.edges = [], []
            elif kind == "startPause":
                self.paused = True
            elif kind == "stopPause":
                self.paused = False
            else:
                status = "FAILED"
                self._error("noSupportedActionType", f"instant action {kind} is not supported",
                            [("actionId", action["actionId"])])
            self.action_states = (self.action_states + [{"actionId": action["actionId"], "actionType": kind,
                                                         "actionStatus": status}])[-MAX_ACTION_STATES:]
        self._changed = True
        return True

    # ----- errors ------------------------------------------------------------------------------------------
    def _reject(self, error_type: str, description: str, topic: str, message: dict | None = None) -> bool:
        refs = [("topic", topic)]
        if isinstance(message, dict) and isinstance(message.get("headerId"), int):
            refs.append(("headerId", str(message["headerId"])))
        if isinstance(message, dict) and isinstance(message.get("orderId"), str):
            refs.append(("orderId", message["orderId"]))
        self._error(error_type, description, refs)
        return False

    def _error(self, error_type: str, description: str, refs: list[tuple[str, str]]) -> None:
        self.errors = (self.errors + [{
            "errorType": error_type, "errorLevel": "WARNING", "errorDescription": description,
            "errorReferences": [{"referenceKey": k, "referenceValue": v} for k, v in refs]}])[-MAX_ERRORS:]
        self._changed = True

    # ----- outputs -----------------------------------------------------------------------------------------
    def poll(self, t: float) -> list[Outgoing]:
        """state when something changed or a state period passed; visualization every visualization period."""
        out = []
        if self._changed or t - self._last_state >= self.state_period - JITTER:
            out.append(self._message("state", self.state_body(), t))
            self._changed, self._last_state = False, t
        if t - self._last_vis >= self.visualization_period - JITTER:
            out.append(self._message("visualization", {"agvPosition": self._agv_position(),
                                                       "velocity": self._velocity()}, t))
            self._last_vis = t
        return out

    def state_body(self) -> dict:
        s = self.status
        battery = {"batteryCharge": float(s.battery_charge), "charging": bool(s.charging)}
        if s.battery_voltage is not None:
            battery["batteryVoltage"] = float(s.battery_voltage)
        return {
            "orderId": self.order_id, "orderUpdateId": self.order_update_id,
            "lastNodeId": self.last_node_id, "lastNodeSequenceId": self.last_node_sequence_id,
            "nodeStates": [{k: n[k] for k in ("nodeId", "sequenceId", "released", "nodePosition") if k in n}
                           for n in self.nodes],
            "edgeStates": [{"edgeId": e["edgeId"], "sequenceId": e["sequenceId"], "released": e["released"]}
                           for e in self.edges],
            "driving": math.hypot(s.vx, s.vy) > 0.01 or abs(s.omega) > 0.01,
            "paused": self.paused,
            "operatingMode": "AUTOMATIC",
            "agvPosition": self._agv_position(), "velocity": self._velocity(),
            "batteryState": battery,
            "actionStates": list(self.action_states),
            "errors": list(self.errors),
            "safetyState": {"eStop": "NONE", "fieldViolation": False},
        }

    def _agv_position(self) -> dict:
        s = self.status
        theta = math.atan2(math.sin(s.theta), math.cos(s.theta))
        return {"x": float(s.x), "y": float(s.y), "theta": max(-PI_SCHEMA, min(PI_SCHEMA, theta)),
                "mapId": self.map_id, "positionInitialized": bool(s.position_initialized),
                "localizationScore": max(0.0, min(1.0, float(s.localization_score)))}

    def _velocity(self) -> dict:
        s = self.status
        return {"vx": float(s.vx), "vy": float(s.vy), "omega": float(s.omega)}

    def _message(self, kind: str, body: dict, t: float, qos: int = 0, retain: bool = False) -> Outgoing:
        self._header_ids[kind] += 1
        message = {"headerId": self._header_ids[kind], "timestamp": timestamp(t), "version": VDA_VERSION,
                   "manufacturer": self.manufacturer, "serialNumber": self.serial_number, **body}
        self.schemas.check(kind, message)
        return Outgoing(self._topic[kind], json.dumps(message).encode(), qos, retain)


def timestamp(t: float) -> str:
    """ISO 8601 UTC with milliseconds, as VDA 5050 asks ("2017-04-15T11:40:03.12Z" style)."""
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
