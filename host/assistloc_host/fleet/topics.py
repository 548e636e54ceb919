"""MQTT topic names of the fleet: fingerprint, range-error and magnetic-map tiles, the occupancy map, VDA 5050
(see docs/fleet.md)."""
from __future__ import annotations

VDA_INTERFACE = "uagv"
VDA_MAJOR = "v2"
VDA_VERSION = "2.0.0"


MAP_LAYERS = {"fingerprints": "resolution", "range-errors": "beacon", "magnetic": "component", "occupancy": "frame"}
"""The shared maps' topic layers, each with what its channel level names (the fix map's resolution in mm, a GoT
beacon, a field component, the occupancy map's frame)."""


def map_root(fleet: str, layer: str) -> str:
    if layer not in MAP_LAYERS:
        raise ValueError(f"map layer {layer!r} is not one of {', '.join(MAP_LAYERS)}")
    return f"assistloc/{_level(fleet, 'fleet')}/{layer}"


def map_tile_topic(layer: str, fleet: str, channel: str | int, tx: int, ty: int) -> str:
    """Retained tile snapshot: assistloc/<fleet>/<layer>/<channel>/<tx>/<ty>."""
    return f"{map_root(fleet, layer)}/{_level(str(channel), MAP_LAYERS[layer])}/{tx}/{ty}"


def map_tile_filter(layer: str, fleet: str) -> str:
    return f"{map_root(fleet, layer)}/+/+/+"


def occupancy_topic(fleet: str, frame: str = "map") -> str:
    """Retained occupancy map of a frame, one message (not tiled): assistloc/<fleet>/occupancy/<frame>."""
    return f"{map_root(fleet, 'occupancy')}/{_level(frame, MAP_LAYERS['occupancy'])}"


def vda_topic(manufacturer: str, serial: str, subtopic: str, interface: str = VDA_INTERFACE) -> str:
    """<interfaceName>/<majorVersion>/<manufacturer>/<serialNumber>/<subtopic>."""
    return f"{interface}/{VDA_MAJOR}/{_level(manufacturer, 'manufacturer')}/{_level(serial, 'serialNumber')}/{subtopic}"


def _level(value: str, name: str) -> str:
    if not value or any(c in value for c in "/+#\0"):
        raise ValueError(f"{name} {value!r} must be a non-empty MQTT topic level without / + # or NUL")
    return value
