"""The unmodified device/ firmware under CPython: machine stand-ins, an emulated clock, a pty as its USB serial."""
