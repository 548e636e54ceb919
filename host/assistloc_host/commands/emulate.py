"""`assistloc emulate`: run the firmware on an emulated board in real time and print its serial device path."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from assistloc_host.commands._robot import add_robot_arguments, emulated_robot, robot_of
from assistloc_host.robot import MAG_CHIPS

HELP = "run the firmware on an emulated board (built-in robot) and expose its USB serial as a pty"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--board", choices=["teensy41", "pico", "esp32", "feather2040", "feather_s3"],
                        help="board profile (default: the robot's [board] profile, else teensy41; feather2040 "
                             "with --runtime circuitpython)")
    parser.add_argument("--runtime", choices=["micropython", "circuitpython"], default=None,
                        help="entry point the board runs: main.py (MicroPython) or code.py (CircuitPython); "
                             "default: the robot's [board] runtime")
    add_robot_arguments(parser, port=False)
    parser.add_argument("--mag-chip", choices=MAG_CHIPS, default=None,
                        help="magnetometer fitted: bare HMC5883L, GY-88 (behind an MPU6050), a QMC5883L clone, none "
                             "(default: the robot's [magnetometer] chip)")
    parser.add_argument("--speed", type=float, default=1.0, help="emulated seconds per wall second (default 1)")


def run(args: argparse.Namespace) -> int:
    from assistloc_host.emulator.board import DEFAULT_BOARDS, EmulatedBoard
    from assistloc_host.emulator.loader import DEVICE_LIB
    from assistloc_host.emulator.realtime import run_realtime
    from assistloc_host.errors import UserInputError
    from assistloc_host.flashing.config import board_config, board_from
    from assistloc_host.flashing.errors import FlashError

    if not args.speed > 0:
        raise UserInputError(f"--speed must be > 0, got {args.speed}")
    robot = robot_of(args)
    runtime = args.runtime or robot.board.runtime
    config = robot.board_overrides()
    # The firmware's own checks, before anything runs: a bad key would otherwise only show as a LOG on the pty.
    try:
        config["board"] = board_from(config, args.board, robot.source) or DEFAULT_BOARDS[runtime]
        board_config(DEVICE_LIB.parent, config["board"], config)
    except FlashError as e:
        raise UserInputError(f"{robot.source}: {e.detail}") from None
    try:
        board = EmulatedBoard(emulated_robot(robot), config, mag_chip=args.mag_chip or robot.magnetometer.chip,
                              runtime=runtime)
    except ValueError as e:  # a board profile the chosen runtime cannot run
        raise UserInputError(str(e)) from None
    stop = threading.Event()
    # Ctrl-C and SIGTERM set a flag the loop polls: a KeyboardInterrupt raised where Python only prints exceptions
    # (a finaliser, a weakref callback) is lost, and the emulator ran on (seen once in the suite: no exit in 10 s).
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with board:
            print(board.device_path, flush=True)
            print(f"emulated {config['board']} running; Ctrl-C to stop", file=sys.stderr, flush=True)
            run_realtime(board, stop.is_set, speed=args.speed)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
