"""GoT error fingerprint map: cells of e = reference - GoT, Gaussian-kernel interpolation between them.

Cells are keyed by the reference pose by default and looked up at the client's predicted position (its EKF
prior). Keying by the GoT fix needs no prior but is ambiguous where GoT folds space: at the edge of a faulty
beacon's zone, fixes from inside and outside the zone land on the same spot with different errors.
Corrections between visited cells come from a Nadaraya-Watson (Gaussian kernel) average over nearby cells,
precomputed per tile into a dense grid so that a lookup is an index into a list.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.ndimage import correlate1d

from .cell import CellStats

REFERENCES = ("fused_slam", "fused", "odometry")
KEYS = ("got", "reference")

CellKey = tuple[int, int]
TileKey = tuple[int, int]


@dataclass(frozen=True)
class FingerprintConfig:
    """Parameters of the fingerprint map (metres, seconds)."""

    resolution: float = 0.1        # cell edge
    tile_size: float = 2.0         # tile edge, a whole number of cells
    reference: str = "fused_slam"  # which lead estimate the errors are measured against
    # The SLAM-fused reference's covariance widened by the SLAM's drift along what its scans do not see
    # (RobotAgent._reference_pose), with the range map refusing pings less sure along the range than the range
    # (RangeErrorMapConfig.max_pose_share = 1). warehouse-long better on 4 of 4 clients in RMSE, thesis-maze seed 1
    # client2 0.0304 -> 0.0319 m (docs/localization.md): mixed, so off by default.
    reference_drift: bool = False
    # The lead's range-map pings re-placed, when it shares the map, at its reference moved by the correction its SLAM's
    # optimised (loop-closed) graph gives the scan each ping was referenced to, and the map's cells rebuilt from them
    # (RobotAgent.place_on_optimised_trajectory): the online pose's slide along an aisle, which the closures later
    # take out of the graph, then leaves the map too. The lead's reference 0.146 -> 0.086 m on warehouse-long seed 2 but
    # 0.051 -> 0.056 m on seed 1; tm2 `client` 0.0310 -> 0.0331 m, wl1 `client` 0.0878 -> 0.0893 m
    # (docs/localization.md): mixed, so off by default.
    reference_optimised: bool = False
    # The range map's physical mean (ranging.detour_mean.DetourMean, built by a client's `RobotAgent.use_map` from
    # the lead's occupancy map) passes each obstacle a blocked ray crosses on its own and adds the excesses up
    # (`per_obstacle`), not one path over or around all of them together. End to end warehouse-small seeds 1-5 better
    # on 7 of 10 clients (ws5 `client` 0.603 -> 0.170 m), ws4 `client2` 0.114 -> 0.154 m, warehouse-long seed 2 both
    # worse (`client2` 0.1515 -> 0.1770 m), thesis-maze equal (docs/localization.md): mixed, so off by default.
    detour_per_obstacle: bool = False
    # The detour mean's part the lead's cells of a beacon do not observe added to the range map's variance
    # (RangeErrorMapConfig.detour_variance, which RobotAgent sets on its range map; docs/localization.md, "The
    # range map's variance across obstacles the lead did not map behind"). With detour_per_obstacle, end to end
    # warehouse-small seeds 1-5 better than main on 9 of 10 clients (median 0.184 -> 0.136 m), ws4 client2 0.114 ->
    # 0.131 m; replays of warehouse-long seed 2 worse (client 0.127 -> 0.153 m against per obstacle alone): mixed,
    # so off by default.
    detour_variance: bool = False
    # The share of the solid obstacle's detour the sound takes fitted with the height (ranging.detour_mean.
    # OPEN_AMPLITUDES, which RobotAgent.use_map gives the client's DetourMean; off: the solid obstacle, AMPLITUDES).
    # With detour_per_obstacle the 2.5 m mean behind several shelf rows is too long and too steep: a range then shows
    # half of the position error its geometry would (docs/localization.md, "Why the per-obstacle mean hurts
    # warehouse-long seed 2"). Replays with detour_per_obstacle: better than it alone on 13 of 14 clients (wl2n
    # client 0.127 -> 0.106 m), worse on ws5 client (0.237 -> 0.294 m); with detour_variance too, against main 9 of
    # 14 better, ws3 client 0.210 -> 0.299 m; end to end wl2 with both, client 0.108 -> 0.112 m, client2 0.152 ->
    # 0.149 m: mixed, so off by default.
    detour_open_amplitudes: bool = False
    key_by: str = "reference"      # cells keyed by the reference pose (looked up at a prior) or by the GoT fix
    kernel_sigma: float = 0.2      # interpolation kernel standard deviation
    kernel_radius: float = 0.6     # kernel truncation: no correction further than this from any visited cell
    max_ref_std: float = 0.15      # samples whose reference is less certain than this (largest axis) are dropped
    max_error: float = 3.0         # |e| above this is a GoT blunder, never a systematic error
    floor_std: float = 0.05        # scatter floor: a cell with few samples still has GoT noise
    gate_min_n: int = 3            # outlier gate applies once a cell has this many samples
    # Until then a sample is checked against its neighbourhood: farther than this from the interpolated error of
    # a well-known neighbourhood (confidence >= 0.5) it is a blunder, unless restart_after of them agree.
    neighbour_gate: float = 0.4
    restart_after: int = 8         # this many outliers in a row mean the error changed: start the cell over
    n_cap: int = 200               # after this many samples, old ones are forgotten exponentially
    n_half: float = 1.0            # a cell with n_half samples has reliability 0.5
    w0: float = 0.25               # kernel mass at which confidence is 0.5
    prior_std: float = 0.3         # GoT error spread assumed where the map knows nothing

    def __post_init__(self) -> None:
        if self.reference not in REFERENCES:
            raise ValueError(f"reference must be one of {REFERENCES}, got {self.reference!r}")
        if self.key_by not in KEYS:
            raise ValueError(f"key_by must be one of {KEYS}, got {self.key_by!r}")
        if not self.resolution > 0:
            raise ValueError(f"resolution must be > 0, got {self.resolution}")
        n = self.tile_size / self.resolution
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"tile_size {self.tile_size} must be a whole number of cells of {self.resolution}")
        if not (self.kernel_sigma > 0 and self.kernel_radius >= 0):
            raise ValueError("kernel_sigma must be > 0 and kernel_radius >= 0")

    @property
    def tile_cells(self) -> int:
        return int(round(self.tile_size / self.resolution))


class Correction(NamedTuple):
    """Correction to add to a GoT fix, its 2x2 covariance (m^2) and a confidence in [0, 1]."""

    dx: float
    dy: float
    cov: np.ndarray
    confidence: float


class PatchedFix(NamedTuple):
    """A GoT fix with the correction applied; cov is the fix covariance plus the correction covariance."""

    x: float
    y: float
    cov: np.ndarray
    confidence: float


@dataclass
class SampleCounters:
    accepted: int = 0
    rejected_reference: int = 0
    rejected_blunder: int = 0
    rejected_outlier: int = 0
    restarted_cells: int = 0


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class _TileGrid:
    """One tile's corrections, cell by cell (row-major), as arrays: a cell's Correction is made when it is first
    asked for (a rebuilt tile is mostly looked up at a few cells before its next rebuild); `made[i]` holds it."""

    __slots__ = ("made", "_live", "_cols", "_none")

    def __init__(self, live: np.ndarray, mx: np.ndarray, my: np.ndarray, cxx: np.ndarray, cxy: np.ndarray,
                 cyy: np.ndarray, conf: np.ndarray, none: Correction) -> None:
        self._live = live.ravel()
        self._cols = tuple(a.ravel() for a in (mx, my, cxx, cxy, cyy, conf))
        self._none = none
        self.made: list[Correction | None] = [None] * self._live.size

    def make(self, i: int) -> Correction:
        if self._live[i]:
            mx, my, cxx, cxy, cyy, conf = (a[i] for a in self._cols)
            c = Correction(float(mx), float(my), _frozen(np.array([[cxx, cxy], [cxy, cyy]])), float(conf))
        else:
            c = self._none
        self.made[i] = c
        return c


class FingerprintMap:
    """The lead's (or a replica's) error map. Feed `add_sample`, ask `correction` / `patch`."""

    def __init__(self, config: FingerprintConfig | None = None) -> None:
        self.config = config or FingerprintConfig()
        c = self.config
        self.version = 0
        self.counters = SampleCounters()
        self._n = c.tile_cells
        self._inv_res = 1.0 / c.resolution
        self._by_got = c.key_by == "got"
        self._floor_var = c.floor_std ** 2
        self._max_ref_var = c.max_ref_std ** 2
        self._margin = int(math.ceil(c.kernel_radius / c.resolution))
        offs = np.arange(-self._margin, self._margin + 1) * c.resolution
        self._kernel = np.exp(-0.5 * (offs / c.kernel_sigma) ** 2)
        prior = c.prior_std ** 2
        self._prior_var = prior
        self._none = Correction(0.0, 0.0, _frozen(np.diag([prior, prior])), 0.0)
        self._tiles: dict[TileKey, dict[CellKey, CellStats]] = {}
        self._grids: dict[TileKey, _TileGrid] = {}
        self._dirty: set[TileKey] = set()
        self._changed: set[CellKey] = set()

    # ----- feeding -----------------------------------------------------------------------------------------
    def add_sample(self, t: float, got_xy, ref_xy, ref_cov) -> bool:
        """Fold one (GoT fix, reference position, reference 2x2 covariance) pair in; False if rejected."""
        gx, gy = _xy(got_xy, "got_xy")
        rx, ry = _xy(ref_xy, "ref_xy")
        rc = np.asarray(ref_cov, dtype=float)
        if rc.shape != (2, 2) or not np.all(np.isfinite(rc)):
            raise ValueError(f"ref_cov must be a finite 2x2 matrix, got {ref_cov!r}")
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        c = self.config
        counters = self.counters
        if np.linalg.eigvalsh(rc)[-1] > self._max_ref_var:
            counters.rejected_reference += 1
            return False
        ex, ey = rx - gx, ry - gy
        if ex * ex + ey * ey > c.max_error ** 2:
            counters.rejected_blunder += 1
            return False
        kx, ky = (gx, gy) if self._by_got else (rx, ry)
        key = (math.floor(kx * self._inv_res), math.floor(ky * self._inv_res))
        cell = self._cell(key)
        if cell.is_outlier(ex, ey, self._floor_var, c.gate_min_n) or self._off_neighbourhood(cell, ex, ey, kx, ky):
            cell.streak += 1
            if cell.streak < c.restart_after:
                counters.rejected_outlier += 1
                return False
            cell.restart()
            counters.restarted_cells += 1
        self.version += 1
        cell.add(t, ex, ey, rc, c.n_cap, self.version)
        counters.accepted += 1
        self._touch(key)
        return True

    def _off_neighbourhood(self, cell: CellStats, ex: float, ey: float, kx: float, ky: float) -> bool:
        """A young cell's sample far from what the cells around it say: one blunder must not spread through the
        kernel to the neighbours."""
        if cell.n >= self.config.gate_min_n:
            return False
        near = self.correction(kx, ky)
        return near.confidence >= 0.5 and (ex - near.dx) ** 2 + (ey - near.dy) ** 2 > self.config.neighbour_gate ** 2

    def _cell(self, key: CellKey) -> CellStats:
        tile = self._tiles.setdefault(self.tile_of(key), {})
        cell = tile.get(key)
        if cell is None:
            cell = tile[key] = CellStats()
        return cell

    def _touch(self, key: CellKey) -> None:
        """Mark the cell changed and every tile whose kernel reaches it for a grid rebuild."""
        self._changed.add(key)
        n, m = self._n, self._margin
        ix, iy = key
        for tx in range((ix - m) // n, (ix + m) // n + 1):
            for ty in range((iy - m) // n, (iy + m) // n + 1):
                self._dirty.add((tx, ty))

    # ----- lookup ------------------------------------------------------------------------------------------
    def correction(self, x: float, y: float) -> Correction:
        """Correction for a GoT fix at (x, y); zero with confidence 0 and the prior covariance where unknown."""
        ix = math.floor(x * self._inv_res)
        iy = math.floor(y * self._inv_res)
        n = self._n
        key = (ix // n, iy // n)
        if key in self._dirty:
            self._rebuild(key)
        grid = self._grids.get(key)
        if grid is None:
            return self._none
        i = (ix - key[0] * n) * n + (iy - key[1] * n)
        c = grid.made[i]
        return c if c is not None else grid.make(i)

    def patch(self, got_xy, got_cov, prior_xy=None) -> PatchedFix:
        """GoT fix plus correction; covariance = fix covariance + correction covariance (independent errors).

        A map keyed by the reference pose is looked up at `prior_xy` (the client's predicted position);
        a GoT-keyed map at the fix itself.
        """
        gx, gy = got_xy
        if self._by_got or prior_xy is None:
            c = self.correction(gx, gy)
        else:
            c = self.correction(prior_xy[0], prior_xy[1])
        return PatchedFix(gx + c.dx, gy + c.dy, np.asarray(got_cov, dtype=float) + c.cov, c.confidence)

    def _rebuild(self, key: TileKey) -> None:
        """Dense Nadaraya-Watson grid for one tile: separable Gaussian sums of cell weight, mean, second moment."""
        self._dirty.discard(key)
        n, m = self._n, self._margin
        size = n + 2 * m
        x0, y0 = key[0] * n - m, key[1] * n - m
        acc = np.zeros((6, size, size))     # a, a*mx, a*my, a*(mx^2+vxx), a*(mx*my+vxy), a*(my^2+vyy)
        reach = (m + n - 1) // n
        found = False
        for tx in range(key[0] - reach, key[0] + reach + 1):
            for ty in range(key[1] - reach, key[1] + reach + 1):
                for (ix, iy), cell in self._tiles.get((tx, ty), {}).items():
                    i, j = ix - x0, iy - y0
                    if 0 <= i < size and 0 <= j < size and cell.n:
                        a = cell.reliability(self.config.n_half)
                        vxx, vxy, vyy = cell.mean_cov(self._floor_var)
                        acc[:, i, j] = (a, a * cell.mx, a * cell.my, a * (cell.mx * cell.mx + vxx),
                                        a * (cell.mx * cell.my + vxy), a * (cell.my * cell.my + vyy))
                        found = True
        if not found:
            self._grids.pop(key, None)
            return
        acc = correlate1d(correlate1d(acc, self._kernel, axis=1, mode="constant"),
                          self._kernel, axis=2, mode="constant")[:, m:m + n, m:m + n]
        self._grids[key] = self._grid_from_sums(acc)

    def _grid_from_sums(self, acc: np.ndarray) -> _TileGrid:
        s0 = acc[0]
        live = s0 > 1e-9
        safe = np.where(live, s0, 1.0)
        mx, my = acc[1] / safe, acc[2] / safe
        conf = s0 / (s0 + self.config.w0)
        blind = (1.0 - conf) * self._prior_var
        cxx = acc[3] / safe - mx * mx + blind
        cxy = acc[4] / safe - mx * my
        cyy = acc[5] / safe - my * my + blind
        return _TileGrid(live, mx, my, cxx, cxy, cyy, conf, self._none)

    # ----- cells, tiles, versions --------------------------------------------------------------------------
    def tile_of(self, key: CellKey) -> TileKey:
        return (key[0] // self._n, key[1] // self._n)

    def cell_key(self, x: float, y: float) -> CellKey:
        return (math.floor(x * self._inv_res), math.floor(y * self._inv_res))

    def cell_centre(self, key: CellKey) -> tuple[float, float]:
        r = self.config.resolution
        return ((key[0] + 0.5) * r, (key[1] + 0.5) * r)

    def cells(self) -> dict[CellKey, CellStats]:
        return {k: c for tile in self._tiles.values() for k, c in tile.items() if c.n}

    def tiles(self) -> list[TileKey]:
        return list(self._tiles)

    def tile_cells(self, key: TileKey) -> dict[CellKey, CellStats]:
        return {k: c for k, c in self._tiles.get(key, {}).items() if c.n}

    def tile_version(self, key: TileKey) -> int:
        return max((c.version for c in self._tiles.get(key, {}).values()), default=0)

    def changed_since(self, version: int) -> dict[CellKey, CellStats]:
        """Cells changed after map version `version`."""
        return {k: c for tile in self._tiles.values() for k, c in tile.items() if c.version > version}

    def take_changed(self) -> list[tuple[CellKey, CellStats | None]]:
        """Cells changed since the last call (None: the cell was removed by a tile replacement); clears the set."""
        keys, self._changed = self._changed, set()
        return [(k, self._tiles.get(self.tile_of(k), {}).get(k)) for k in keys]

    def put_cell(self, key: CellKey, cell: CellStats) -> None:
        """Install a cell as is (loading from the store or a tile); the map version follows the newest cell."""
        self._tiles.setdefault(self.tile_of(key), {})[key] = cell
        self.version = max(self.version, cell.version)
        self._touch(key)

    def replace_tile(self, key: TileKey, cells: dict[CellKey, CellStats]) -> None:
        """Make a tile exactly `cells` (a replica applying a tile snapshot)."""
        n = self._n
        for k in cells:
            if (k[0] // n, k[1] // n) != key:
                raise ValueError(f"cell {k} does not belong to tile {key}")
        self._changed.update(self._tiles.get(key, {}))
        self._changed.update(cells)
        self._tiles[key] = dict(cells)
        self.version = max(self.version, max((c.version for c in cells.values()), default=0))
        reach = (self._margin + n - 1) // n
        for tx in range(key[0] - reach, key[0] + reach + 1):
            for ty in range(key[1] - reach, key[1] + reach + 1):
                self._dirty.add((tx, ty))


def _xy(value, name: str) -> tuple[float, float]:
    try:
        x, y = float(value[0]), float(value[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"{name} must be an (x, y) pair of numbers, got {value!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x, y
