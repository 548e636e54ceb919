"""GoT error fingerprinting: the error map, its SQLite store, tiles, and the thesis baseline."""
from .cell import CellStats
from .map import REFERENCES, Correction, FingerprintConfig, FingerprintMap, PatchedFix
from .store import FingerprintStore, StoreError
from .thesis import ThesisBaselineFingerprint
from .tiles import Tile, TileFormatError, decode_tile, encode_tile

__all__ = ["CellStats", "Correction", "FingerprintConfig", "FingerprintMap", "FingerprintStore", "PatchedFix",
           "REFERENCES", "StoreError", "ThesisBaselineFingerprint", "Tile", "TileFormatError", "decode_tile",
           "encode_tile"]
