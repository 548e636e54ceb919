"""Host side of the wire: fast codec, serial link, device clock."""

from assistloc_host.link.codec import Message, ProtocolError
from assistloc_host.link.device_clock import DeviceClock, TickUnwrapper
from assistloc_host.link.serial_link import Link, LinkDown, LinkError, LinkStats, LinkTimeout, VersionMismatch

__all__ = ["DeviceClock", "Link", "LinkDown", "LinkError", "LinkStats", "LinkTimeout", "Message", "ProtocolError",
           "TickUnwrapper", "VersionMismatch"]
