"""`assistloc agent --config FILE [--robot robot.toml] [--port URL|emulator|auto]`: run one robot's agent against its
board, lidar and broker."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import signal
import sys
import threading

from assistloc_host.commands._live import add_live_arguments, open_live
from assistloc_host.commands._robot import PORT_HELP, add_robot_arguments, board_port

HELP = "run a robot's agent (lead or client) from its TOML configuration"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="the agent's TOML: robot id, role, beacons, "
                                                                    "broker (docs/agent.md)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    add_robot_arguments(p, port_help=f"instead of the file's `device`: {PORT_HELP}", config_gone=False)
    add_live_arguments(p)


def run(args: argparse.Namespace) -> int:
    from assistloc_host.agent.config import load_agent
    from assistloc_host.errors import UserInputError

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    if args.duration is not None and not args.duration > 0:
        raise UserInputError(f"--duration must be > 0 s, got {args.duration}")
    cfg, robot = load_agent(args.config, args.robot)  # ConfigError: `assistloc agent: FILE: key: ...`, exit 2
    with contextlib.ExitStack() as stack:
        if args.port is not None:
            port = stack.enter_context(board_port(args, robot))
            cfg = dataclasses.replace(cfg, device=port)
        return _run(args, cfg)


def _run(args: argparse.Namespace, cfg) -> int:
    from assistloc_host.agent.shell import AgentShell

    live = open_live(args, robots=[(cfg.robot_id, cfg.role, bool(cfg.lidar))])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        # a board or broker that fails: LinkError, exit 1; a bad setting: exit 2
        shell = AgentShell(cfg, observers=[live.sink] if live is not None else ())
        if live is not None:
            live.sink.show_vda(cfg.robot_id, shell.vda.agent)
        try:
            shell.run(stop, args.duration)
        except KeyboardInterrupt:
            logging.getLogger(__name__).info("interrupted: motors stopped")
        finally:
            shell.close()
    finally:
        if live is not None:
            live.finish()
            print(live.close(), file=sys.stderr)
    return 0
