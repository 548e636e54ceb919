"""SQLite (WAL) persistence of a cell-GP map (the range-error map, the magnetic map), as `fingerprint.store` does it
for the fix map: one row per (channel, cell) with its pooled sums, each stamped with the map version of its last
change; committed at least once a commit period, so a killed writer loses at most one period. The file names the
map's kind; another kind's file is refused. A file from before the cells' reference covariance
(`CellSums.wrxx` ..) gets its three columns when opened, 0 in the cells it holds."""

from __future__ import annotations

import sqlite3
import threading
from dataclasses import fields
from pathlib import Path

from assistloc_host.ranging.error_map import CellGPMap, CellKey, CellMapConfig, CellSums, RangeErrorMap

SCHEMA_VERSION = 1
_CONFIG_KEYS = tuple(f.name for f in fields(CellMapConfig))
_COLUMNS = "w, we, we2, n, t, version, wrxx, wrxy, wryy"
_REFERENCE_COLUMNS = ("wrxx", "wrxy", "wryy")  # added after schema 1's first files: added to a file without them


class ErrorMapStoreError(RuntimeError):
    """The database does not hold a map of the requested kind compatible with the requested configuration."""


class ErrorMapStore:
    def __init__(self, path: str | Path, config: CellMapConfig | None = None, commit_period: float = 0.5,
                 kind: type[CellGPMap] = RangeErrorMap):
        """kind: the map class the file holds (its config_class is the configuration's)."""
        self.path = Path(path)
        self.kind = kind
        self.commit_period = commit_period
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
        except sqlite3.DatabaseError as e:
            raise ErrorMapStoreError(f"{self.path}: not a range-error map database ({e})") from None
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        self._db.execute("CREATE TABLE IF NOT EXISTS range_cells (beacon TEXT NOT NULL, ix INTEGER NOT NULL, "
                         "iy INTEGER NOT NULL, w REAL, we REAL, we2 REAL, n INTEGER, t REAL, version INTEGER, "
                         "wrxx REAL NOT NULL DEFAULT 0, wrxy REAL NOT NULL DEFAULT 0, wryy REAL NOT NULL DEFAULT 0, "
                         "PRIMARY KEY (beacon, ix, iy)) WITHOUT ROWID")
        self._db.execute("CREATE INDEX IF NOT EXISTS range_cells_version ON range_cells (version)")
        self.config = self._check_config(config)
        have = {row[1] for row in self._db.execute("PRAGMA table_info(range_cells)")}
        for column in _REFERENCE_COLUMNS:
            if column not in have:
                self._db.execute(f"ALTER TABLE range_cells ADD COLUMN {column} REAL NOT NULL DEFAULT 0")
        self._last_commit = float("-inf")

    def _check_config(self, config: CellMapConfig | None) -> CellMapConfig:
        meta = dict(self._db.execute("SELECT key, value FROM meta"))
        kind = self.kind.__name__
        if not meta:
            config = config or self.kind.config_class()
            rows = [("schema", str(SCHEMA_VERSION)), ("version", "0"), ("kind", kind)]
            rows += [(k, repr(getattr(config, k))) for k in _CONFIG_KEYS]
            self._db.executemany("INSERT INTO meta VALUES (?, ?)", rows)
            return config
        if meta.get("schema") != str(SCHEMA_VERSION):
            raise ErrorMapStoreError(f"{self.path}: range-error map schema {meta.get('schema')!r}, "
                                     f"expected {SCHEMA_VERSION}")
        if meta.get("kind", RangeErrorMap.__name__) != kind:  # files from before the kind row: range maps
            raise ErrorMapStoreError(f"{self.path} holds a {meta.get('kind')}, not a {kind}")
        stored = {k: meta.get(k) for k in _CONFIG_KEYS}
        if config is None:
            types = {f.name: f.type for f in fields(CellMapConfig)}
            conv = {"float": float, "int": int}
            return self.kind.config_class(**{k: conv[types[k]](v) for k, v in stored.items() if v is not None})
        # the map's cells and kernel; an admission rule (RangeErrorMapConfig.max_pose_share) is not the map's
        wanted = {k: repr(getattr(config, k)) for k in _CONFIG_KEYS}
        if wanted != stored:
            raise ErrorMapStoreError(f"{self.path} holds a map with {stored}, not {wanted}")
        return config

    @property
    def version(self) -> int:
        return int(self._db.execute("SELECT value FROM meta WHERE key = 'version'").fetchone()[0])

    def load(self) -> CellGPMap:
        emap = self.kind(self.config)
        for b, ix, iy, *rest in self._db.execute(f"SELECT beacon, ix, iy, {_COLUMNS} FROM range_cells"):
            emap.put_cell(b, (ix, iy), CellSums(*rest))
        emap.take_changed()
        emap.version = max(emap.version, self.version)
        return emap

    def sync(self, emap: CellGPMap) -> int:
        """Write the map's changed cells and its version in one transaction; returns the committed version."""
        changed = emap.take_changed()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany(f"INSERT OR REPLACE INTO range_cells (beacon, ix, iy, {_COLUMNS}) "
                                     "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                     [(b, k[0], k[1], *c.as_tuple()) for b, k, c in changed])
                self._db.execute("UPDATE meta SET value = ? WHERE key = 'version'", (str(emap.version),))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return emap.version

    def maybe_sync(self, emap: CellGPMap, now: float) -> int | None:
        if now - self._last_commit < self.commit_period:
            return None
        self._last_commit = now
        return self.sync(emap)

    def changed_since(self, version: int) -> dict[tuple[str, CellKey], CellSums]:
        rows = self._db.execute(f"SELECT beacon, ix, iy, {_COLUMNS} FROM range_cells WHERE version > ?", (version,))
        return {(r[0], (r[1], r[2])): CellSums(*r[3:]) for r in rows}

    def close(self) -> None:
        self._db.close()
