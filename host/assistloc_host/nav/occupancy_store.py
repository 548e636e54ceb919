"""SQLite (WAL) persistence of the last occupancy map a robot shared (lead) or received (client), as its message.

The message is kept as it travelled (nav.occupancy_codec): one row, replaced in one transaction, so a killed
writer leaves the previous map or the new one, never a mix; a reader decodes (and so checks) it again on load.
"""
from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

from assistloc_host.errors import RuntimeFailure

from .occupancy_codec import OccupancyFormatError, OccupancyMessage, decode_occupancy

SCHEMA_VERSION = 1


class OccupancyStoreError(RuntimeFailure):
    """The file is not an occupancy map database, or the map it holds no longer decodes."""


class OccupancyStore:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._db.execute("CREATE TABLE IF NOT EXISTS occupancy (id INTEGER PRIMARY KEY CHECK (id = 1), "
                             "version INTEGER NOT NULL, payload BLOB NOT NULL)")
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            self._db.execute("COMMIT")
            schema = self._db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            raise OccupancyStoreError(f"{self.path}: not an occupancy map database ({exc})") from None
        if schema != str(SCHEMA_VERSION):
            self._db.close()
            raise OccupancyStoreError(f"{self.path}: occupancy map schema {schema!r}, expected {SCHEMA_VERSION}")

    @property
    def version(self) -> int:
        """The stored map's version, 0 if none."""
        with self._lock:
            row = self._db.execute("SELECT version FROM occupancy WHERE id = 1").fetchone()
        return 0 if row is None else int(row[0])

    def save(self, version: int, payload: bytes) -> None:
        """Replace the stored map by this message if it is newer (it was validated by whoever made or received it)."""
        with self._lock:
            self._db.execute("INSERT INTO occupancy (id, version, payload) VALUES (1, ?, ?) ON CONFLICT (id) DO "
                             "UPDATE SET version = excluded.version, payload = excluded.payload "
                             "WHERE excluded.version > occupancy.version", (int(version), bytes(payload)))

    def load(self) -> OccupancyMessage | None:
        """The stored map, None if none was ever stored."""
        with self._lock:
            row = self._db.execute("SELECT version, payload FROM occupancy WHERE id = 1").fetchone()
        if row is None:
            return None
        try:
            msg = decode_occupancy(row[1])
        except OccupancyFormatError as exc:
            raise OccupancyStoreError(f"{self.path}: the stored occupancy map does not decode ({exc})") from None
        if msg.version != row[0]:
            raise OccupancyStoreError(f"{self.path}: stored map says version {msg.version}, its row {row[0]}")
        return msg

    def close(self) -> None:
        with self._lock:
            self._db.close()
