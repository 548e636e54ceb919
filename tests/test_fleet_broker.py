"""Fleet over a real broker: Mosquitto (CI) and the embedded amqtt broker, same users and ACL."""
import json
import socket
import threading
import time

import numpy as np
import paho.mqtt.client as mqtt
import pytest

from assistloc_host.fingerprint import FingerprintMap
from assistloc_host.fleet import (BrokerAddress, EmbeddedBroker, FingerprintReplica, ReplicaSubscriber,
                                  TilePublisher, fleet_rules)
from assistloc_host.fleet.mqtt import make_client
from assistloc_host.fleet.vda5050 import RobotStatus, Vda5050Agent, Vda5050Client, Vda5050Schemas
from fleet_fixtures import FLEET, USERS, Mosquitto, address, free_port, mosquitto, wait_until  # noqa: F401

pytestmark = pytest.mark.broker


class Embedded:
    """The embedded broker behind the same start/stop/password interface as the Mosquitto fixture."""

    host = "127.0.0.1"

    def __init__(self) -> None:
        self.port = free_port()
        self._broker = None

    def start(self) -> None:
        self._broker = EmbeddedBroker(self.host, self.port, USERS, fleet_rules(FLEET)).start()

    def stop(self) -> None:
        if self._broker:
            self._broker.stop()
            self._broker = None

    def password(self, user):
        return USERS[user]


@pytest.fixture(params=["mosquitto", "embedded"])
def broker(request):
    if request.param == "mosquitto":
        yield request.getfixturevalue("mosquitto")
        return
    b = Embedded()
    b.start()
    yield b
    b.stop()



def lead_map(err=(0.3, -0.2), area=((0.0, 3.9), (0.0, 1.9)), n=1500, seed=0, fmap=None):
    rng = np.random.default_rng(seed)
    fmap = fmap or FingerprintMap()
    for i in range(n):
        ref = np.array([rng.uniform(*area[0]), rng.uniform(*area[1])])
        fmap.add_sample(i * 0.1, ref - err, ref, np.eye(2) * 1e-4)
    return fmap


class Collector:
    """A raw paho client recording (topic, payload, retain) for everything on its subscriptions."""

    def __init__(self, broker, user, *filters):
        self.messages = []
        self._lock = threading.Lock()
        # Client ids are bound to the user name (issue 15): USER-..., as the embedded broker requires.
        self.client = make_client(address(broker, user), f"{user}-collector-{time.monotonic_ns()}")
        self.client.on_message = self._message
        ready = threading.Event()
        self.client.on_subscribe = lambda *a: ready.set()
        self.client.on_connect = lambda c, *a: [c.subscribe(f, qos=1) for f in filters]
        self.client.connect(broker.host, broker.port)
        self.client.loop_start()
        assert ready.wait(5), "collector did not subscribe"

    def _message(self, client, userdata, m):
        with self._lock:
            self.messages.append((m.topic, bytes(m.payload), m.retain))

    def topics(self):
        with self._lock:
            return [t for t, _, _ in self.messages]

    def close(self):
        self.client.disconnect()
        self.client.loop_stop()


MARKER_TILE = f"assistloc/{FLEET}/fingerprints/100/9/9"


def retained_tiles_seen_by_a_late_subscriber(broker) -> list[str]:
    """The retained tile topics a new subscriber gets. The lead retains a marker tile first; the broker sends a new
    subscription's retained messages together, so once the marker is in, anything else retained is too (no wait)."""
    lead = make_client(address(broker, "lead"), f"lead-marker-{time.monotonic_ns()}")
    lead.connect(broker.host, broker.port)
    lead.loop_start()
    try:
        lead.publish(MARKER_TILE, b"marker", qos=1, retain=True).wait_for_publish(5)
        late = Collector(broker, "r3", f"assistloc/{FLEET}/fingerprints/#")
        try:
            assert wait_until(lambda: MARKER_TILE in late.topics(), 5), "the retained marker never arrived"
            return [t for t in late.topics() if t != MARKER_TILE]
        finally:
            late.close()
    finally:
        lead.publish(MARKER_TILE, b"", qos=1, retain=True).wait_for_publish(5)  # an empty retained clears it
        lead.disconnect()
        lead.loop_stop()


def test_twenty_clients_receive_tile_updates(broker, tmp_path):
    fmap = lead_map()
    lead = TilePublisher(fmap, FLEET, address(broker, "lead"))
    replicas = [FingerprintReplica(tmp_path / f"r{i}.sqlite") for i in range(1, 21)]
    subs = [ReplicaSubscriber(r, FLEET, address(broker, f"r{i}"), f"r{i}") for i, r in enumerate(replicas, 1)]
    try:
        assert wait_until(lambda: all(s.connected.is_set() for s in subs) and lead.connected.is_set())
        assert lead.publish_changed() == len(fmap.tiles()) == 2
        assert wait_until(lambda: all(r.counters.applied == 2 for r in replicas))
        lead_map(err=(0.1, 0.1), area=((0.0, 1.9), (0.0, 1.9)), n=3000, seed=1, fmap=fmap)   # errors changed
        assert lead.publish_changed() == 1
        key = fmap.tile_of(fmap.cell_key(1.0, 1.0))
        assert wait_until(lambda: all(r.tile_version(key) == fmap.tile_version(key) for r in replicas))
        want = fmap.correction(1.0, 1.0)
        for r in replicas:
            got = r.correction(1.0, 1.0)
            assert got.dx == pytest.approx(want.dx, abs=1e-3) and got.confidence > 0.9
            assert r.counters.refused == 0
    finally:
        for s in subs:
            s.close()
        lead.close()


def test_client_restarted_while_broker_down_uses_replica_then_catches_up(broker, tmp_path):
    fmap = lead_map()
    lead = TilePublisher(fmap, FLEET, address(broker, "lead"))
    replica = FingerprintReplica(tmp_path / "r1.sqlite")
    sub = ReplicaSubscriber(replica, FLEET, address(broker, "r1"), "r1")
    assert wait_until(lambda: sub.connected.is_set() and lead.connected.is_set())
    lead.publish_changed()
    assert wait_until(lambda: replica.counters.applied == 2)
    before = replica.correction(1.0, 1.0)
    sub.close()
    replica.close()

    broker.stop()
    restarted = FingerprintReplica(tmp_path / "r1.sqlite")           # the client reboots, no broker
    fix = restarted.patch((0.7, 1.2), np.eye(2) * 0.01, prior_xy=(1.0, 1.0))
    assert (fix.x, fix.y) == pytest.approx((0.7 + before.dx, 1.2 + before.dy))
    assert fix.confidence > 0.9
    sub = ReplicaSubscriber(restarted, FLEET, address(broker, "r1"), "r1")
    tried = threading.Event()
    sub.client.on_connect_fail = lambda *a: tried.set()  # its first attempt failed: the broker is down
    lead_map(err=(0.1, 0.1), area=((5.0, 5.9), (0.0, 1.9)), n=500, seed=2, fmap=fmap)  # the lead maps on
    assert tried.wait(10)
    assert not sub.connected.is_set() and restarted.correction(5.5, 1.0).confidence == 0.0
    try:
        broker.start()
        assert wait_until(lambda: sub.connected.is_set() and lead.connected.is_set(), 15)
        published = []
        assert wait_until(lambda: published.append(lead.publish_changed()) is None
                          and restarted.correction(5.5, 1.0).confidence > 0.9, 15)
        assert sum(published) >= len(fmap.tiles()) == 3  # after the reconnect every tile again, the new one too
        assert restarted.correction(5.5, 1.0).dx == pytest.approx(0.1, abs=1e-3)
        assert restarted.correction(1.0, 1.0).dx == pytest.approx(before.dx, abs=1e-9)
    finally:
        sub.close()
        lead.close()
        restarted.close()


def test_acl_refuses_tiles_from_robots_and_foreign_state(broker, tmp_path):
    master = Collector(broker, "master", "uagv/v2/#", f"assistloc/{FLEET}/fingerprints/#")
    r1 = make_client(address(broker, "r1"), "r1")
    r1.connect(broker.host, broker.port)
    r1.loop_start()
    spy = Collector(broker, "r1", "uagv/v2/acme/r2/order", "uagv/v2/acme/r1/order")  # r2's orders, and its own
    r2 = Collector(broker, "r2", "uagv/v2/acme/r2/order")
    try:
        r1.publish(f"assistloc/{FLEET}/fingerprints/100/0/0", b"forged tile", qos=1, retain=True).wait_for_publish(5)
        r1.publish("uagv/v2/acme/r2/state", b"{}", qos=1).wait_for_publish(5)
        r1.publish("uagv/v2/acme/r1/state", b"{}", qos=1).wait_for_publish(5)   # allowed: its own state
        master.client.publish("uagv/v2/acme/r2/order", b"{}", qos=1).wait_for_publish(5)
        master.client.publish("uagv/v2/acme/r1/order", b"{}", qos=1).wait_for_publish(5)
        assert wait_until(lambda: "uagv/v2/acme/r1/state" in master.topics())
        assert wait_until(lambda: "uagv/v2/acme/r2/order" in r2.topics())
        assert wait_until(lambda: "uagv/v2/acme/r1/order" in spy.topics())
        # No wait for what must not come: a broker keeps one publisher's order per subscriber (MQTT 3.1.1 4.6), so
        # anything forbidden sent before the allowed message that arrived last would have arrived before it.
        assert [t for t in master.topics() if not t.endswith("/order")] == ["uagv/v2/acme/r1/state"]
        assert spy.topics() == ["uagv/v2/acme/r1/order"]
        assert retained_tiles_seen_by_a_late_subscriber(broker) == []   # no forged retained tile either
        bad = make_client(BrokerAddress(broker.host, broker.port, "r1", "wrong"), "intruder")
        answers = []
        bad.on_connect = lambda c, u, f, reason_code, p: answers.append(reason_code)
        bad.connect(broker.host, broker.port)
        bad.loop_start()
        assert wait_until(lambda: answers, 5)
        bad.disconnect()
        bad.loop_stop()
        assert answers[0].is_failure and not bad.is_connected()
    finally:
        r1.disconnect()
        r1.loop_stop()
        for c in (master, spy, r2):
            c.close()


def test_vda5050_traffic_validates_and_invalid_order_is_rejected(broker):
    schemas = Vda5050Schemas()
    master = Collector(broker, "master", "uagv/v2/#")
    agent = Vda5050Agent("acme", "r1", "maze", schemas)
    robot = Vda5050Client(agent, address(broker, "r1"))
    header = {"timestamp": "2026-01-01T00:00:00.000Z", "version": "2.0.0", "manufacturer": "acme",
              "serialNumber": "r1"}
    # VDA 5050 §6.6: the first node is where the robot stands (trivially reachable), the goal is the next one.
    good = {**header, "headerId": 2, "orderId": "o1", "orderUpdateId": 0,
            "edges": [{"edgeId": "e0", "sequenceId": 1, "released": True, "startNodeId": "n0", "endNodeId": "n1",
                       "actions": []}],
            "nodes": [{"nodeId": "n0", "sequenceId": 0, "released": True, "actions": [],
                       "nodePosition": {"x": 0.0, "y": 0.0, "mapId": "maze"}},
                      {"nodeId": "n1", "sequenceId": 2, "released": True, "actions": [],
                       "nodePosition": {"x": 2.0, "y": 1.0, "mapId": "maze"}}]}
    bad = {**header, "headerId": 1, "orderId": "o0", "orderUpdateId": 0, "edges": [],
           "nodes": [{"nodeId": "n1", "sequenceId": "zero", "released": True, "actions": []}]}
    try:
        assert wait_until(robot.connected.is_set)
        master.client.publish("uagv/v2/acme/r1/order", json.dumps(bad), qos=1)
        goals = []

        def step() -> None:
            goals.append(robot.step(RobotStatus(x=0.0, y=0.0, vx=0.2, battery_charge=87.0)))
            time.sleep(0.1)                                             # the robot's 10 Hz loop

        def rejected() -> bool:
            return any(t.endswith("/state") and b"validationError" in p for t, p, _ in master.messages)

        # The handshake: the robot's state says it refused the order; only then is "not acted on" a result.
        assert wait_until(lambda: step() or rejected(), 10)
        assert all(g is None for g in goals)                            # the invalid order was not acted on
        master.client.publish("uagv/v2/acme/r1/order", json.dumps(good), qos=1)
        assert wait_until(lambda: step() or (goals[-1] is not None and len(goals) >= 26), 10)
        assert (goals[-1].x, goals[-1].y) == (2.0, 1.0)
        sock = robot.client.socket()
        sock.shutdown(socket.SHUT_RDWR)                                 # connection lost without DISCONNECT
        assert wait_until(lambda: any(b'"CONNECTIONBROKEN"' in p for _, p, _ in master.messages), 10)
        assert wait_until(robot.connected.is_set, 10)                   # paho reconnects by itself
        robot.close()
        assert wait_until(lambda: any(b'"OFFLINE"' in p for _, p, _ in master.messages), 10)
    finally:
        master.close()
    kinds = {}
    for topic, payload, _ in master.messages:
        kind = topic.rsplit("/", 1)[1]
        message = json.loads(payload)
        if message == bad:
            continue                                                    # the deliberately invalid order
        assert schemas.errors(kind, message) == [], (topic, message)
        kinds.setdefault(kind, []).append(message)
    assert [c["connectionState"] for c in kinds["connection"]] == ["ONLINE", "CONNECTIONBROKEN", "ONLINE", "OFFLINE"]
    assert len(kinds["visualization"]) >= 15
    states = kinds["state"]
    assert len(states) >= 3
    refused = [s for s in states if any(e["errorType"] == "validationError" for e in s["errors"])]
    assert refused and refused[0]["orderId"] == ""
    assert "sequenceId" in refused[0]["errors"][0]["errorDescription"]
    assert any(s["orderId"] == "o1" and s["batteryState"]["batteryCharge"] == 87.0 and s["nodeStates"]
               for s in states)


def raw_client(broker, user, client_id, will=None, clean_session=True):
    """A paho client that records its CONNACK codes and disconnects; connected in the background."""
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv311,
                    clean_session=clean_session)
    c.username_pw_set(user, broker.password(user))
    c.reconnect_delay_set(min_delay=0.1, max_delay=0.5)
    c.connacks, c.disconnects, c.subacks = [], [], []
    c.on_connect = lambda cl, u, f, rc, p: c.connacks.append(rc)
    c.on_subscribe = lambda cl, u, mid, rcs, p: c.subacks.append(rcs)
    c.on_disconnect = lambda cl, u, f, rc, p: c.disconnects.append(rc)
    if will is not None:
        c.will_set(*will, qos=1, retain=True)
    c.connect(broker.host, broker.port)
    c.loop_start()
    return c


def drop(client):
    client.loop_stop()
    client.disconnect()


def test_a_will_on_a_foreign_topic_never_reaches_anyone(broker):
    """Issue 15: the embedded broker published r1's will onto r2's order topic and onto the retained tiles."""
    r2 = Collector(broker, "r2", "uagv/v2/acme/r2/order")
    master = Collector(broker, "master", "uagv/v2/acme/r1/connection")
    tiles = f"assistloc/{FLEET}/fingerprints/100/0/0"
    own, will = "uagv/v2/acme/r1/connection", b'{"connectionState": "CONNECTIONBROKEN", "test": "will"}'
    wills = [raw_client(broker, "r1", "r1", will=("uagv/v2/acme/r2/order", b'{"forged": 1}')),
             raw_client(broker, "r1", "r1-tiles", will=(tiles, b"forged tile")),
             raw_client(broker, "r1", "r1-own", will=(own, will))]
    try:
        assert wait_until(lambda: all(c.connacks for c in wills), 5)
        for c in wills:             # the legitimate will last: when it arrives the broker has handled the others
            sock = c.socket()
            c.loop_stop()
            if sock is not None:
                sock.close()        # dies without DISCONNECT: the broker would send the will now
        assert wait_until(lambda: (own, will, True) in master.messages or (own, will, False) in master.messages, 10), \
            "the broker never sent r1's own will"
        # One publisher's messages reach a subscriber in order: the master's marker after anything earlier.
        master.client.publish("uagv/v2/acme/r2/order", b'{"marker": 1}', qos=1).wait_for_publish(5)
        assert wait_until(lambda: r2.topics(), 5)
        assert [p for _, p, _ in r2.messages] == [b'{"marker": 1}']
        assert retained_tiles_seen_by_a_late_subscriber(broker) == [], "a will was retained on the tiles"
    finally:
        r2.close()
        master.close()


def test_a_user_cannot_take_over_another_users_client_id(broker):
    """Issue 15: user r1 connecting with client_id=lead kicked the lead off (and took its session)."""
    if isinstance(broker, Mosquitto):
        # Mosquitto binds client ids to user names only when told to (docs/fleet.md).
        broker.stop()
        broker.conf.write_text(broker.conf.read_text() + "use_username_as_clientid true\n")
        broker.start()
    lead = raw_client(broker, "lead", "lead")
    got = []
    lead.on_message = lambda c, u, m: got.append(m.payload)
    tiles = f"assistloc/{FLEET}/fingerprints/100/0/0"
    try:
        assert wait_until(lambda: lead.connacks, 5) and not lead.connacks[0].is_failure
        lead.subscribe(f"assistloc/{FLEET}/fingerprints/#", qos=1)
        assert wait_until(lambda: lead.subacks, 5)
        fake = raw_client(broker, "r1", "lead")
        assert wait_until(lambda: fake.connacks or fake.disconnects, 5)  # the broker has dealt with r1's CONNECT
        # The lead's own round trip after that: a broker that took its session over has closed it by now.
        lead.publish(tiles, b"tile", qos=1).wait_for_publish(5)
        assert wait_until(lambda: got == [b"tile"], 3), "the lead's session (its subscription) was taken over"
        drop(fake)
        assert lead.disconnects == [] and lead.is_connected(), "the lead lost its connection to r1's CONNECT"
    finally:
        drop(lead)


def test_queued_messages_of_a_session_do_not_leak_to_another_user(broker):
    """Issue 15: a message queued for r2's persistent session went to the next client using that client id."""
    # Mosquitto checks the ACL on every delivery (nothing of r2's reaches r1); the embedded broker refuses r1's id.
    r2 = raw_client(broker, "r2", "r2", clean_session=False)
    assert wait_until(lambda: r2.connacks, 5)
    r2.subscribe("uagv/v2/acme/r2/order", qos=1)
    assert wait_until(lambda: r2.subacks, 5)
    drop(r2)
    master = make_client(address(broker, "master"), "master")
    master.connect(broker.host, broker.port)
    master.loop_start()
    master.publish("uagv/v2/acme/r2/order", b'{"secret": 1}', qos=1).wait_for_publish(5)
    master.publish("uagv/v2/acme/r2/order", b'{"secret": 2}', qos=1, retain=True).wait_for_publish(5)
    got = []
    thief = raw_client(broker, "r1", "r2", clean_session=False)
    thief.on_message = lambda c, u, m: got.append(m.topic)
    try:
        assert wait_until(lambda: thief.connacks, 5)
        if not thief.connacks[0].is_failure:
            # A session's queued messages come right after CONNACK; the master's marker, sent after the secrets,
            # comes after them (one publisher's order per subscriber), so when it is in, nothing else is due.
            thief.subscribe("uagv/v2/acme/r1/order", qos=1)
            assert wait_until(lambda: thief.subacks, 5)
            master.publish("uagv/v2/acme/r1/order", b'{"marker": 1}', qos=1).wait_for_publish(5)
            assert wait_until(lambda: got, 5)
            assert got == ["uagv/v2/acme/r1/order"], got  # the marker, and none of r2's secrets before it
        else:
            assert got == [] and not thief.is_connected()  # refused (the embedded broker binds ids to users)
    finally:
        drop(thief)
        master.loop_stop()
        master.disconnect()
