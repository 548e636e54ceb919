"""Board entry point: load config.json, run the firmware forever."""

from firmware import Firmware

Firmware().run()
