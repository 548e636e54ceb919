"""Map sharing over MQTT: the lead publishes retained tile snapshots, clients keep a SQLite replica.

One mechanism for every map with versioned tiles. A channel (`FingerprintTiles`, `range_sharing.RangeTiles`)
says what a map's tiles are, their versions, and each tile as (topic, payload); the cores (`TileOutbox`, the
replicas `FingerprintReplica`, `range_sharing.RangeErrorReplica`) take and return bytes; the paho shells
(`TilePublisher`, `ReplicaSubscriber`) move them. A client corrects from its replica, so it needs no network per
fix and keeps working from the last map while the broker is unreachable; when the broker returns, the
re-subscription delivers the retained tiles and every newer tile is applied.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Protocol

from ..fingerprint import (Correction, FingerprintConfig, FingerprintMap, FingerprintStore, PatchedFix,
                           TileFormatError, decode_tile, encode_tile)
from ..fingerprint.map import TileKey
from .mqtt import BrokerAddress, make_client
from .topics import map_tile_filter, map_tile_topic


class TileChannel(Protocol):
    """A map with versioned tiles as it travels: its tiles, their versions, one tile as (topic, payload)."""

    def tiles(self) -> Iterable[Hashable]: ...

    def tile_version(self, key: Any) -> int: ...

    def message(self, key: Any, version: int) -> tuple[str, bytes]: ...


class Replica(Protocol):
    """A client's copy of a shared map: `apply` a payload (any thread), `flush` it to SQLite."""

    flushes_itself: bool   # True: the subscriber may flush from its own thread; False: the map's owner flushes

    def topic_filter(self, fleet: str) -> str: ...

    def apply(self, payload: bytes) -> Hashable | None: ...

    def flush(self) -> Any: ...


class FingerprintTiles:
    """The fix-domain fingerprint map as it travels: fingerprint.tiles codec, fingerprints/<res>/<tx>/<ty>."""

    def __init__(self, fmap: FingerprintMap, fleet: str) -> None:
        self.fmap = fmap
        self.fleet = fleet
        self._res_mm = int(round(fmap.config.resolution * 1000))

    def tiles(self) -> list[TileKey]:
        return self.fmap.tiles()

    def tile_version(self, key: TileKey) -> int:
        return self.fmap.tile_version(key)

    def message(self, key: TileKey, version: int) -> tuple[str, bytes]:
        payload = encode_tile(key, self.fmap.tile_cells(key), self.fmap.config, version)
        return map_tile_topic("fingerprints", self.fleet, self._res_mm, key[0], key[1]), payload


class TileOutbox:
    """Lead side core: every tile whose version grew since it was last taken, as (topic, payload)."""

    def __init__(self, source, fleet: str, channel: Callable[[Any, str], TileChannel] = FingerprintTiles) -> None:
        """source: the map; channel: how that kind of map travels (made from the map and the fleet)."""
        self.channel = channel(source, fleet)
        self._sent: dict[Hashable, int] = {}

    def resend_all(self) -> None:
        """Forget what was sent (the broker restarted and may have lost its retained tiles)."""
        self._sent.clear()

    def take(self) -> list[tuple[str, bytes]]:
        out = []
        for key in self.channel.tiles():
            version = self.channel.tile_version(key)
            if version > self._sent.get(key, 0):
                out.append(self.channel.message(key, version))
                self._sent[key] = version
        return out


@dataclass
class ReplicaCounters:
    applied: int = 0
    stale: int = 0
    refused: int = 0
    last_error: str = ""

    def refuse(self, reason: str) -> None:
        self.refused += 1
        self.last_error = reason


class FingerprintReplica:
    """Client side core: a FingerprintMap mirrored from tiles and persisted in SQLite. Thread-safe.

    `apply` only updates the map; `flush` writes it to SQLite. Tiles applied but not yet flushed when the
    client dies come back from the broker's retained copies on the next connect.
    """

    flushes_itself = True          # every access takes the lock
    topic_filter = staticmethod(partial(map_tile_filter, "fingerprints"))

    def __init__(self, path: str | Path, config: FingerprintConfig | None = None) -> None:
        self.store = FingerprintStore(path, config)
        self.map = self.store.load()
        self.config = self.map.config
        self.counters = ReplicaCounters()
        self._lock = threading.Lock()

    def apply(self, payload: bytes) -> TileKey | None:
        """Install a tile snapshot if it is valid, matches this map and is newer; returns its key if applied."""
        try:
            tile = decode_tile(payload)
        except TileFormatError as exc:
            self.counters.refuse(str(exc))
            return None
        c = self.config
        if (abs(tile.resolution - c.resolution) > 1e-9 or tile.tile_cells != c.tile_cells
                or tile.reference != c.reference):
            self.counters.refuse(f"tile {tile.key} is {tile.resolution} m / {tile.tile_cells} cells / "
                                 f"{tile.reference}, replica is {c.resolution} m / {c.tile_cells} / {c.reference}")
            return None
        with self._lock:
            if tile.version <= self.map.tile_version(tile.key):
                self.counters.stale += 1
                return None
            self.map.replace_tile(tile.key, tile.cells)
            self.counters.applied += 1
        return tile.key

    def flush(self) -> None:
        """Write the tiles applied since the last flush to SQLite."""
        with self._lock:
            self.store.sync(self.map)

    def tile_version(self, key: TileKey) -> int:
        with self._lock:
            return self.map.tile_version(key)

    def tiles(self) -> list[TileKey]:
        with self._lock:
            return self.map.tiles()

    def correction(self, x: float, y: float) -> Correction:
        with self._lock:
            return self.map.correction(x, y)

    def patch(self, got_xy, got_cov, prior_xy=None) -> PatchedFix:
        with self._lock:
            return self.map.patch(got_xy, got_cov, prior_xy)

    def close(self) -> None:
        self.flush()
        self.store.close()


class TilePublisher:
    """Lead side shell: publishes changed tiles retained with QoS 1, and all tiles again on every (re)connect.

    source is the map, channel how it travels (FingerprintTiles, range_sharing.RangeTiles). Call
    `publish_changed()` from the lead's loop after feeding the map (the map is not locked: call it from the
    thread that feeds the map). Republishing on connect restores the retained tiles of a broker that restarted
    without persistence.
    """

    def __init__(self, source, fleet: str, address: BrokerAddress, client_id: str = "lead",
                 channel: Callable[[Any, str], TileChannel] = FingerprintTiles) -> None:
        self.outbox = TileOutbox(source, fleet, channel)
        self.connected = threading.Event()
        self._lock = threading.Lock()
        self._resend = False
        self.client = make_client(address, client_id)
        self.client.on_connect = self._connected
        self.client.on_disconnect = lambda *a: self.connected.clear()
        self.client.connect_async(address.host, address.port, keepalive=30)
        self.client.loop_start()

    def _connected(self, client, userdata, flags, reason_code, properties) -> None:
        if not reason_code.is_failure:
            with self._lock:
                self._resend = True
            self.connected.set()

    def publish_changed(self) -> int:
        """Publish every tile changed since the last call (every tile after a reconnect); returns how many."""
        if not self.connected.is_set():
            return 0                      # keep them pending: the outbox still holds them as unsent
        with self._lock:
            if self._resend:
                self.outbox.resend_all()
                self._resend = False
        items = self.outbox.take()
        for topic, payload in items:
            self.client.publish(topic, payload, qos=1, retain=True)
        return len(items)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


class ReplicaSubscriber:
    """Client side shell: subscribes to the fleet's tiles of the replica's kind and feeds it; reconnects by itself.

    A replica that `flushes_itself` is flushed to SQLite `flush_delay` seconds after a tile arrives, so a burst
    of tiles costs one commit and the receive path stays short; any other is flushed by its map's owner.
    """

    def __init__(self, replica: Replica, fleet: str, address: BrokerAddress, client_id: str,
                 on_tile: Callable[[Hashable, float], None] | None = None, flush_delay: float = 0.5) -> None:
        self.replica = replica
        self.flush_delay = flush_delay
        self._flush_timer: threading.Timer | None = None
        self._timer_lock = threading.Lock()
        self.connected = threading.Event()
        self._filter = replica.topic_filter(fleet)
        self._on_tile = on_tile
        self.client = make_client(address, client_id)
        self.client.on_connect = self._connected
        self.client.on_disconnect = lambda *a: self.connected.clear()
        self.client.on_message = self._message
        self.client.connect_async(address.host, address.port, keepalive=30)
        self.client.loop_start()

    def _connected(self, client, userdata, flags, reason_code, properties) -> None:
        if not reason_code.is_failure:
            client.subscribe(self._filter, qos=1)
            self.connected.set()

    def _message(self, client, userdata, message) -> None:
        received = time.perf_counter()
        key = self.replica.apply(message.payload)
        if key is None:
            return
        if self._on_tile is not None:
            self._on_tile(key, received)
        if not self.replica.flushes_itself:
            return
        with self._timer_lock:
            if self._flush_timer is None:
                self._flush_timer = threading.Timer(self.flush_delay, self._flush)
                self._flush_timer.daemon = True
                self._flush_timer.start()

    def _flush(self) -> None:
        with self._timer_lock:
            self._flush_timer = None
        self.replica.flush()

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
        with self._timer_lock:
            timer, self._flush_timer = self._flush_timer, None
        if timer is not None:
            timer.cancel()
            self.replica.flush()
