"""VDA 5050 v2.0 AGV side as a functional core: messages and robot status in, navigation goals and messages out.

Feed `receive(topic, payload, t)` with what arrives on order/instantActions and `update_robot(t, status)` with
the robot's pose, velocity, battery and safety stop; drive to `goal()`; publish what `poll(t)` returns. Times `t`
are UNIX seconds (the simulator may start at 0); they become the header timestamps. Every outgoing message is
checked against the official schema; an incoming message that fails decoding, the schema, the order rules or the
action registry is reported in `state.errors` with §7.1 references and never acted on.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import NamedTuple

from ..topics import VDA_INTERFACE, VDA_VERSION, vda_topic
from .actions import EDGE, INSTANT, NODE, ActionRegistry
from .decode import PayloadError, decode
from .order_rules import Problem, graph_problem
from .schemas import Vda5050Schemas

PI_SCHEMA = 3.14159265359      # the schema's bound on theta
MAX_ERRORS = 10
MAX_INSTANT_STATES = 20        # finished/failed instant actions kept in actionStates
JITTER = 1e-3                  # a period counts as elapsed this much early (float times, jittery loops)
STILL_SPEED, STILL_TURN = 0.01, 0.01   # m/s, rad/s: below both the robot counts as standing still
DEFAULT_SURVEY_S = 10.0
SUBTOPICS = ("order", "instantActions", "state", "visualization", "connection", "factsheet")
WAITING, INITIALIZING, RUNNING, PAUSED, FINISHED, FAILED = (
    "WAITING", "INITIALIZING", "RUNNING", "PAUSED", "FINISHED", "FAILED")
DONE = (FINISHED, FAILED)


class Outgoing(NamedTuple):
    topic: str
    payload: bytes
    qos: int
    retain: bool


@dataclass
class RobotStatus:
    """What the robot reports: map-frame pose (m, rad), vehicle-frame velocity (m/s, rad/s), battery,
    localization quality, the safety stop and what it is busy with."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    vx: float = 0.0                      # base_link: forward
    vy: float = 0.0                      # base_link: left
    omega: float = 0.0
    battery_charge: float = 100.0        # percent
    battery_voltage: float | None = None
    charging: bool = False
    localization_score: float = 1.0      # 0..1
    position_initialized: bool = True
    deviation_range: float | None = None  # m
    field_violation: bool = False        # the lidar safety stop is holding the robot
    information: tuple[tuple[str, str], ...] = ()   # (infoType, description): calibrating, waiting for tiles
    fingerprint_samples: int = 0         # lead: samples taken so far (fingerprintSurvey counts them)
    navigation_error: tuple[str, str, str] | None = None  # (errorType, errorLevel, description) while it lasts

    @property
    def driving(self) -> bool:
        return math.hypot(self.vx, self.vy) > STILL_SPEED or abs(self.omega) > STILL_TURN


class NavGoal(NamedTuple):
    node_id: str
    sequence_id: int
    x: float
    y: float
    theta: float | None
    allowed_deviation_xy: float


class InitPose(NamedTuple):
    x: float
    y: float
    theta: float


@dataclass
class Action:
    """One action's life: where it came from (instant, or a node/edge of the order) and its actionState."""

    spec: dict
    scope: str
    start_seq: int = -1          # node/edge actions: starts once the node with this sequenceId is traversed
    end_seq: int = -1            # edge actions: finishes once this node is traversed
    status: str = WAITING
    result: str | None = None
    elapsed: float = 0.0         # s spent RUNNING
    samples0: int = 0
    refs: tuple[tuple[str, str], ...] = ()

    @property
    def blocking(self) -> bool:
        return self.spec["blockingType"] != "NONE" and self.status not in DONE

    def state(self) -> dict:
        out = {"actionId": self.spec["actionId"], "actionType": self.spec["actionType"], "actionStatus": self.status}
        if self.result is not None:
            out["resultDescription"] = self.result
        return out


@dataclass
class _Order:
    order_id: str = ""
    update_id: int = 0
    nodes: list[dict] = field(default_factory=list)   # not yet traversed, by sequenceId
    edges: list[dict] = field(default_factory=list)
    base_end: tuple[str, int] | None = None           # last released node: where an update must stitch
    cancelled: bool = False


class Vda5050Agent:
    """One AGV's VDA 5050 state machine: orders and their updates, node/edge/instant actions, progress, errors."""

    def __init__(self, manufacturer: str, serial_number: str, map_id: str, schemas: Vda5050Schemas,
                 interface: str = VDA_INTERFACE, state_period: float = 1.0, visualization_period: float = 0.1,
                 default_deviation_xy: float = 0.2, reach_deviation_xy: float | None = None,
                 actions: ActionRegistry | None = None, factsheet: dict | None = None) -> None:
        self.manufacturer, self.serial_number, self.map_id = manufacturer, serial_number, map_id
        self.schemas = schemas
        self.state_period, self.visualization_period = state_period, visualization_period
        self.default_deviation_xy = default_deviation_xy
        # A new order's first node must be "trivially reachable": within this distance (else the node's own
        # allowedDeviationXy, else default_deviation_xy).
        self.reach_deviation_xy = reach_deviation_xy
        self.registry = actions or ActionRegistry.for_role("client")
        self.factsheet_body = factsheet
        self._topic = {sub: vda_topic(manufacturer, serial_number, sub, interface) for sub in SUBTOPICS}
        self._header_ids = dict.fromkeys(self._topic, 0)
        self.status = RobotStatus(position_initialized=False, localization_score=0.0)   # until the robot reports
        self._order = _Order()
        self.last_node_id, self.last_node_sequence_id = "", 0
        self._traversed = -1                 # sequenceId of the last node traversed in the current order
        self.paused = False
        self.errors: list[dict] = []
        self._nav_error: tuple[str, str, str] | None = None  # the last navigation_error reported
        self.actions: list[Action] = []      # the order's node/edge actions, then instant actions
        self._init_request: tuple[InitPose, Action] | None = None
        self._factsheet_due = factsheet is not None
        self._changed = True
        self._last_state = self._last_vis = -math.inf
        self._t: float | None = None
        self._flags: tuple = ()

    # ----- topics ------------------------------------------------------------------------------------------
    @property
    def subscriptions(self) -> list[str]:
        return [self._topic["order"], self._topic["instantActions"]]

    def connection(self, state: str, t: float) -> Outgoing:
        """connection message (retained, QoS 1): ONLINE, OFFLINE, or CONNECTIONBROKEN for the last will."""
        return self._message("connection", {"connectionState": state}, t, qos=1, retain=True)

    def on_connect(self) -> None:
        """(Re)connected: the factsheet and a state go out with the next poll."""
        self._factsheet_due = self.factsheet_body is not None
        self._changed = True

    # ----- order progress seen from outside ------------------------------------------------------------------
    @property
    def order_id(self) -> str:
        return self._order.order_id

    @property
    def order_update_id(self) -> int:
        return self._order.update_id

    @property
    def nodes(self) -> list[dict]:
        return self._order.nodes

    @property
    def edges(self) -> list[dict]:
        return self._order.edges

    @property
    def action_states(self) -> list[dict]:
        return [a.state() for a in self.actions]

    def take_init_position(self) -> InitPose | None:
        """The pose an accepted initPosition asks the estimator to take, until the shell answers with
        `init_position_done`."""
        return None if self._init_request is None else self._init_request[0]

    def init_position_done(self, error: str | None = None) -> None:
        """The shell applied the initPosition pose (FINISHED), or could not (FAILED with `error`)."""
        if self._init_request is None:
            return
        action = self._init_request[1]
        self._init_request = None
        if error is None:
            self._finish(action, FINISHED, "pose estimate reset")
        else:
            self._fail(action, "actionError", f"initPosition: {error}")

    # ----- inputs ------------------------------------------------------------------------------------------
    def update_robot(self, t: float, status: RobotStatus) -> None:
        """New robot status: traverses the goal node once within its deviation, advances the actions."""
        # Compared by value: a caller may update one RobotStatus object in place.
        flags = (status.position_initialized, status.field_violation, status.information)
        changed, self._flags = flags != self._flags, flags
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        if status.navigation_error is not None and status.navigation_error != self._nav_error:
            kind, level, text = status.navigation_error
            goal = self.goal()
            self._error(kind, text, (("nodeId", goal.node_id),) if goal is not None else (), level)
        self._nav_error = status.navigation_error
        self.status, self._t = status, t
        goal = self.goal()
        if goal is not None and _finite(status.x, status.y) and \
                math.hypot(status.x - goal.x, status.y - goal.y) <= goal.allowed_deviation_xy:
            self._traverse(self._order.nodes[0])
        self._advance_actions(dt)
        self._changed |= changed

    def receive(self, topic: str, payload: bytes, t: float) -> bool:
        """Handle an incoming message; False (and an error in state) if it was rejected."""
        kind = next((k for k in ("order", "instantActions") if topic == self._topic[k]), None)
        if kind is None:
            return self._reject(Problem("validationError", f"message on unexpected topic {topic}"), "", None)
        try:
            message = decode(payload)
        except PayloadError as exc:
            return self._reject(Problem("validationError", f"{kind}: {exc}"), kind, None)
        problems = self.schemas.errors(kind, message)
        if problems:
            return self._reject(Problem("validationError", f"{kind} violates the schema: "
                                        f"{'; '.join(problems[:3])}"), kind, message)
        if (message["manufacturer"], message["serialNumber"]) != (self.manufacturer, self.serial_number):
            return self._reject(Problem("validationError", f"{kind} addressed to {message['manufacturer']}/"
                                        f"{message['serialNumber']}"), kind, message)
        return self._receive_order(message, t) if kind == "order" else self._instant_actions(message)

    # ----- orders ------------------------------------------------------------------------------------------
    def _receive_order(self, order: dict, t: float) -> bool:
        problem = graph_problem(order) or self._placement_problem(order) or self._action_problem(order)
        if problem:
            return self._reject(problem, "order", order)
        current = self._order
        if order["orderId"] == current.order_id and current.base_end is not None:
            problem = self._update_problem(order)
            if problem is None and order["orderUpdateId"] == current.update_id:
                return True                       # the same update again (§6.6.2: discard, no error)
            if problem:
                return self._reject(problem, "order", order)
            self._stitch(order)
        else:
            problem = self._new_order_problem(order)
            if problem:
                return self._reject(problem, "order", order)
            self._start(order)
        self.errors.clear()
        self._changed = True
        self.update_robot(t, self.status)
        return True

    def _placement_problem(self, order: dict) -> Problem | None:
        for node in order["nodes"]:
            pos = node.get("nodePosition")
            if pos is None:
                return Problem("orderError", f"node {node['nodeId']} has no nodePosition (this robot has no "
                               f"node map)", (("nodeId", node["nodeId"]),))
            if pos["mapId"] != self.map_id:
                return Problem("orderError", f"node {node['nodeId']} is on map {pos['mapId']}, the AGV is on "
                               f"{self.map_id}", (("nodeId", node["nodeId"]),))
        return None

    def _action_problem(self, order: dict) -> Problem | None:
        for scope, items, key in ((NODE, order["nodes"], "nodeId"), (EDGE, order["edges"], "edgeId")):
            for item in items:
                for action in item["actions"]:
                    found = self.registry.problem(action, scope)
                    if found:   # orderError: masters tie an error with an actionId to the order only by this type
                        return Problem("orderError", found[1], ((key, item[key]), ("actionId", action["actionId"]),
                                                                ("actionType", action["actionType"])))
        return None

    def _update_problem(self, order: dict) -> Problem | None:
        """§6.6.2: an update is newer, the order is alive, and it starts on the last base node."""
        current = self._order
        if order["orderUpdateId"] < current.update_id:
            return Problem("orderUpdateError", f"orderUpdateId {order['orderUpdateId']} is older than "
                           f"{current.update_id}")
        if order["orderUpdateId"] == current.update_id:
            return None
        if current.cancelled:
            return Problem("orderUpdateError", f"order {current.order_id} was cancelled; send a new orderId")
        first = min(order["nodes"], key=lambda n: n["sequenceId"])
        end_id, end_seq = current.base_end
        if first["sequenceId"] < end_seq:
            return Problem("orderUpdateError", f"update starts at node {first['nodeId']} (sequenceId "
                           f"{first['sequenceId']}), before the last base node {end_id} ({end_seq}): it resends "
                           f"nodes already released or traversed", (("nodeId", first["nodeId"]),))
        if (first["nodeId"], first["sequenceId"]) != (end_id, end_seq):
            return Problem("orderUpdateError", f"update must start at the last base node {end_id} (sequenceId "
                           f"{end_seq}), not {first['nodeId']} ({first['sequenceId']})",
                           (("nodeId", first["nodeId"]),))
        return None

    def _new_order_problem(self, order: dict) -> Problem | None:
        if not self.status.position_initialized:
            return Problem("orderError", "position not initialized (the robot is still calibrating or has no "
                           "fix); see information")
        if any(n["released"] for n in self._order.nodes) or self._order_actions_running():
            return Problem("orderUpdateError", f"order {self._order.order_id} is still active; wait for it, send "
                           f"an update, or cancel it first")
        first = min(order["nodes"], key=lambda n: n["sequenceId"])
        pos = first["nodePosition"]
        reach = self.reach_deviation_xy or pos.get("allowedDeviationXy") or self.default_deviation_xy
        gap = math.hypot(pos["x"] - self.status.x, pos["y"] - self.status.y)
        if not gap <= reach:                  # also refuses when the pose is not finite
            return Problem("orderError", f"first node {first['nodeId']} is {gap:.2f} m from the AGV, more than the "
                           f"{reach:.2f} m that make it trivially reachable", (("nodeId", first["nodeId"]),))
        return None

    def _start(self, order: dict) -> None:
        self._order = _Order(order["orderId"], order["orderUpdateId"])
        self._traversed = -1
        self.actions = [a for a in self.actions if a.scope == INSTANT]
        self._extend(order)

    def _stitch(self, order: dict) -> None:
        """Keep what is left up to the stitching node, then the update's nodes and edges."""
        current = self._order
        current.update_id = order["orderUpdateId"]
        stitch = current.base_end[1]
        current.nodes = [n for n in current.nodes if n["sequenceId"] < stitch]
        current.edges = [e for e in current.edges if e["sequenceId"] < stitch]
        self.actions = [a for a in self.actions if a.status != WAITING or a.start_seq < stitch]
        self._extend(order)

    def _extend(self, order: dict) -> None:
        current = self._order
        known = {a.spec["actionId"] for a in self.actions}
        nodes = sorted((n for n in order["nodes"] if n["sequenceId"] > self._traversed),
                       key=lambda n: n["sequenceId"])
        edges = sorted((e for e in order["edges"] if e["sequenceId"] > self._traversed),
                       key=lambda e: e["sequenceId"])
        current.nodes += nodes
        current.edges += edges
        released = [n for n in order["nodes"] if n["released"]]
        last = max(released, key=lambda n: n["sequenceId"])
        current.base_end = (last["nodeId"], last["sequenceId"])
        refs = (("topic", "order"), ("orderId", order["orderId"]))
        for node in sorted(order["nodes"], key=lambda n: n["sequenceId"]):
            for spec in node["actions"]:
                if spec["actionId"] not in known:
                    self.actions.insert(self._order_action_count(), Action(
                        spec, NODE, start_seq=node["sequenceId"], refs=refs + (("nodeId", node["nodeId"]),)))
        by_seq = {n["sequenceId"]: n for n in order["nodes"]}
        for edge in edges:
            start = max(s for s in by_seq if s < edge["sequenceId"])
            end = min(s for s in by_seq if s > edge["sequenceId"])
            for spec in edge["actions"]:
                if spec["actionId"] not in known:
                    self.actions.insert(self._order_action_count(), Action(
                        spec, EDGE, start_seq=start, end_seq=end, refs=refs + (("edgeId", edge["edgeId"]),)))

    def _order_action_count(self) -> int:
        return sum(a.scope != INSTANT for a in self.actions)

    def _order_actions_running(self) -> bool:
        return any(a.scope != INSTANT and a.status not in DONE and a.start_seq <= self._traversed
                   for a in self.actions)

    def _traverse(self, node: dict) -> None:
        self._order.nodes.pop(0)
        self.last_node_id, self.last_node_sequence_id = node["nodeId"], node["sequenceId"]
        self._traversed = node["sequenceId"]
        self._order.edges = [e for e in self._order.edges if e["sequenceId"] > node["sequenceId"]]
        self._changed = True

    def goal(self) -> NavGoal | None:
        """The next released node to drive to, or None (no order, finished, paused, a blocking action)."""
        nodes = self._order.nodes
        if self.paused or not nodes or not nodes[0]["released"]:
            return None
        if any(a.blocking and (a.scope == INSTANT or a.start_seq <= self._traversed) for a in self.actions
               if a.scope != EDGE):
            return None
        node = nodes[0]
        pos = node["nodePosition"]
        return NavGoal(node["nodeId"], node["sequenceId"], pos["x"], pos["y"], pos.get("theta"),
                       pos.get("allowedDeviationXy") or self.default_deviation_xy)

    # ----- actions -----------------------------------------------------------------------------------------
    def _advance_actions(self, dt: float) -> None:
        """Start the order actions that are due (HARD ones alone), run and finish what is running."""
        for action in self.actions:
            if action.status == RUNNING:
                action.elapsed += dt
                self._run(action)
        hard_running = any(a.status == RUNNING and a.spec["blockingType"] == "HARD" for a in self.actions)
        for action in self.actions:
            if action.scope == INSTANT or action.status != WAITING or action.start_seq > self._traversed:
                continue
            if self.paused or hard_running:
                break
            if action.spec["blockingType"] == "HARD" and any(a.status == RUNNING for a in self.actions):
                break
            self._begin(action)
            hard_running = action.status == RUNNING and action.spec["blockingType"] == "HARD"

    def _begin(self, action: Action) -> None:
        action.status, action.elapsed, action.samples0 = RUNNING, 0.0, self.status.fingerprint_samples
        self._changed = True
        getattr(self, "_begin_" + action.spec["actionType"])(action)
        self._run(action)

    def _run(self, action: Action) -> None:
        """Finish a running action once its condition holds."""
        kind = action.spec["actionType"]
        if action.status != RUNNING:
            return
        if kind in ("startPause", "cancelOrder") and not self.status.driving:
            self._finish(action, FINISHED, "standing still")
        elif kind == "fingerprintSurvey":
            taken = self.status.fingerprint_samples - action.samples0
            if action.scope == EDGE and self._traversed >= action.end_seq:
                self._finish(action, FINISHED, f"{taken} fingerprint samples along the edge")
            elif action.scope != EDGE and action.elapsed >= _param(action.spec, "duration", DEFAULT_SURVEY_S):
                self._finish(action, FINISHED, f"{taken} fingerprint samples in {action.elapsed:.1f} s")

    def _finish(self, action: Action, status: str, result: str) -> None:
        action.status, action.result = status, result
        self._changed = True

    def _fail(self, action: Action, error_type: str, description: str) -> None:
        self._finish(action, FAILED, description)
        self._error(error_type, description, action.refs + (("actionId", action.spec["actionId"]),
                                                            ("actionType", action.spec["actionType"])))

    def _begin_startPause(self, action: Action) -> None:
        self.paused = True
        for other in self.actions:
            if other.scope != INSTANT and other.status == RUNNING:
                other.status = PAUSED

    def _begin_stopPause(self, action: Action) -> None:
        self.paused = False
        for other in self.actions:
            if other.status == PAUSED:
                other.status = RUNNING
        self._finish(action, FINISHED, "resumed")

    def _begin_cancelOrder(self, action: Action) -> None:
        order = self._order
        if not order.nodes and not any(a.scope != INSTANT and a.status not in DONE for a in self.actions):
            self._fail(action, "noOrderToCancel", "cancelOrder: there is no order to cancel")
            return
        order.nodes, order.edges, order.cancelled = [], [], True
        for other in self.actions:
            if other.scope != INSTANT and other.status not in DONE:
                self._finish(other, FAILED, f"cancelled by {action.spec['actionId']}")

    def _begin_factsheetRequest(self, action: Action) -> None:
        self._factsheet_due = self.factsheet_body is not None
        self._finish(action, FINISHED, "factsheet published")

    def _begin_stateRequest(self, action: Action) -> None:
        self._changed = True
        self._finish(action, FINISHED, "state published")

    def _begin_initPosition(self, action: Action) -> None:
        p = {k: _param(action.spec, k, None) for k in ("x", "y", "theta", "mapId", "lastNodeId")}
        if p["mapId"] != self.map_id:
            self._fail(action, "validationError", f"initPosition on map {p['mapId']}, the AGV is on {self.map_id}")
        elif self.status.driving:
            self._fail(action, "actionError", "initPosition while driving")
        else:
            # INITIALIZING until the shell has handed the pose to the estimator (init_position_done).
            action.status = INITIALIZING
            self._init_request = (InitPose(float(p["x"]), float(p["y"]), float(p["theta"])), action)
            if p["lastNodeId"] is not None:
                self.last_node_id = p["lastNodeId"]

    def _begin_fingerprintSurvey(self, action: Action) -> None:
        if action.scope != EDGE and action.spec["blockingType"] == "NONE" and self.status.driving:
            self._fail(action, "actionError", "fingerprintSurvey at a node needs blockingType SOFT or HARD "
                       "(the robot must stand still)")

    def _instant_actions(self, message: dict) -> bool:
        refs = (("topic", "instantActions"), ("headerId", str(message["headerId"])))
        known = {a.spec["actionId"] for a in self.actions}
        for spec in message["actions"]:
            action = Action(spec, INSTANT, refs=refs)
            self.actions.append(action)
            problem = self.registry.problem(spec, INSTANT)
            if spec["actionId"] in known:
                problem = ("validationError", f"actionId {spec['actionId']} was used before")
            known.add(spec["actionId"])
            if problem:
                self._fail(action, *problem)
            else:
                self._begin(action)
        self._trim_instant()
        self._changed = True
        return True

    def _trim_instant(self) -> None:
        done = [a for a in self.actions if a.scope == INSTANT and a.status in DONE]
        drop = {id(a) for a in done[:max(0, len(done) - MAX_INSTANT_STATES)]}
        self.actions = [a for a in self.actions if id(a) not in drop]

    # ----- errors ------------------------------------------------------------------------------------------
    def _reject(self, problem: Problem, subtopic: str, message: dict | None) -> bool:
        """§7.1 references: the subtopic, the message's headerId, orderId/orderUpdateId, then the culprit."""
        refs = [("topic", subtopic)] if subtopic else []
        if isinstance(message, dict):
            for key in ("headerId", "orderId", "orderUpdateId"):
                if isinstance(message.get(key), (int, str)) and not isinstance(message.get(key), bool):
                    refs.append((key, str(message[key])))
        self._error(problem.error_type, problem.description, tuple(refs) + problem.refs)
        return False

    def _error(self, error_type: str, description: str, refs: tuple[tuple[str, str], ...],
               level: str = "WARNING") -> None:
        self.errors = (self.errors + [{
            "errorType": error_type, "errorLevel": level, "errorDescription": description,
            "errorReferences": [{"referenceKey": k, "referenceValue": v} for k, v in refs]}])[-MAX_ERRORS:]
        self._changed = True

    # ----- outputs -----------------------------------------------------------------------------------------
    def poll(self, t: float) -> list[Outgoing]:
        """factsheet when due; state when something changed or a state period passed; visualization every
        visualization period."""
        out = []
        if self._factsheet_due:
            out.append(self._message("factsheet", self.factsheet_body, t, qos=0, retain=True))
            self._factsheet_due = False
        if self._changed or t - self._last_state >= self.state_period - JITTER:
            out.append(self._message("state", self.state_body(), t))
            self._changed, self._last_state = False, t
        if t - self._last_vis >= self.visualization_period - JITTER:
            out.append(self._message("visualization", self._motion(), t))
            self._last_vis = t
        return out

    def state_body(self) -> dict:
        s = self.status
        battery = {"batteryCharge": _clamp(s.battery_charge, 0.0, 100.0), "charging": bool(s.charging)}
        if s.battery_voltage is not None and _finite(s.battery_voltage):
            battery["batteryVoltage"] = float(s.battery_voltage)
        order = self._order
        body = {
            "orderId": order.order_id, "orderUpdateId": order.update_id,
            "lastNodeId": self.last_node_id, "lastNodeSequenceId": self.last_node_sequence_id,
            "nodeStates": [{k: n[k] for k in ("nodeId", "sequenceId", "released", "nodePosition") if k in n}
                           for n in order.nodes],
            "edgeStates": [{"edgeId": e["edgeId"], "sequenceId": e["sequenceId"], "released": e["released"]}
                           for e in order.edges],
            "driving": s.driving,
            "paused": self.paused,
            "operatingMode": "AUTOMATIC",
            **self._motion(),
            "batteryState": battery,
            "actionStates": self.action_states,
            "errors": list(self.errors),
            "information": [{"infoType": kind, "infoLevel": "INFO", "infoDescription": text}
                            for kind, text in s.information],
            "safetyState": {"eStop": "NONE", "fieldViolation": bool(s.field_violation)},
        }
        return body

    def _motion(self) -> dict:
        """agvPosition and velocity; left out while not finite (a diverged estimate is not sent as NaN)."""
        s = self.status
        out = {}
        if _finite(s.x, s.y, s.theta):
            theta = math.atan2(math.sin(s.theta), math.cos(s.theta))
            pos = {"x": float(s.x), "y": float(s.y), "theta": max(-PI_SCHEMA, min(PI_SCHEMA, theta)),
                   "mapId": self.map_id, "positionInitialized": bool(s.position_initialized),
                   "localizationScore": _clamp(s.localization_score, 0.0, 1.0)}
            if s.deviation_range is not None and _finite(s.deviation_range):
                pos["deviationRange"] = float(s.deviation_range)
            out["agvPosition"] = pos
        if _finite(s.vx, s.vy, s.omega):
            out["velocity"] = {"vx": float(s.vx), "vy": float(s.vy), "omega": float(s.omega)}
        return out

    def _message(self, kind: str, body: dict, t: float, qos: int = 0, retain: bool = False) -> Outgoing:
        self._header_ids[kind] += 1
        message = {"headerId": self._header_ids[kind], "timestamp": timestamp(t), "version": VDA_VERSION,
                   "manufacturer": self.manufacturer, "serialNumber": self.serial_number, **body}
        self.schemas.check(kind, message)
        return Outgoing(self._topic[kind], json.dumps(message, allow_nan=False).encode(), qos, retain)


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _clamp(value: float, lo: float, hi: float) -> float:
    return max(lo, min(hi, float(value))) if _finite(value) else lo


def _param(spec: dict, key: str, default):
    return next((p["value"] for p in spec.get("actionParameters") or [] if p.get("key") == key), default)


def timestamp(t: float) -> str:
    """ISO 8601 UTC with milliseconds, as VDA 5050 asks ("2017-04-15T11:40:03.12Z" style)."""
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
