"""Recording and replay: MCAP files of JSON messages that Foxglove displays."""

from .reader import RecordedMessage, RecordingError, iter_messages, metadata, topics
from .recorder import Recorder
from .schemas import SCHEMAS

__all__ = ["Recorder", "RecordedMessage", "RecordingError", "SCHEMAS", "iter_messages", "metadata", "topics"]
