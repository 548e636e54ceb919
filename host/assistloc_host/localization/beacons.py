"""GoT beacon table (id -> position in the map frame) and the speed of sound used to turn flight times into ranges."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

# Thesis (20 degC) value; used when no air temperature is configured.
SPEED_OF_SOUND_DEFAULT = 343.0


def speed_of_sound(temperature_c: float | None = None) -> float:
    """Speed of sound in air, c = 331.3 + 0.606 T [m/s]; 343 m/s when the temperature is unknown."""
    if temperature_c is None:
        return SPEED_OF_SOUND_DEFAULT
    if not math.isfinite(temperature_c) or not -40.0 <= temperature_c <= 60.0:
        raise ValueError(f"air temperature {temperature_c!r} degC is outside -40..60")
    return 331.3 + 0.606 * temperature_c


@dataclass(frozen=True, slots=True)
class Beacon:
    """One GoT transmitter ("satellite") at a known position in the map frame, metres."""

    id: int
    x: float
    y: float
    z: float


class BeaconTable(Mapping[int, Beacon]):
    """Immutable id -> Beacon mapping."""

    def __init__(self, beacons: Iterable[Beacon]):
        table: dict[int, Beacon] = {}
        for b in beacons:
            if b.id in table:
                raise ValueError(f"beacon id {b.id} appears twice in the beacon table")
            for name in ("x", "y", "z"):
                if not math.isfinite(getattr(b, name)):
                    raise ValueError(f"beacon {b.id}: coordinate {name} is not a finite number")
            table[b.id] = b
        if not table:
            raise ValueError("the beacon table is empty")
        self._table = table

    def __getitem__(self, beacon_id: int) -> Beacon:
        return self._table[beacon_id]

    def __iter__(self):
        return iter(self._table)

    def __len__(self) -> int:
        return len(self._table)

    def __repr__(self) -> str:
        return f"BeaconTable({list(self._table.values())!r})"


# Thesis Gazebo world (m). Beacon 0 is the one the thesis made report 1.1 x its true distance.
THESIS_SIM_BEACONS = BeaconTable(
    Beacon(i, x, y, z) for i, (x, y, z) in enumerate([(-2, 4, 5), (-2, -4, 5), (2, 0, 5), (6, 4, 5), (6, -4, 5)])
)

# AAU MP laboratory (thesis, converted from mm); ids are the transmitters' 24-bit ids.
AAU_LAB_BEACONS = BeaconTable(
    Beacon(i, x / 1000.0, y / 1000.0, z / 1000.0)
    for i, x, y, z in [
        (42929, 1645, -462, 4000),
        (42531, 1591, 4193, 3999),
        (42867, 6195, 0, 5499),
        (42928, 10157, 4204, 5499),
        (42497, 10568, -2389, 5499),
    ]
)


def _beacon_from(entry: object, where: str) -> Beacon:
    try:
        if isinstance(entry, Mapping):
            return Beacon(int(entry["id"]), float(entry["x"]), float(entry["y"]), float(entry["z"]))
        seq = list(entry)  # type: ignore[call-overload]
        if len(seq) != 4:
            raise ValueError
        return Beacon(int(seq[0]), float(seq[1]), float(seq[2]), float(seq[3]))
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{where}: a beacon needs id, x, y, z (metres), got {entry!r}") from None


def load_beacons(source: str | Path | Mapping | Iterable) -> BeaconTable:
    """Beacon table from a file (.toml / .json with a `beacons` list, or .csv with columns id,x,y,z)
    or from in-memory data: a {id: (x, y, z)} mapping, or a list of {id, x, y, z} / (id, x, y, z)."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise ValueError(f"beacon file {path} does not exist")
        suffix = path.suffix.lower()
        if suffix == ".csv":
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(line for line in f if not line.lstrip().startswith("#"))]
            return BeaconTable(_beacon_from(r, f"{path} row {i + 2}") for i, r in enumerate(rows))
        if suffix == ".toml":
            with path.open("rb") as f:
                data = tomllib.load(f)
        elif suffix == ".json":
            data = json.loads(path.read_text())
        else:
            raise ValueError(f"beacon file {path}: unknown format {suffix!r} (use .toml, .json or .csv)")
        if not isinstance(data, Mapping) or "beacons" not in data:
            raise ValueError(f"beacon file {path}: expected a top-level `beacons` list")
        return load_beacons(data["beacons"])
    if isinstance(source, Mapping):
        return BeaconTable(_beacon_from((k, *v), f"beacon {k}") for k, v in source.items())
    return BeaconTable(_beacon_from(e, f"beacon entry {i}") for i, e in enumerate(source))
