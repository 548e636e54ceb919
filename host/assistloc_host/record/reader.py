"""Reading recordings back: messages in log-time order, topics with their schemas, run metadata."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader


class RecordingError(ValueError):
    """A file that is not a readable MCAP recording."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    t: float  # log time, s
    log_time_ns: int
    schema: str
    data: dict


def iter_messages(path: str | Path, topics: Iterable[str] | None = None,
                  file_order: bool = False) -> Iterator[RecordedMessage]:
    """Messages of the given topics (all if None) in log-time order, or in the order written if file_order.

    A recording cut short (no summary, e.g. the process was killed) is read up to its last complete chunk.
    """
    path = Path(path)
    topics = list(topics) if topics is not None else None
    try:
        f = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from exc
    with f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None:
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=not file_order):
                yield _decode(path, schema, channel, message)
            return
    salvaged = _salvage(path, topics)
    yield from salvaged if file_order else sorted(salvaged, key=lambda m: m.log_time_ns)


def _salvage(path: Path, topics: list[str] | None) -> list[RecordedMessage]:
    """Every complete message of a file without a usable summary, in file order."""
    out = []
    with path.open("rb") as f:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False):
                out.append(_decode(path, schema, channel, message))
        except (McapError, EOFError, ValueError) as exc:  # the cut-off tail
            if not out:
                raise RecordingError(f"{path}: not an MCAP recording ({exc or type(exc).__name__})") from exc
    return out


def _decode(path: Path, schema, channel, message) -> RecordedMessage:
    if channel.message_encoding != "json":
        raise RecordingError(f"{path}: topic {channel.topic} has encoding {channel.message_encoding}, not json")
    return RecordedMessage(channel.topic, message.log_time / 1e9, message.log_time,
                           schema.name if schema is not None else "", json.loads(message.data))


def topics(path: str | Path) -> dict[str, str]:
    """Topic -> schema name of a finished recording."""
    summary = _summary(path)
    return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "")
            for c in summary.channels.values()}


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records of a finished recording, by name."""
    path = Path(path)
    with path.open("rb") as f:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except McapError as exc:
            raise RecordingError(f"{path}: cannot read metadata: {exc}") from exc


def _summary(path: str | Path):
    path = Path(path)
    with path.open("rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except McapError as exc:
            raise RecordingError(f"{path}: not an MCAP recording: {exc}") from exc
    if summary is None:
        raise RecordingError(f"{path}: recording has no summary (not closed)")
    return summary
