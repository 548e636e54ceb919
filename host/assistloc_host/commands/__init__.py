"""Subcommands of the `assistloc` command line.

Each module here defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``;
the command line finds them by name, so adding a command means adding a module.
"""
