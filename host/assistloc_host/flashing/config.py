"""The config.json written to the board: the board's profile from device/, overridden by the user's file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from assistloc_host.flashing.errors import FlashError

PROFILES_FILE = "config.json"  # in device/: {"profiles": {"pico": {...}, ...}}
REMOTE = "/config.json"


def _load_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FlashError("config", f"{what} {path} does not exist") from None
    except json.JSONDecodeError as e:
        raise FlashError("config", f"{what} {path}: not JSON: {e.msg} at line {e.lineno} column {e.colno}") from None


def merge(base: dict, override: dict) -> dict:
    """Deep merge: objects merge key by key, anything else in the override replaces the base value."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            out[key] = merge(base[key], value)
        else:
            out[key] = value
    return out


def profiles_path(device_dir: Path) -> Path:
    return device_dir / PROFILES_FILE


def board_config(device_dir: Path, board: str, override_file: Path | None) -> dict:
    """The profile of this board merged with the --config file."""
    data = _load_json(profiles_path(device_dir), "profile file")
    profiles = data.get("profiles") if isinstance(data, dict) else None
    if not isinstance(profiles, dict):
        raise FlashError("config", f"{profiles_path(device_dir)} has no 'profiles' object")
    if board not in profiles:
        raise FlashError("config", f"no profile {board!r} in {profiles_path(device_dir)}; there are {', '.join(profiles)}")
    config = profiles[board]
    if override_file is not None:
        override = _load_json(override_file, "--config file")
        if not isinstance(override, dict):
            raise FlashError("config", f"--config file {override_file} must hold a JSON object, not {type(override).__name__}")
        config = merge(config, override)
    return config
