"""The one way a bench script writes its figures for `--json OUT` (`make bench` points it at bench/out/)."""

from __future__ import annotations

import json
from pathlib import Path


def write_json(path: str | Path, figures: object) -> None:
    """Write `figures` to `path` as indented JSON, creating the folder it goes in."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")
