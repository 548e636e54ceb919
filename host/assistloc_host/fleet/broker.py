"""Embedded MQTT broker (amqtt, in its own thread) with the fleet's password check and ACL.

`EmbeddedBroker(host, port, users, rules).start()` returns once the port is listening; `stop()` shuts it down.
Enforced as in Mosquitto: user name + password, publish and receive ACLs, subscriptions only to filters that
lie inside a readable rule. Difference: amqtt (MQTT 3.1.1) drops refused publishes silently like Mosquitto
does for 3.1.1 clients, and answers a refused subscription with SUBACK failure 0x80.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import threading
from dataclasses import dataclass, field

from amqtt.broker import Broker
from amqtt.contexts import Action
from amqtt.plugins.base import BaseAuthPlugin, BaseTopicPlugin
from amqtt.session import Session

from .acl import READ, WRITE, Rule, allowed, subscription_allowed


class FleetAuthPlugin(BaseAuthPlugin):
    """User name + password from an in-process table (constant-time comparison)."""

    @dataclass
    class Config:
        users: dict[str, str] = field(default_factory=dict)

    async def authenticate(self, *, session: Session) -> bool:
        expected = self.config.users.get(session.username or "")
        return expected is not None and hmac.compare_digest(expected.encode(), (session.password or "").encode())


class FleetAclPlugin(BaseTopicPlugin):
    """The fleet ACL (acl.fleet_rules) for publish, subscribe and delivery."""

    @dataclass
    class Config:
        rules: list[list[str]] = field(default_factory=list)   # [user or "" for a pattern, access, topic]

    def __init__(self, context) -> None:
        super().__init__(context)
        self._rules = [Rule(u or None, a, t) for u, a, t in self.config.rules]

    async def topic_filtering(self, *, session: Session | None = None, topic: str | None = None,
                              action: Action | None = None) -> bool:
        user = session.username if session else None
        if not topic:
            return False
        if action == Action.PUBLISH:
            return allowed(self._rules, user, WRITE, topic)
        if action == Action.SUBSCRIBE:
            return subscription_allowed(self._rules, user, topic)
        return allowed(self._rules, user, READ, topic)


class EmbeddedBroker:
    """An amqtt broker on host:port, run by a private asyncio loop in a daemon thread."""

    def __init__(self, host: str = "127.0.0.1", port: int = 1883, users: dict[str, str] | None = None,
                 rules: list[Rule] | None = None) -> None:
        self.host, self.port = host, port
        plugins: dict = {}
        if users is None:
            plugins["amqtt.plugins.authentication.AnonymousAuthPlugin"] = {"allow_anonymous": True}
        else:
            plugins[f"{__name__}.FleetAuthPlugin"] = {"users": dict(users)}
        if rules is not None:
            plugins[f"{__name__}.FleetAclPlugin"] = {"rules": [[r.user or "", r.access, r.topic] for r in rules]}
        self._config = {"listeners": {"default": {"type": "tcp", "bind": f"{host}:{port}"}},
                        "plugins": plugins}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._broker: Broker | None = None
        self._thread: threading.Thread | None = None

    def start(self, timeout: float = 10.0) -> "EmbeddedBroker":
        if self._thread is not None:
            raise RuntimeError("broker already started")
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            loop = self._loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            try:
                self._broker = Broker(self._config, loop=loop)
                loop.run_until_complete(self._broker.start())
            except BaseException as exc:          # reported to start() below
                failure.append(exc)
                ready.set()
                loop.close()
                return
            ready.set()
            loop.run_forever()
            loop.close()

        logging.getLogger("amqtt").setLevel(logging.WARNING)
        self._thread = threading.Thread(target=run, name=f"amqtt-{self.port}", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise RuntimeError(f"embedded broker did not start on {self.host}:{self.port} within {timeout} s")
        if failure:
            self._thread = None
            raise RuntimeError(f"embedded broker failed to start on {self.host}:{self.port}: {failure[0]}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        if self._thread is None or self._loop is None or self._broker is None:
            return
        asyncio.run_coroutine_threadsafe(self._broker.shutdown(), self._loop).result(timeout)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout)
        self._thread = self._loop = self._broker = None

    def __enter__(self) -> "EmbeddedBroker":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
