"""The lead's SLAM occupancy map on the fleet's sharing mechanism (fleet.sharing): one retained, versioned message
on occupancy/map (nav.occupancy_codec), a new version when the map has grown; the client's replica persists the
last valid one (nav.occupancy_store) and hands it to its navigator."""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from ..nav.occupancy import OCCUPIED, UNKNOWN, OccupancyMap
from ..nav.occupancy_codec import OccupancyFormatError, decode_occupancy, encode_occupancy, same_grid
from ..nav.occupancy_store import OccupancyStore
from .sharing import ReplicaCounters
from .topics import occupancy_topic

MAP_KEY = "map"  # the one "tile" of the channel: the map frame's grid
# m²: newly observed (or forgotten) floor worth a new version; a change of obstacles always is one. The shell offers
# a snapshot at most every OCCUPANCY_PERIOD, so even a lidar speckling on walls sends a few kB per period.
MIN_CHANGED_AREA = 1.0


class SharedOccupancy:
    """Lead side core: the map as the fleet has it. `offer` a fresh snapshot; it becomes a new version when it
    covers other cells, when an obstacle cell appeared or went, or when at least MIN_CHANGED_AREA of floor changed
    between unknown and free since the last version. With a store, versions continue across restarts of the lead."""

    def __init__(self, store: OccupancyStore | None = None, min_changed_area: float = MIN_CHANGED_AREA) -> None:
        self.store = store
        self.min_changed_area = min_changed_area
        held = store.load() if store is not None else None
        self.map: OccupancyMap | None = held.map if held is not None else None
        self.version = held.version if held is not None else 0
        self.payload: bytes | None = encode_occupancy(self.map, self.version) if held is not None else None

    def offer(self, omap: OccupancyMap) -> bool:
        """Take this snapshot as the next version if it grew or its obstacles changed; returns whether it did."""
        if self.map is not None and same_grid(self.map, omap):
            obstacles = np.any((self.map.data == OCCUPIED) != (omap.data == OCCUPIED))
            floor = np.count_nonzero(self.map.data != omap.data) * omap.resolution ** 2
            if not obstacles and floor < self.min_changed_area:
                return False
        elif not np.any(omap.data != UNKNOWN):
            return False  # nothing observed yet
        self.version += 1
        self.map = omap
        self.payload = encode_occupancy(omap, self.version)
        if self.store is not None:
            self.store.save(self.version, self.payload)
        return True

    def tiles(self) -> list[str]:
        return [MAP_KEY] if self.version else []

    def tile_version(self, key: str) -> int:
        return self.version


class OccupancyChannel:
    """The shared map as it travels: one retained message on assistloc/<fleet>/occupancy/map."""

    def __init__(self, source: SharedOccupancy, fleet: str) -> None:
        self.source = source
        self.fleet = fleet

    def tiles(self) -> list[str]:
        return self.source.tiles()

    def tile_version(self, key: str) -> int:
        return self.source.tile_version(key)

    def message(self, key: str, version: int) -> tuple[str, bytes]:
        return occupancy_topic(self.fleet), self.source.payload


class OccupancyReplica:
    """Client side core: the newest valid map received, persisted; `take_new` hands it to the navigator's thread.

    A payload that does not decode, or is not newer than the held map, is counted (refused with its reason, or
    stale) and changes nothing: the client keeps planning on the map it had."""

    flushes_itself = True   # every access takes the lock

    def __init__(self, store: OccupancyStore) -> None:
        self.store = store
        held = store.load()
        self.map: OccupancyMap | None = held.map if held is not None else None
        self.version = held.version if held is not None else 0
        # the held map's message as received, for a recorder (one loaded from the store re-encoded, as SharedOccupancy)
        self.payload: bytes | None = encode_occupancy(self.map, self.version) if held is not None else None
        self.counters = ReplicaCounters()
        self._lock = threading.Lock()
        self._unsaved: tuple[int, bytes] | None = None
        self._new = self.map is not None   # a restarted client plans on its stored map at once

    @classmethod
    def open(cls, path: str | Path) -> OccupancyReplica:
        return cls(OccupancyStore(path))

    @staticmethod
    def topic_filter(fleet: str) -> str:
        return occupancy_topic(fleet)

    def apply(self, payload: bytes) -> str | None:
        """Hold the map if the message is valid and newer; returns MAP_KEY if it was taken."""
        try:
            msg = decode_occupancy(payload)
        except OccupancyFormatError as exc:
            self.counters.refuse(f"occupancy map refused: {exc}")
            return None
        with self._lock:
            if msg.version <= self.version:
                self.counters.stale += 1
                return None
            self.map, self.version, self.payload = msg.map, msg.version, bytes(payload)
            self._unsaved = (msg.version, bytes(payload))
            self._new = True
            self.counters.applied += 1
        return MAP_KEY

    def tile_version(self, key: str = MAP_KEY) -> int:
        with self._lock:
            return self.version

    def take_new(self) -> OccupancyMap | None:
        """The map if it changed since the last call (or since opening the store), else None."""
        with self._lock:
            if not self._new:
                return None
            self._new = False
            return self.map

    def flush(self) -> None:
        with self._lock:
            unsaved, self._unsaved = self._unsaved, None
        if unsaved is not None:
            self.store.save(*unsaved)

    def close(self) -> None:
        self.flush()
        self.store.close()

