"""The cell-GP maps on the fleet's tile mechanism (fleet.sharing): their channel and their client replica, for the
range-error map (range-errors/<beacon>/<tx>/<ty>) and the magnetic map (magnetic/<component>/<tx>/<ty>)."""
from __future__ import annotations

import threading
from functools import partial
from pathlib import Path

from ..localization.magnetic_map import MagneticMap
from ..ranging.error_map import CellGPMap, CellKey, CellMapConfig, CellSums, RangeErrorMap, RangeTileKey
from ..ranging.error_map_store import ErrorMapStore
from ..ranging.error_tiles import RangeTileFormatError, decode_range_tile, encode_range_tile
from .sharing import ReplicaCounters
from .topics import map_tile_filter, map_tile_topic


class RangeTiles:
    """The per-beacon range-error map as it travels: ranging.error_tiles codec, range-errors/<beacon>/<tx>/<ty>."""

    topic = staticmethod(partial(map_tile_topic, "range-errors"))

    def __init__(self, emap: CellGPMap, fleet: str) -> None:
        self.emap = emap
        self.fleet = fleet

    def tiles(self) -> list[RangeTileKey]:
        return self.emap.tiles()

    def tile_version(self, key: RangeTileKey) -> int:
        return self.emap.tile_version(key)

    def message(self, key: RangeTileKey, version: int) -> tuple[str, bytes]:
        beacon, (tx, ty) = key
        payload = encode_range_tile(key, self.emap.tile_cells(key), self.emap.config, version)
        return self.topic(self.fleet, beacon, tx, ty), payload


class MagneticTiles(RangeTiles):
    """The magnetic map as it travels: the same codec, one channel per field component, magnetic/<c>/<tx>/<ty>."""

    topic = staticmethod(partial(map_tile_topic, "magnetic"))


class RangeErrorReplica:
    """Client side core: a RangeErrorMap mirrored from tiles and persisted in an ErrorMapStore.

    `apply` (the subscriber's thread) checks a tile and queues it if it is newer than what is held or queued;
    `flush` (the thread that reads the map, which takes no lock) installs the queue, commits it to SQLite and
    refits each beacon's GP prior once for the whole batch (`fit_prior` costs far more than a tile: 0.16-0.25 s,
    up to 13 s on a loaded machine, for a 16 x 10 m floor of six beacons; bench/range_tiles.py).
    `flush(background=True)`, for a control loop, fits on a worker thread over a copy of the cells and puts the
    fitted prior in at a later flush; until then the map keeps its prior.
    """

    flushes_itself = False
    topic_filter = staticmethod(partial(map_tile_filter, "range-errors"))
    kind: type[CellGPMap] = RangeErrorMap

    def __init__(self, store: ErrorMapStore, emap: CellGPMap | None = None) -> None:
        """emap: the map to fill (an agent's); None: the store's content."""
        self.store = store
        self.map = emap if emap is not None else store.load()
        self.config = self.map.config
        if self.map.cells:
            self.map.fit_prior()
        self.counters = ReplicaCounters()
        self._lock = threading.Lock()
        self._versions = {k: self.map.tile_version(k) for k in self.map.tiles()}  # held or queued
        self._pending: dict[RangeTileKey, dict[CellKey, CellSums]] = {}
        self._fitter: threading.Thread | None = None
        self._fitted: dict | None = None     # a worker's result, waiting for the map's thread
        self._refit = False                  # cells arrived that no fit has seen yet

    @classmethod
    def open(cls, path: str | Path, config: CellMapConfig | None = None) -> RangeErrorReplica:
        """The replica a client restarts with: whatever its SQLite file holds."""
        return cls(ErrorMapStore(path, config, kind=cls.kind))

    def apply(self, payload: bytes) -> RangeTileKey | None:
        """Queue a tile snapshot if it is valid, matches this map and is newer; returns its key if queued."""
        try:
            tile = decode_range_tile(payload)
        except RangeTileFormatError as exc:
            self.counters.refuse(str(exc))
            return None
        c = self.config
        if abs(tile.cell - c.cell) > 1e-9 or tile.tile_cells != c.tile_cells:
            self.counters.refuse(f"range tile {tile.key} has {tile.cell} m cells, {tile.tile_cells} per edge; "
                                 f"replica has {c.cell} m, {c.tile_cells}")
            return None
        wild = [k for k, s in tile.cells.items() if abs(s.mean) > c.max_error]
        if wild:   # the lead drops such errors as blunders: no cell of its can hold one
            self.counters.refuse(f"tile {tile.key}: cell {wild[0]} mean {tile.cells[wild[0]].mean:.3g} beyond "
                                 f"max_error {c.max_error}")
            return None
        with self._lock:
            if tile.version <= self._versions.get(tile.key, 0):
                self.counters.stale += 1
                return None
            self._versions[tile.key] = tile.version
            self._pending[tile.key] = tile.cells
            self.counters.applied += 1
        return tile.key

    def tile_version(self, key: RangeTileKey) -> int:
        """The version held or queued (0: none)."""
        with self._lock:
            return self._versions.get(key, 0)

    def flush(self, background: bool = False) -> int:
        """Install the queued tiles into the map, commit them and refit the prior; returns how many tiles.

        The lead only ever adds to a cell, so a newer tile holds every cell of an older one: installing its
        cells over the held ones leaves the tile equal to the lead's."""
        if not background and self._fitter is not None:
            self._fitter.join()           # its older result must not replace the fit made here
        with self._lock:
            pending, self._pending = self._pending, {}
        for (beacon, _), cells in sorted(pending.items()):
            for key, sums in sorted(cells.items()):
                self.map.put_cell(beacon, key, sums)
        if pending:
            self.store.sync(self.map)
            self._refit = True
        if self._fitter is not None and not self._fitter.is_alive():
            self._fitter = None
            if self._fitted is not None:
                self.map.use_prior(self._fitted)
                self._fitted = None
        if self._refit and not background:
            self.map.fit_prior()
            self._refit = False
        elif self._refit and self._fitter is None:
            # received cells are never changed in place, only replaced: a shallow copy is a snapshot
            # the map's own config: the agent may have set a switch on it since (`detour_variance`)
            snapshot = type(self.map)(self.map.config, self.map.prior_mean)
            snapshot.cells = {b: dict(cs) for b, cs in self.map.cells.items()}
            self._fitter = threading.Thread(target=self._fit, args=(snapshot,), name="range-prior-fit", daemon=True)
            self._fitter.start()
            self._refit = False
        return len(pending)

    def refit(self) -> None:
        """Have the next flush refit the prior (the map's physical mean changed)."""
        self._refit = True

    def _fit(self, snapshot: RangeErrorMap) -> None:
        self._fitted = snapshot.fitted_prior()

    def fitting(self) -> bool:
        """Whether a background fit is still running (its result goes in at the next flush after it ends)."""
        return self._fitter is not None and self._fitter.is_alive()

    def close(self) -> None:
        self.flush()
        self.store.close()


class MagneticReplica(RangeErrorReplica):
    """Client side core of the magnetic map: a MagneticMap mirrored from its tiles into an ErrorMapStore."""

    topic_filter = staticmethod(partial(map_tile_filter, "magnetic"))
    kind = MagneticMap
