"""`--live [HOST:]PORT` for the commands that run robots (sim, simulate, agent): one option, one set-up."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Iterable

DEFAULT = "127.0.0.1:8765"


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", nargs="?", const=DEFAULT, default=None, metavar="[HOST:]PORT",
                   help=f"serve the run to Foxglove over WebSocket while it runs (default {DEFAULT}; "
                        "another host address is your explicit choice to expose it; see docs/live.md)")


class LiveSession:
    """The server, the sink the run reports to, and the log handler; `close()` returns the counters' summary."""

    def __init__(self, server, sink, clock=time.monotonic) -> None:
        from assistloc_host.live.sink import LiveLogHandler

        self.server, self.sink = server, sink
        self._clock = clock
        self._handler = LiveLogHandler(sink, lambda: self._clock())
        logging.getLogger("assistloc_host").addHandler(self._handler)

    def watch(self, sim, clock) -> None:
        """Ground truth and scene from the simulator; log records stamped with its time."""
        self._clock = clock
        self.sink.watch(sim)

    def also_log(self, say, name: str):
        """A progress callback that also goes to the Log panel."""
        def both(text: str) -> None:
            self.sink.event(text, name=name)
            if say is not None:
                say(text)
        return both

    def finish(self) -> None:
        self.sink.finish()

    def close(self) -> str:
        logging.getLogger("assistloc_host").removeHandler(self._handler)
        self.server.close()
        return self.server.summary()


def open_live(args: argparse.Namespace, scenario=None, vda=None, clock=time.monotonic,
              robots: Iterable[tuple[str, str, bool]] = ()) -> LiveSession | None:
    """A LiveSession when --live was given, None when not; LiveError (exit 2) when it cannot start. robots: (id,
    role, has a lidar) of robots outside the scenario whose topics are to exist before the server listens."""
    if args.live is None:
        return None
    from assistloc_host.live.server import LiveServer, parse_address
    from assistloc_host.live.sink import LiveSink, robot_topics, sink_topics

    topics = sink_topics(scenario)
    for robot_id, role, lidar in robots:
        topics += robot_topics(robot_id, role, lidar)
    server = LiveServer(*parse_address(args.live), topics=topics)
    print(f"live: Foxglove can connect to {server.url} (docs/live.md)", file=sys.stderr, flush=True)
    return LiveSession(server, LiveSink(server, scenario=scenario, vda=vda), clock)
