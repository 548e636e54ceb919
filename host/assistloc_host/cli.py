"""The `assistloc` command line: one subcommand per module in `assistloc_host.commands`."""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import pkgutil
import sys
import traceback

from assistloc_host import commands
from assistloc_host.errors import EXIT_RUNTIME, EXIT_USAGE, UserInputError, classify, describe


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, `assistloc VERB: what is wrong`, exit 2 (argparse prints the whole usage)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(EXIT_USAGE)


def _command_names() -> dict[str, str]:
    """Command name -> module name, found without importing them."""
    return {info.name.replace("_", "-"): f"{commands.__name__}.{info.name}"
            for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name)
            if not info.name.startswith("_")}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; when argv names a command only that module is imported (some pull in numpy and scipy)."""
    parser = _Parser(prog="assistloc", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    names = _command_names()
    chosen = next((a for a in argv or () if not a.startswith("-")), None)
    for name, module_name in names.items():
        if chosen in names and name != chosen:
            sub.add_parser(name)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread unless the user says otherwise, set before a command imports numpy: the host's matrices are
    # small (cell-GP fits of a few hundred cells, 5x5 filters), where handing work to threads costs more than it
    # gives, and on a busy machine far more (thesis-maze's range-map prior fit: 0.05 s on one thread, 5.7 s on two
    # with the other core loaded). It also makes the figures independent of the core count (threaded BLAS sums
    # in a thread-dependent order: the magnetic map differed at 1e-12 between one thread and two).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = sys.argv[1:] if argv is None else argv
    args, extra = build_parser(argv).parse_known_args(argv)
    verb = f"assistloc {args.command}"
    if extra:
        print(f"{verb}: unrecognized arguments: {' '.join(extra)} (see {verb} --help)", file=sys.stderr)
        return EXIT_USAGE
    if args.verbose:  # before the verb sets its own default level (basicConfig then does nothing)
        logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    try:
        _check_finite(args)
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # every verb: one line, never a traceback unless asked for
        if args.debug:
            traceback.print_exc()
        code = classify(exc)
        if code is None:
            print(f"{verb}: internal error: {type(exc).__name__}: {describe(exc)} (`assistloc --debug "
                  f"{args.command} ...` shows the traceback)", file=sys.stderr)
            return EXIT_RUNTIME
        print(f"{verb}: {describe(exc)}", file=sys.stderr)
        return code


def _check_finite(args: argparse.Namespace) -> None:
    """argparse's float() takes nan, inf and 1e999; no option of ours means any of them."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            raise UserInputError(f"--{name.replace('_', '-')} must be a finite number, got {value}")


if __name__ == "__main__":
    sys.exit(main())
