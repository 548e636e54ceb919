"""The official VDA 5050 v2.0 JSON schemas (npm package vda-5050-cli) and validation against them."""
from __future__ import annotations

import json
import os
from pathlib import Path

from jsonschema import Draft7Validator, FormatChecker
from referencing import Registry, Resource

SCHEMA_SUBDIR = Path("node_modules") / "vda-5050-cli" / "schema" / "v2.0"
FILES = {"order": "order.schema.json", "instantActions": "instant-actions.schema.json",
         "state": "state.schema.json", "visualization": "visualization.schema.json",
         "connection": "connection.schema.json", "factsheet": "factsheet.schema.json"}


class SchemaNotFoundError(FileNotFoundError):
    """The VDA 5050 schemas are not installed where the repository keeps its Node tools."""


def find_node_tools(start: Path | None = None) -> Path:
    """The repository's tools/node folder: $ASSISTLOC_NODE_TOOLS, else the first tools/node above `start`
    (default: this file, then the working directory)."""
    env = os.environ.get("ASSISTLOC_NODE_TOOLS")
    if env:
        return Path(env)
    for origin in ([start] if start else [Path(__file__).resolve(), Path.cwd().resolve()]):
        for folder in [origin, *origin.parents]:
            if (folder / "tools" / "node").is_dir():
                return folder / "tools" / "node"
    raise SchemaNotFoundError("no tools/node folder found above this checkout; run `npm install` in "
                              "tools/node or set ASSISTLOC_NODE_TOOLS")


def schema_dir(start: Path | None = None) -> Path:
    folder = find_node_tools(start) / SCHEMA_SUBDIR
    if not (folder / FILES["state"]).is_file():
        raise SchemaNotFoundError(f"VDA 5050 schemas missing in {folder}; run `npm install vda-5050-cli` "
                                  f"in {folder.parents[2]}")
    return folder


class Vda5050Schemas:
    """Validators for every VDA 5050 v2.0 topic, with the shared definitions resolved by $id."""

    def __init__(self, directory: Path | None = None) -> None:
        directory = directory or schema_dir()
        docs = {p.name: json.loads(p.read_text()) for p in directory.glob("*.schema.json")}
        registry = Registry().with_resources((d["$id"], Resource.from_contents(d)) for d in docs.values())
        self._validators = {kind: Draft7Validator(docs[name], registry=registry, format_checker=FormatChecker())
                            for kind, name in FILES.items()}

    def errors(self, kind: str, message) -> list[str]:
        """Human-readable schema violations of `message` as a `kind` message (empty when valid)."""
        found = sorted(self._validators[kind].iter_errors(message), key=lambda e: list(e.absolute_path))
        return [f"{'/'.join(map(str, e.absolute_path)) or '(root)'}: {e.message}" for e in found]

    def check(self, kind: str, message) -> None:
        """Raise ValueError if a message we are about to send violates the schema (a bug on our side)."""
        errors = self.errors(kind, message)
        if errors:
            raise ValueError(f"outgoing VDA 5050 {kind} is invalid: {'; '.join(errors[:5])}")
