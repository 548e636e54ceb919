"""MQTT topic names of the fleet: fingerprint, range-error and magnetic-map tiles, VDA 5050 (see docs/fleet.md)."""
from __future__ import annotations

VDA_INTERFACE = "uagv"
VDA_MAJOR = "v2"
VDA_VERSION = "2.0.0"


def fingerprint_root(fleet: str) -> str:
    return f"assistloc/{_level(fleet, 'fleet')}/fingerprints"


def tile_topic(fleet: str, resolution_mm: int, tx: int, ty: int) -> str:
    """Retained tile snapshot: assistloc/<fleet>/fingerprints/<resolution mm>/<tx>/<ty>."""
    return f"{fingerprint_root(fleet)}/{resolution_mm}/{tx}/{ty}"


def tile_filter(fleet: str) -> str:
    return f"{fingerprint_root(fleet)}/+/+/+"


def range_error_root(fleet: str) -> str:
    return f"assistloc/{_level(fleet, 'fleet')}/range-errors"


def range_tile_topic(fleet: str, beacon: str, tx: int, ty: int) -> str:
    """Retained range-error tile snapshot: assistloc/<fleet>/range-errors/<beacon>/<tx>/<ty>."""
    return f"{range_error_root(fleet)}/{_level(beacon, 'beacon')}/{tx}/{ty}"


def range_tile_filter(fleet: str) -> str:
    return f"{range_error_root(fleet)}/+/+/+"


def magnetic_root(fleet: str) -> str:
    return f"assistloc/{_level(fleet, 'fleet')}/magnetic"


def magnetic_tile_topic(fleet: str, component: str, tx: int, ty: int) -> str:
    """Retained magnetic-map tile snapshot: assistloc/<fleet>/magnetic/<field component>/<tx>/<ty>."""
    return f"{magnetic_root(fleet)}/{_level(component, 'component')}/{tx}/{ty}"


def magnetic_tile_filter(fleet: str) -> str:
    return f"{magnetic_root(fleet)}/+/+/+"


def vda_topic(manufacturer: str, serial: str, subtopic: str, interface: str = VDA_INTERFACE) -> str:
    """<interfaceName>/<majorVersion>/<manufacturer>/<serialNumber>/<subtopic>."""
    return f"{interface}/{VDA_MAJOR}/{_level(manufacturer, 'manufacturer')}/{_level(serial, 'serialNumber')}/{subtopic}"


def _level(value: str, name: str) -> str:
    if not value or any(c in value for c in "/+#\0"):
        raise ValueError(f"{name} {value!r} must be a non-empty MQTT topic level without / + # or NUL")
    return value
