"""Teleoperation as pure objects: key presses or gamepad events plus time in, wheel speed command out.

A command exists only while the operator is active (a key pressed within `hold` seconds, a stick deflected);
otherwise None, the shell sends nothing and the board's command watchdog stops the motors: a dead-man switch.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .diff_drive import DiffDrive

KEY_AXES = {"w": (1.0, 0.0), "s": (-1.0, 0.0), "a": (0.0, 1.0), "d": (0.0, -1.0)}

JS_EVENT = struct.Struct("<IhBB")  # linux/joystick.h struct js_event: time ms, value, type, number
JS_BUTTON, JS_AXIS, JS_INIT = 0x01, 0x02, 0x80


class KeyTeleop:
    """w/s drive forwards/backwards, a/d turn left/right, combinable into arcs; each key stays active for
    `hold` s after its last press, so terminal auto-repeat (first repeat after ~0.25-0.5 s) keeps a held key
    alive and releasing it stops within `hold`. Space stops at once; + and - scale the speeds by `step`; q quits.
    """

    def __init__(self, drive: DiffDrive, max_speed: float = 0.3, max_turn_rate: float = 1.5, hold: float = 0.6,
                 step: float = 0.1) -> None:
        if not (max_speed > 0 and max_turn_rate > 0 and hold > 0 and 0 < step < 1):
            raise ValueError("max_speed, max_turn_rate and hold must be > 0 and step in (0, 1)")
        self.drive = drive
        self.max_speed = max_speed
        self.max_turn_rate = max_turn_rate
        self.hold = hold
        self.step = step
        self.scale = 0.5
        self.quit = False
        self.stop_requested = False  # set by space; the shell sends one zero command and clears it
        self._linear = (0.0, -1.0)  # (direction, time of the last press)
        self._angular = (0.0, -1.0)

    def press(self, t: float, key: str) -> None:
        """A key arrived at time t; unknown keys are ignored."""
        if len(key) != 1:
            return
        key = key.lower()
        if key in KEY_AXES:
            lin, ang = KEY_AXES[key]
            if lin:
                self._linear = (lin, t)
            else:
                self._angular = (ang, t)
        elif key == " ":
            self._linear = self._angular = (0.0, -1.0)
            self.stop_requested = True
        elif key in "+=":
            self.scale = min(1.0, round(self.scale + self.step, 6))
        elif key == "-":
            self.scale = max(self.step, round(self.scale - self.step, 6))
        elif key == "q" or key == "\x03":
            self.quit = True
            self._linear = self._angular = (0.0, -1.0)

    def speeds(self, t: float) -> tuple[float, float] | None:
        """(v, w) while any key is active at time t, else None."""
        lin = self._linear[0] if 0 <= t - self._linear[1] <= self.hold else 0.0
        ang = self._angular[0] if 0 <= t - self._angular[1] <= self.hold else 0.0
        if not (lin or ang) or self.quit:
            return None
        return lin * self.max_speed * self.scale, ang * self.max_turn_rate * self.scale

    def command(self, t: float) -> tuple[float, float] | None:
        """(left, right) wheel speeds in rad/s while active, else None."""
        s = self.speeds(t)
        return None if s is None else self.drive.wheel_speeds(*s)


@dataclass
class JoystickConfig:
    """Axis numbers (left stick by default; up is negative on Linux), dead zone as a fraction of full scale,
    and an optional enable button that must be held (None: stick deflection alone is enough)."""

    speed_axis: int = 1
    turn_axis: int = 0
    deadzone: float = 0.1
    enable_button: int | None = None


class JoystickTeleop:
    """Gamepad sticks to speeds, linear in the deflection beyond the dead zone; active while deflected."""

    def __init__(self, drive: DiffDrive, max_speed: float = 0.3, max_turn_rate: float = 1.5,
                 config: JoystickConfig | None = None) -> None:
        self.drive = drive
        self.max_speed = max_speed
        self.max_turn_rate = max_turn_rate
        self.config = config or JoystickConfig()
        self.axes: dict[int, float] = {}
        self.buttons: dict[int, bool] = {}

    def feed(self, data: bytes) -> int:
        """Apply a read from /dev/input/jsN (whole 8-byte events); returns the number of events."""
        n = len(data) // JS_EVENT.size
        for _, value, kind, number in JS_EVENT.iter_unpack(data[:n * JS_EVENT.size]):
            if kind & ~JS_INIT == JS_AXIS:
                self.axes[number] = value / 32767.0
            elif kind & ~JS_INIT == JS_BUTTON:
                self.buttons[number] = bool(value)
        return n

    def speeds(self) -> tuple[float, float] | None:
        cfg = self.config
        if cfg.enable_button is not None and not self.buttons.get(cfg.enable_button, False):
            return None
        fwd = self._shaped(-self.axes.get(cfg.speed_axis, 0.0))
        turn = self._shaped(-self.axes.get(cfg.turn_axis, 0.0))
        if not (fwd or turn):
            return None
        return fwd * self.max_speed, turn * self.max_turn_rate

    def command(self) -> tuple[float, float] | None:
        s = self.speeds()
        return None if s is None else self.drive.wheel_speeds(*s)

    def _shaped(self, a: float) -> float:
        dz = self.config.deadzone
        if abs(a) <= dz:
            return 0.0
        return max(-1.0, min(1.0, (abs(a) - dz) / (1.0 - dz))) * (1.0 if a > 0 else -1.0)
