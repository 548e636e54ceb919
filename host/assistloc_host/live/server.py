"""A Foxglove WebSocket server (foxglove-sdk) fed through a bounded drop-oldest queue.

The run thread only appends to the queue (a message, or a function that builds it from data the caller copied)
and only for topics a viewer has subscribed to; a publisher thread builds, serialises and hands messages to the
SDK. When the run produces faster than the publisher keeps up, the oldest queued message is dropped and counted:
the run never waits for a viewer. Per viewer, the SDK keeps its own bounded outbox (the oldest data message is
dropped when it is full, a viewer whose control messages back up is disconnected); each time it reports a viewer's
outbox full, `viewer_overflows` counts it.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import foxglove

from assistloc_host.errors import UserInputError
from assistloc_host.record.schemas import SCHEMAS, time_ns

log = logging.getLogger(__name__)

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
QUEUE_SIZE = 4096  # messages between the run and the publisher thread
VIEWER_BACKLOG = 1024  # messages the SDK buffers per viewer
POLL_S = 0.02  # s the publisher thread sleeps when the queue is empty
STOP_WAIT_S = 2.0  # at close, how long viewers get to disconnect
# The SDK's Rust core logs through Python logging; this record means a viewer's outbox was full.
_SDK_OUTBOX_LOGGER = "foxglove.websocket.connected_client.send_lossy"


class LiveError(UserInputError):
    """A live server that cannot start (bad address, port in use): the user's choice to change; the message says
    which."""


def parse_address(text: str, default_host: str = DEFAULT_HOST) -> tuple[str, int]:
    """`[HOST:]PORT` -> (host, port); LiveError naming the text when it is not one."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or default_host
    try:
        number = int(port)
    except ValueError:
        raise LiveError(f"--live: expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise LiveError(f"--live: port must be 0..65535, got {number}")
    return host, number


@dataclass
class LiveStats:
    queued: int = 0  # messages accepted into the queue
    dropped: int = 0  # oldest messages dropped because the queue was full
    published: int = 0  # messages handed to the SDK
    errors: int = 0  # messages that could not be built or serialised
    viewer_overflows: int = 0  # times the SDK reported a viewer's outbox full (it then drops that viewer's oldest)
    subscriptions: int = 0  # viewer subscriptions open now

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class _Subscriptions:
    """foxglove ServerListener: which topics some viewer is subscribed to, counted per topic."""

    def __init__(self) -> None:
        self._count: dict[str, int] = {}
        self.joined: dict[str, int] = {}  # subscriptions ever made per topic: a rise means a viewer just joined
        self.topics: frozenset[str] = frozenset()
        self._lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._count[channel.topic] = self._count.get(channel.topic, 0) + 1
            self.joined[channel.topic] = self.joined.get(channel.topic, 0) + 1
            self.topics = frozenset(t for t, n in self._count.items() if n > 0)

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            self._count[channel.topic] = max(0, self._count.get(channel.topic, 0) - 1)
            self.topics = frozenset(t for t, n in self._count.items() if n > 0)

    @property
    def total(self) -> int:
        return sum(self._count.values())


class _OverflowCounter(logging.Handler):
    def __init__(self, stats: LiveStats) -> None:
        super().__init__(logging.INFO)
        self.stats = stats

    def emit(self, record: logging.LogRecord) -> None:
        if "full" in record.getMessage():
            self.stats.viewer_overflows += 1


class LiveServer:
    """Advertise topics, `publish` to them; `close()` sends what is queued (up to flush_s) and stops."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "assistloc",
                 queue_size: int = QUEUE_SIZE, viewer_backlog: int = VIEWER_BACKLOG,
                 topics: Iterable[tuple[str, str]] = ()) -> None:
        self.stats = LiveStats()
        self._queue: deque = deque()
        self._queue_size = queue_size
        self._stop = False
        self._channels: dict[str, foxglove.Channel] = {}
        self._subs = _Subscriptions()
        self._context = foxglove.Context()
        self._overflow = _OverflowCounter(self.stats)
        sdk_log = logging.getLogger(_SDK_OUTBOX_LOGGER)
        sdk_log.addHandler(self._overflow)
        if sdk_log.getEffectiveLevel() > logging.INFO:
            sdk_log.setLevel(logging.INFO)
        sdk_log.propagate = False  # counted and shown in the summary instead
        # Channels made before the server listens: one made while a viewer connects can be advertised to it before
        # the server knows it, and the viewer's subscription is refused ("unknown channel"): it never gets data.
        self.advertise(topics)
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context,
                                                 server_listener=self._subs, message_backlog_size=viewer_backlog)
        except Exception as exc:  # the SDK raises its own error types for bind failures
            sdk_log.removeHandler(self._overflow)
            sdk_log.propagate = True
            raise LiveError(f"live server: cannot listen on {host}:{port}: {exc}") from None
        self.host, self.port = host, self._server.port
        self._thread = threading.Thread(target=self._publish_loop, name="live-publisher", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ------------------------------------------------------------------ run side
    def advertise(self, topics: Iterable[tuple[str, str]]) -> None:
        """Create channels (topic, schema name) now, so that a viewer sees them before the first message."""
        for topic, schema in topics:
            self._channel(topic, schema)

    def wants(self, topic: str) -> bool:
        """Whether some viewer is subscribed: callers skip building messages nobody would get."""
        return topic in self._subs.topics

    def joined(self, topic: str) -> int:
        """How many subscriptions to topic were ever made (for static topics: send again when it rises)."""
        return self._subs.joined.get(topic, 0)

    def publish(self, topic: str, t: float, msg: dict | Callable[[], dict | None], schema: str) -> None:
        """Queue msg (or a function that builds it in the publisher thread) on topic at time t (s)."""
        if topic not in self._channels:
            self._channel(topic, schema)
        if not self.wants(topic):
            return
        if len(self._queue) >= self._queue_size:
            try:
                self._queue.popleft()
                self.stats.dropped += 1
            except IndexError:
                pass
        self._queue.append((topic, t, msg))
        self.stats.queued += 1

    def _channel(self, topic: str, schema: str) -> foxglove.Channel:
        ch = self._channels.get(topic)
        if ch is None:
            if schema not in SCHEMAS:
                raise ValueError(f"topic {topic}: unknown schema {schema!r}")
            ch = self._channels[topic] = foxglove.Channel(
                topic, message_encoding="json", context=self._context,
                schema=foxglove.Schema(name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode()))
        return ch

    # ------------------------------------------------------------------ publisher thread
    def _publish_loop(self) -> None:
        while True:
            try:
                topic, t, msg = self._queue.popleft()
            except IndexError:
                if self._stop:
                    return
                # Polled, not woken per message: a wake-up per message would hand the GIL over each time.
                time.sleep(POLL_S)
                continue
            try:
                if callable(msg):
                    msg = msg()
                    if msg is None:
                        continue
                data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
                self._channels[topic].log(data, log_time=time_ns(max(t, 0.0)))
                self.stats.published += 1
                # Yield the GIL after every message: the run thread must not wait out a switch interval for it.
                time.sleep(0)
            except Exception:  # a message that cannot be sent must not stop the others (nor the run)
                self.stats.errors += 1
                if self.stats.errors <= 3:
                    log.exception("live: message on %s not published", topic)
        # not reached

    # ------------------------------------------------------------------ stats and closing
    def snapshot(self) -> dict:
        self.stats.subscriptions = self._subs.total
        return self.stats.as_dict()

    def summary(self) -> str:
        s = self.snapshot()
        return (f"live {self.url}: {s['published']} messages published, {s['dropped']} dropped in the queue, "
                f"{s['viewer_overflows']} viewer outbox overflows, {s['errors']} errors")

    def close(self, flush_s: float = 2.0, linger_s: float = 0.5) -> None:
        """Publish what is queued (at most flush_s), give viewers linger_s to receive it, stop the server."""
        if self._stop:
            return
        deadline = time.monotonic() + flush_s
        while self._queue and time.monotonic() < deadline:
            time.sleep(0.01)
        if self._subs.total:
            time.sleep(linger_s)
        self._stop = True
        self._thread.join(timeout=1.0)
        # The SDK's stop waits for every viewer to close: a hung one would hold the command at exit forever.
        stopper = threading.Thread(target=self._server.stop, name="live-stop", daemon=True)
        stopper.start()
        stopper.join(timeout=STOP_WAIT_S)
        if stopper.is_alive():
            log.warning("live: a viewer did not close within %.0f s; not waiting for it", STOP_WAIT_S)
        sdk_log = logging.getLogger(_SDK_OUTBOX_LOGGER)
        sdk_log.removeHandler(self._overflow)
        sdk_log.propagate = True

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
