"""The `assistloc` command line: one subcommand per module in `assistloc_host.commands`."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from assistloc_host import commands


def _command_names() -> dict[str, str]:
    """Command name -> module name, found without importing them."""
    return {info.name.replace("_", "-"): f"{commands.__name__}.{info.name}"
            for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name)
            if not info.name.startswith("_")}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; when argv names a command only that module is imported (some pull in numpy and scipy)."""
    parser = argparse.ArgumentParser(prog="assistloc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    names = _command_names()
    chosen = argv[0] if argv else None
    for name, module_name in names.items():
        if chosen in names and name != chosen:
            sub.add_parser(name)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
