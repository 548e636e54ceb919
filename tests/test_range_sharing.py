"""The range-error map shared as versioned tiles over a real Mosquitto, replicated into SQLite."""
import math
import struct
import zlib

import numpy as np
import pytest

from assistloc_host.fleet import ReplicaSubscriber, TilePublisher
from assistloc_host.fleet.mqtt import make_client
from assistloc_host.fleet.range_sharing import RangeErrorReplica, RangeTiles
from assistloc_host.fleet.topics import map_tile_topic
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap, RangeErrorMapConfig
from assistloc_host.ranging.error_map_store import ErrorMapStore
from assistloc_host.ranging.error_tiles import (MAX_PAYLOAD, RangeTileFormatError, decode_range_tile,
                                                encode_range_tile)
from fleet_fixtures import FLEET, address, mosquitto, wait_until  # noqa: F401

QUERY = [(x, y) for x in np.arange(-0.5, 4.5, 0.37) for y in np.arange(-0.5, 2.5, 0.41)]


def survey(emap, beacons=("1", "2"), area=((0.0, 3.9), (0.0, 1.9)), n=800, seed=0):
    """Pings from random lead poses: beacon 1 a detour zone on a gradient, beacon 2 a constant offset."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        x, y = rng.uniform(*area[0]), rng.uniform(*area[1])
        for b in beacons:
            e = (0.3 * (x > 2.0) + 0.03 * y) if b == "1" else 0.12
            emap.add_error(b, i * 0.1, x, y, e + rng.normal(0.0, 0.03), 0.03 ** 2)
    return emap


def cells_of(emap):
    return {(b, k): c.as_tuple() for b, cs in emap.cells.items() for k, c in cs.items()}


def lookups(emap, beacons=("1", "2")):
    return np.array([emap.lookup(b, x, y) for b in beacons for x, y in QUERY]).ravel()



def test_codec_round_trip_and_refusals():
    emap = survey(RangeErrorMap())
    key = emap.tiles()[0]
    version = emap.tile_version(key)
    payload = encode_range_tile(key, emap.tile_cells(key), emap.config, version)
    tile = decode_range_tile(payload)
    assert tile.key == key and tile.version == version and tile.tile_cells == 10 and tile.cell == 0.2
    assert {k: c.as_tuple() for k, c in tile.cells.items()} == {k: c.as_tuple()
                                                                for k, c in emap.tile_cells(key).items()}

    def resealed(body):
        return body + struct.pack("<I", zlib.crc32(body))

    bad_cell = {next(iter(tile.cells)): CellSums(math.nan, 0.0, 0.0, 1, 0.0, 1)}
    cases = {
        "too short": payload[:10],
        "too long": payload + bytes(MAX_PAYLOAD),
        "checksum": payload[:-5] + bytes([payload[-5] ^ 1]) + payload[-4:],
        "magic": resealed(b"XXXX" + payload[4:-4]),
        "does not match": resealed(payload[:-4 - 46]),          # one cell short of its count
        "non-finite": encode_range_tile(key, bad_cell, emap.config, 1),
        "above the tile": encode_range_tile(key, emap.tile_cells(key), emap.config, version - 1),
    }
    for what, bad in cases.items():
        with pytest.raises(RangeTileFormatError, match=what):
            decode_range_tile(bad)


def test_lead_tiles_replicate_cell_for_cell_newer_replace_older_and_corrupt_are_refused(mosquitto, tmp_path):
    lead_map = survey(RangeErrorMap())
    lead = TilePublisher(lead_map, FLEET, address(mosquitto, "lead"), channel=RangeTiles)
    replica = RangeErrorReplica.open(tmp_path / "r1.sqlite")
    sub = ReplicaSubscriber(replica, FLEET, address(mosquitto, "r1"), "r1")
    forger = make_client(address(mosquitto, "lead"), "lead-forger")
    forger.connect(mosquitto.host, mosquitto.port)
    forger.loop_start()
    try:
        assert wait_until(lambda: sub.connected.is_set() and lead.connected.is_set())
        tiles = {k: lead_map.tile_version(k) for k in lead_map.tiles()}
        assert len(tiles) == 2 * 2 and lead.publish_changed() == 4       # 2 beacons x 4 x 2 m in 2 x 2 m tiles
        assert wait_until(lambda: replica.counters.applied == 4)
        assert replica.flush() == 4
        assert cells_of(replica.map) == cells_of(lead_map)
        lead_map.fit_prior()
        assert lookups(replica.map) == pytest.approx(lookups(lead_map), rel=1e-9, abs=1e-12)

        # The lead maps on in one tile: only that tile goes out, and its new version replaces the held one.
        key = ("1", (1, 0))
        older = RangeTiles(lead_map, FLEET).message(key, lead_map.tile_version(key))
        survey(lead_map, beacons=("1",), area=((2.1, 3.9), (0.1, 1.9)), n=200, seed=5)
        assert lead.publish_changed() == 1
        assert wait_until(lambda: replica.counters.applied == 5)
        assert replica.flush() == 1 and cells_of(replica.map) == cells_of(lead_map)

        # An older snapshot of that tile (a stale retained copy) is counted stale and changes nothing.
        forger.publish(older[0], older[1], qos=1).wait_for_publish(5)
        assert wait_until(lambda: replica.counters.stale == 1)
        # A corrupt one (NaN sums, a valid checksum) and garbage are refused and counted, never applied.
        nan = encode_range_tile(key, {(15, 0): CellSums(1.0, math.nan, 0.0, 1, 0.0, 10**6)}, lead_map.config,
                                10**6)
        forger.publish(older[0], nan, qos=1).wait_for_publish(5)
        forger.publish(map_tile_topic("range-errors", FLEET, "1", 7, 7), b"\x00garbage", qos=1).wait_for_publish(5)
        assert wait_until(lambda: replica.counters.refused == 2)
        assert "too short" in replica.counters.last_error
        assert replica.flush() == 0 and replica.counters.applied == 5
        assert cells_of(replica.map) == cells_of(lead_map)
        assert sub.client.is_connected()      # the subscriber lives on
    finally:
        forger.disconnect()
        forger.loop_stop()
        sub.close()
        lead.close()
    replica.close()

    # The client restarts with no broker: its replica comes back from SQLite, equal to the lead's map.
    restarted = RangeErrorReplica.open(tmp_path / "r1.sqlite")
    try:
        assert cells_of(restarted.map) == cells_of(lead_map)
        assert restarted.map.version == lead_map.version
        lead_map.fit_prior()
        assert lookups(restarted.map) == pytest.approx(lookups(lead_map), rel=1e-9, abs=1e-12)
        assert restarted.tile_version(key) == lead_map.tile_version(key)
    finally:
        restarted.close()


def test_replica_refuses_a_tile_of_another_grid(tmp_path):
    lead_map = survey(RangeErrorMap(RangeErrorMapConfig(cell=0.1)), n=50)
    replica = RangeErrorReplica(ErrorMapStore(tmp_path / "r.sqlite"))
    key = lead_map.tiles()[0]
    _, payload = RangeTiles(lead_map, FLEET).message(key, lead_map.tile_version(key))
    assert replica.apply(payload) is None and replica.counters.refused == 1
    assert "0.1 m cells" in replica.counters.last_error and not replica.map.cells
    replica.close()


def test_background_refit_leaves_the_map_usable_and_puts_in_the_same_prior(tmp_path):
    lead_map = survey(RangeErrorMap())
    channel = RangeTiles(lead_map, FLEET)
    replica = RangeErrorReplica(ErrorMapStore(tmp_path / "r.sqlite"))
    for key in lead_map.tiles():
        assert replica.apply(channel.message(key, lead_map.tile_version(key))[1]) == key
    assert replica.flush(background=True) == 4
    assert cells_of(replica.map) == cells_of(lead_map)   # the cells are in at once, the prior follows
    assert wait_until(lambda: not replica.fitting(), 30)
    assert replica.map.hyper == {}                       # put in by the map's own thread only
    assert replica.flush(background=True) == 0
    lead_map.fit_prior()
    assert replica.map.hyper.keys() == lead_map.hyper.keys()
    for b, ((c, a, s), var, ell, physical, _, _) in lead_map.hyper.items():   # equal up to the order cells are summed in
        assert [*replica.map.hyper[b][0], *replica.map.hyper[b][1:3]] == pytest.approx([c, a, s, var, ell], rel=1e-9)
        assert replica.map.hyper[b][3] is physical is None  # no occupancy map: no physical mean
    assert lookups(replica.map) == pytest.approx(lookups(lead_map), rel=1e-9, abs=1e-12)
    replica.close()
