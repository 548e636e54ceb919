"""Flashing a board with mpremote: what to copy, .mpy compilation, the raw-REPL session, the HELLO check."""
