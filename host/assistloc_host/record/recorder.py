"""MCAP recorder: JSON messages with JSON schemas, one channel per topic, log time = the message time t."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

from mcap.writer import CompressionType, Writer

from .schemas import SCHEMAS, time_ns

DEFAULT_SCHEMA = "assistloc.Json"


class Recorder:
    """`write(topic, t, obj)` appends obj (a JSON object) to path; a topic's schema is fixed by its first write.

    Use as a context manager or call close(): the MCAP summary (index, schemas, statistics) is written on close.
    """

    def __init__(self, path: str | Path, compression: str = "zstd", library: str = "assistloc") -> None:
        try:
            kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        except KeyError:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}") from None
        self.path = Path(path)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, compression=kind)
        self._writer.start(profile="", library=library)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self.count = 0

    def write(self, topic: str, t: float, obj: Mapping, schema: str | None = None) -> None:
        """Record obj on topic at time t (s); schema: a name from SCHEMAS (default assistloc.Json on first use)."""
        if self._writer is None:
            raise ValueError(f"recorder {self.path} is closed")
        if not isinstance(obj, Mapping):
            raise ValueError(f"topic {topic}: a message must be a JSON object (dict), got {type(obj).__name__}")
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = (self._channel(topic, schema or DEFAULT_SCHEMA), schema or DEFAULT_SCHEMA)
        elif schema is not None and schema != channel[1]:
            raise ValueError(f"topic {topic} is recorded with schema {channel[1]}, not {schema}")
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"topic {topic}: message is not plain JSON ({exc})") from exc
        ns = time_ns(t)
        self._writer.add_message(channel[0], log_time=ns, data=data, publish_time=ns)
        self.count += 1

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Store run information (scenario, seed, config) as an MCAP metadata record."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def _channel(self, topic: str, schema: str) -> int:
        if schema not in SCHEMAS:
            raise ValueError(f"topic {topic}: unknown schema {schema!r}; known: {sorted(SCHEMAS)}")
        if schema not in self._schema_ids:
            self._schema_ids[schema] = self._writer.register_schema(
                name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode())
        return self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schema_ids[schema])

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._file.close()
            self._writer = None

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
