"""The lead's occupancy map shared over a real Mosquitto as one versioned, retained message: the client plans
around what the map shows, refuses bad messages with a reason while keeping its map, and restarts with it."""
import json
import math
import struct
import zlib

import numpy as np
import pytest

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.fingerprint.map import FingerprintConfig
from assistloc_host.fleet import ReplicaSubscriber, TilePublisher
from assistloc_host.fleet.mqtt import make_client
from assistloc_host.fleet.occupancy_sharing import OccupancyChannel, OccupancyReplica, SharedOccupancy
from assistloc_host.fleet.topics import occupancy_topic
from assistloc_host.localization import Beacon, BeaconTable
from assistloc_host.nav.navigator import Navigator, NavigatorConfig
from assistloc_host.nav.occupancy import FREE, UNKNOWN, OccupancyMap
from assistloc_host.nav.occupancy_codec import (FORMAT_VERSION, MAGIC, MAX_CELLS, MAX_PAYLOAD, OccupancyFormatError,
                                                decode_occupancy, encode_occupancy)
from assistloc_host.nav.occupancy_store import OccupancyStore
from assistloc_host.ranging.detour_mean import AMPLITUDES, OPEN_AMPLITUDES
from assistloc_host.sim.world import Box, Circle, World
from fleet_fixtures import FLEET, address, mosquitto, wait_until  # noqa: F401

RES = 0.05
RADIUS = 0.15
PILLAR = Circle(3.0, 2.05, 0.2)
BOX = Box(3.0, 2.0, 0.4, 0.6)


def hall(*obstacles) -> OccupancyMap:
    """6 m x 4 m at 5 cm, walls on the border, the obstacles rasterised as the lead's SLAM would see them."""
    occupied = np.zeros((80, 120), bool)
    if obstacles:
        occupied |= World([o for o in obstacles if isinstance(o, Box)],
                          [o for o in obstacles if isinstance(o, Circle)]).rasterize(RES, (0.0, 0.0), (80, 120))[0]
    occupied[[0, -1], :] = True
    occupied[:, [0, -1]] = True
    return OccupancyMap.from_occupied(occupied, RES, (0.0, 0.0))


def drive(nav, replica, t_end=60.0, on_step=None):
    """A unicycle at the commanded speeds from (0.5, 2.0) facing +x; the navigator gets every newer map."""
    x, y, yaw, t = 0.5, 2.0, 0.0, 0.0
    trail = []
    while t < t_end and nav.progress.state not in ("done", "failed"):
        received = replica.take_new()
        if received is not None:
            nav.set_map(received)
        if on_step is not None:
            on_step(x)
        v, w = nav.update(t, (x, y, yaw))
        x, y, yaw, t = x + v * math.cos(yaw) * 0.02, y + v * math.sin(yaw) * 0.02, yaw + w * 0.02, t + 0.02
        trail.append((x, y))
    return np.array(trail)


def test_map_published_by_the_lead_reaches_the_client_which_plans_around_what_it_shows(mosquitto, tmp_path):
    """v1 (empty hall) arrives and is planned on; v2, published while the client drives, adds a pillar on its
    straight leg: the client replans round it. Without the map the same leg runs into the pillar."""
    goal = (5.5, 2.0)
    assert World([], [PILLAR]).path_collides(0.5, 2.0, *goal, RADIUS)
    shared = SharedOccupancy(OccupancyStore(tmp_path / "lead.sqlite"))
    assert shared.offer(hall()) and shared.version == 1
    lead = TilePublisher(shared, FLEET, address(mosquitto, "lead"), channel=OccupancyChannel)
    replica = OccupancyReplica.open(tmp_path / "r1.sqlite")
    sub = ReplicaSubscriber(replica, FLEET, address(mosquitto, "r1"), "r1")
    try:
        assert wait_until(lambda: sub.connected.is_set() and lead.connected.is_set())
        assert lead.publish_changed() == 1
        assert wait_until(lambda: replica.tile_version() == 1)
        nav = Navigator()
        nav.set_goals([goal])

        def pillar_appears(x):
            if x > 1.0 and shared.version == 1:
                assert shared.offer(hall(PILLAR)) and lead.publish_changed() == 1
                assert wait_until(lambda: replica.tile_version() == 2)

        trail = drive(nav, replica, on_step=pillar_appears)
    finally:
        sub.close()
        lead.close()
    assert shared.version == 2 and nav.progress.state == "done"
    assert math.dist(trail[-1], goal) <= 0.1
    assert World([], [PILLAR]).clearance(trail[:, 0], trail[:, 1]).min() >= RADIUS
    assert nav.costmap is not None and nav.costmap.occupancy.data[41, 60] != FREE   # the pillar is in its map
    replica.close()


def test_client_without_the_map_drives_into_the_pillar(tmp_path):
    """The baseline of the test above: no map, the straight leg; the trail touches the pillar."""
    replica = OccupancyReplica.open(tmp_path / "none.sqlite")
    nav = Navigator()
    nav.set_goals([(5.5, 2.0)])
    trail = drive(nav, replica)
    assert World([], [PILLAR]).clearance(trail[:, 0], trail[:, 1]).min() < RADIUS
    replica.close()


def forged(header: dict | None = None, drop: tuple[str, ...] = (), head: bytes | None = None,
           body: bytes | None = None, fmt: int = FORMAT_VERSION, magic: bytes = MAGIC) -> bytes:
    """A message built by hand (valid checksum) from a valid one's header with some fields changed."""
    good = encode_occupancy(hall(BOX), 7)
    (length,) = struct.unpack_from("<I", good, 6)
    h = json.loads(good[10:10 + length])
    h.update(header or {})
    for key in drop:
        del h[key]
    head = json.dumps(h).encode() if head is None else head
    return sealed(struct.pack("<4sHI", magic, fmt, len(head)) + head + (good[10 + length:-4] if body is None else body))


def sealed(out: bytes) -> bytes:
    return out + struct.pack("<I", zlib.crc32(out))


def bad_messages() -> dict[str, bytes]:
    good = encode_occupancy(hall(BOX), 7)
    return {
        "more than": bytes(MAX_PAYLOAD + 1),
        "shorter": good[:7],
        "checksum": good[:40] + bytes([good[40] ^ 0x10]) + good[41:],
        "magic": forged(magic=b"PGM5"),
        "format version 2": forged(fmt=2),
        "not JSON": forged(head=b"{resolution: 0.05"),
        "lacks": forged(drop=("resolution",)),
        "JSON object": forged(head=b"[1, 2]"),
        "runs past": sealed(struct.pack("<4sHI", MAGIC, FORMAT_VERSION, 10**4) + b"{}"),
        "cells": forged({"width": MAX_CELLS, "height": 2}),
        "inflates beyond": forged({"width": 10, "height": 10}),
        "not zlib": forged(body=b"P5 not compressed"),
        "thresholds": forged({"free_thresh": 0.9}),
        "rotated": forged({"origin": [0.0, 0.0, 0.5]}),
        "finite": forged({"resolution": "0.05"}),
        "outside 1..": forged({"map_version": 0}),
    }


@pytest.mark.parametrize("reason", list(bad_messages()))
def test_bad_message_is_refused_with_its_reason(reason):
    with pytest.raises(OccupancyFormatError, match=reason):
        decode_occupancy(bad_messages()[reason])


def test_bad_and_stale_messages_leave_the_client_its_map_also_over_the_broker_and_after_a_restart(mosquitto,
                                                                                                  tmp_path):
    lead_map = hall(BOX)
    replica = OccupancyReplica.open(tmp_path / "r1.sqlite")
    assert replica.apply(encode_occupancy(lead_map, 3)) == "map"
    bad = bad_messages()
    for reason, payload in bad.items():
        assert replica.apply(payload) is None
        assert reason in replica.counters.last_error, reason
    assert replica.counters.refused == len(bad) and replica.counters.applied == 1
    assert replica.apply(encode_occupancy(hall(), 2)) is None and replica.counters.stale == 1  # older: stale
    assert replica.version == 3 and np.array_equal(replica.map.data, lead_map.data)

    # Over the broker: the lead's retained v3, then garbage from a forger on the same topic.
    shared = SharedOccupancy()
    shared.version = 2          # the lead's next version is 3, the one the replica holds
    assert shared.offer(lead_map)
    lead = TilePublisher(shared, FLEET, address(mosquitto, "lead"), channel=OccupancyChannel)
    sub = ReplicaSubscriber(replica, FLEET, address(mosquitto, "r1"), "r1")
    forger = make_client(address(mosquitto, "lead"), "lead-forger")
    forger.connect(mosquitto.host, mosquitto.port)
    forger.loop_start()
    try:
        assert wait_until(lambda: sub.connected.is_set() and lead.connected.is_set())
        assert lead.publish_changed() == 1
        assert wait_until(lambda: replica.counters.stale == 2)           # the same version again
        forger.publish(occupancy_topic(FLEET), bad["format version 2"], qos=1).wait_for_publish(5)
        assert wait_until(lambda: replica.counters.refused == len(bad) + 1)
        assert "format version 2, this reader takes 1" in replica.counters.last_error
        assert sub.client.is_connected()
    finally:
        forger.disconnect()
        forger.loop_stop()
        sub.close()
        lead.close()
    assert replica.version == 3 and np.array_equal(replica.map.data, lead_map.data)
    replica.close()

    restarted = OccupancyReplica.open(tmp_path / "r1.sqlite")
    try:
        assert restarted.version == 3 and np.array_equal(restarted.map.data, lead_map.data)
        assert restarted.map.origin == lead_map.origin and restarted.map.resolution == lead_map.resolution
        assert restarted.take_new() is not None and restarted.take_new() is None   # handed over once
    finally:
        restarted.close()


def test_the_lead_versions_its_map_only_when_it_grew_and_continues_after_a_restart(tmp_path):
    store = OccupancyStore(tmp_path / "lead.sqlite")
    shared = SharedOccupancy(store)
    unseen = OccupancyMap(np.full((80, 120), UNKNOWN, np.int8), RES, (0.0, 0.0))
    assert not shared.offer(unseen) and shared.version == 0 and shared.tiles() == []
    part = hall().data.copy()
    part[10:30, 10:30] = UNKNOWN                     # 20 x 20 cells of 5 cm: 1.0 m² of floor not yet seen
    part[10, 10] = FREE
    assert shared.offer(OccupancyMap(part.copy(), RES, (0.0, 0.0))) and shared.version == 1
    assert not shared.offer(hall()) and shared.version == 1    # 1 m² less a cell newly seen: not worth a version
    part[40:60, 40:60] = UNKNOWN
    assert shared.offer(OccupancyMap(part.copy(), RES, (0.0, 0.0))) and shared.version == 2   # 1 m² forgotten
    assert shared.offer(hall(PILLAR)) and shared.version == 3   # an obstacle, however small
    grown = OccupancyMap(np.pad(hall().data, ((0, 4), (0, 0)), constant_values=FREE), RES, (0.0, 0.0))
    assert shared.offer(grown) and shared.version == 4   # covers more cells: a new version whatever changed
    store.close()

    store = OccupancyStore(tmp_path / "lead.sqlite")
    again = SharedOccupancy(store)
    assert again.version == 4 and np.array_equal(again.map.data, grown.data)
    assert again.offer(hall()) and again.version == 5    # never a version the clients already hold
    store.close()


def test_only_clients_plan_on_the_shared_map():
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5), Beacon(3, 3.0, 4.0, 2.5)])
    lead = RobotAgent(AgentConfig(robot_id="lead", role="lead", beacons=beacons))
    with pytest.raises(ValueError, match="does not plan on a shared copy"):
        lead.use_map(hall())
    client = RobotAgent(AgentConfig(robot_id="c", role="client", beacons=beacons))
    client.use_map(hall(BOX))
    assert client.navigator.costmap is not None


def test_the_fingerprint_switch_makes_the_clients_detour_mean_per_obstacle():
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5), Beacon(3, 3.0, 4.0, 2.5)])
    for on in (False, True):
        client = RobotAgent(AgentConfig(robot_id="c", role="client", beacons=beacons,
                                        fingerprint=FingerprintConfig(detour_per_obstacle=on)))
        client.use_map(hall(BOX))
        client.use_map(hall(BOX, Circle(1.0, 1.0, 0.2)))  # a new version, built on the one before
        assert client.range_map.prior_mean.per_obstacle is on


def test_the_fingerprint_switch_lets_the_clients_detour_mean_fit_its_amplitude():
    """On, the client's mean offers the fit every open amplitude at each height (OPEN_AMPLITUDES), also on a new map
    version built on the one before; off, the solid obstacle only (main's models exactly)."""
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5), Beacon(3, 3.0, 4.0, 2.5)])
    for on, amplitudes in ((False, AMPLITUDES), (True, OPEN_AMPLITUDES)):
        client = RobotAgent(AgentConfig(robot_id="c", role="client", beacons=beacons,
                                        fingerprint=FingerprintConfig(detour_open_amplitudes=on)))
        client.use_map(hall(BOX))
        client.use_map(hall(BOX, Circle(1.0, 1.0, 0.2)))
        mean = client.range_map.prior_mean
        assert mean.amplitudes == tuple(amplitudes)
        assert mean.params("1")[1:] == tuple((h, a) for h in mean.heights[1:] for a in amplitudes)
        assert len(mean.params("1")) == 1 + (len(mean.heights) - 1) * len(amplitudes)


def test_the_fingerprint_switch_gives_the_clients_range_map_the_detour_variance():
    beacons = BeaconTable([Beacon(1, 0.0, 0.0, 2.5), Beacon(2, 6.0, 0.0, 2.5), Beacon(3, 3.0, 4.0, 2.5)])
    for on in (False, True):
        client = RobotAgent(AgentConfig(robot_id="c", role="client", beacons=beacons,
                                        fingerprint=FingerprintConfig(detour_variance=on)))
        assert client.range_map.config.detour_variance is on


def test_plans_keep_the_preferred_margin_on_each_leg_where_the_map_leaves_room():
    """A pillar in open floor, then a 0.8 m door: the first leg keeps the extra 0.3 m from the pillar, the door leg
    (too narrow for it) falls back to the plain inflation; with no preferred margin the first leg hugs the pillar."""
    pillar = Circle(1.5, 2.0, 0.2)
    room = hall(pillar)
    data = room.data.copy()
    data[:32, 60] = data[48:, 60] = 100            # a wall at x = 3 m with a door from y = 1.6 to 2.4 m
    room = OccupancyMap(data, RES, room.origin)

    def plan(preferred):
        nav = Navigator(NavigatorConfig(preferred_margin=preferred), occupancy=room)
        nav.set_goals([(2.5, 2.0), (4.5, 2.0)])
        nav.update(0.0, (0.5, 2.0, 0.0))
        assert nav.progress.state == "driving" and nav.path[-1] == (4.5, 2.0)
        first = [(0.5, 2.0)] + nav.path[:nav.path.index((2.5, 2.0)) + 1]
        pts = np.array(first)
        return World([], [pillar]).clearance(*dense(pts).T).min()

    plain = 0.15 + 0.1 + 0.5 * RES                  # robot radius + padding + half a cell
    assert plan(0.0) < plain + 0.3 - RES
    assert plan(0.3) >= plain + 0.3 - RES


def dense(pts, step=RES / 10):
    out = []
    for a, b in zip(pts, pts[1:]):
        n = max(2, int(math.dist(a, b) / step) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(out)


def test_a_leg_beyond_the_map_is_driven_straight_and_the_legs_on_it_are_planned():
    """The lead mapped a 6 x 4 m hall; the client's route leaves it for a node 3 m beyond its east wall: the legs
    inside go round the pillar, the one leaving the map is the straight leg it had without a map (not a failure)."""
    nav = Navigator(NavigatorConfig(), occupancy=hall(PILLAR))
    nav.set_goals([(5.0, 2.0), (9.0, 2.0)])
    nav.update(0.0, (1.0, 2.0, 0.0))
    assert nav.progress.state == "driving", nav.progress.error
    first = [(1.0, 2.0)] + nav.path[:nav.path.index((5.0, 2.0)) + 1]
    assert World([], [PILLAR]).clearance(*dense(np.array(first)).T).min() >= RADIUS  # round the pillar
    assert nav.path[-2:] == [(5.0, 2.0), (9.0, 2.0)]  # beyond the map: straight
