"""paho-mqtt plumbing shared by the fleet shells: broker URLs and client construction."""
from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as mqtt


@dataclass(frozen=True)
class BrokerAddress:
    host: str = "127.0.0.1"
    port: int = 1883
    username: str | None = None
    password: str | None = None

    @classmethod
    def from_url(cls, url: str) -> "BrokerAddress":
        """mqtt://user:password@host:port (any external MQTT 3.1.1/5 broker)."""
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "tcp") or not parts.hostname:
            raise ValueError(f"broker URL must look like mqtt://user:password@host:port, got {url!r}")
        return cls(parts.hostname, parts.port or 1883, unquote(parts.username) if parts.username else None,
                   unquote(parts.password) if parts.password else None)


def make_client(address: BrokerAddress, client_id: str) -> mqtt.Client:
    """A paho client (callback API v2, MQTT 3.1.1) that reconnects on its own with back-off up to 2 s."""
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv311)
    if address.username is not None:
        client.username_pw_set(address.username, address.password)
    client.reconnect_delay_set(min_delay=0.1, max_delay=2)
    return client
