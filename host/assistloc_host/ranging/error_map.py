"""Per-beacon range-error map: e_b(p) = measured range - geometric range, by local Gaussian-process regression.

The machinery is channel-generic (`CellGPMap`: any scalar fields over the floor, one GP per channel, one channel
per beacon here; the magnetic map, localization.magnetic_map, maps the field's map-frame components with it);
`RangeErrorMap` adds the range geometry and what a range filter applies.

The lead, whose SLAM-fused pose is the reference, adds one sample per ping. Samples are pooled per grid cell as
information-weighted sums (sum w, sum w e, sum w e^2, w = 1 / (range variance + u^T Sigma_p u), the lead's pose
covariance projected on the beacon direction u): a blunder is dropped (|e| above `max_error`) or weighted down
by a Student-t weight against its cell once the cell holds a few samples; each cell also pools, weighted alike,
the covariance of the reference the samples were taken against (`CellSums.reference_cov`, `reference_cov`: what
the lead stated, its SLAM's drift included, for a client's map-offset state). The map is a GP over cells, the
"kernel on cells with inducing points" of the issue: each cell's pooled error is an observation at its centre
with the pooled variance plus a within-cell term; the posterior at a cell uses the cells within `support`
length scales, so the variance is the prior's far from data and shrinks near it. Predictions are recomputed
per tile when its data change and stored on the tile's grid; a lookup is an index into that grid.

`fit_prior()` makes each beacon's GP a constant-mean one with its own prior sigma and length scale, by type-II
maximum likelihood over its cells: a beacon whose error is the same everywhere (the speed of sound, an antenna
delay) gets a small prior sigma and its map is that constant, not the lead's noise (thesis-maze seed 1: the
field of beacons 1-4 along the clients' route varies by 0.003-0.02 m, a 0.3 m prior made the map follow 0.03-0.14
m of lead noise and NLOS seen 0.4 m away, and the client followed the map). With `level_steps` (an option, off) a
channel's mean may also hold a sharp-edged level (`LevelStep`: a beacon's interference zone), kept where it predicts
the cells better than the map without it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg import cholesky, solve_triangular

CellKey = tuple[int, int]
TileKey = tuple[int, int]
RangeTileKey = tuple[str, TileKey]  # (beacon, tile)
MIN_NOISE_CELLS = 30  # cells holding repeat samples below which a channel's stated noise is taken as is
MIN_FIT_CELLS = 5  # cells below which a channel's prior is not fitted (nor either level of a LevelStep)
# a share of the detour variance under this is dropped (`CellGPMap._model`): under 1 mm for a detour of 1 m
MIN_MODEL_SHARE = 1e-6


class LevelStep:
    """A sharp-edged zone in a channel (a beacon's interference zone: `d * scale + bias` inside an area): the cells
    split in two levels, `delta` apart, by the threshold on their means that maximises the between-class variance
    (Otsu's). The boundary is taken half-way between the nearest cell of each class, s = (d_low - d_high) / 2 past
    it, and the true one uniform within +-h of it: h = one cell where the data are (two cells of either class side
    by side: the edge crosses one of them, anywhere in it), plus the distance to the nearest cell away from them. So
    the upper level's share is p = clip(1/2 + s / 2h, 0, 1), the mean delta p and the variance delta^2 p (1 - p)
    (the point lies on either side with those odds)."""

    __slots__ = ("delta", "high", "low", "cell")

    def __init__(self, delta: float, high: np.ndarray, low: np.ndarray, cell: float) -> None:
        self.delta, self.high, self.low, self.cell = delta, high, low, cell

    @staticmethod
    def split(cells: dict[CellKey, CellSums], cell: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(the cells' centres (n x 2) in their order, whether each is of the upper level) by Otsu's threshold,
        each class at least MIN_FIT_CELLS cells; None with fewer cells."""
        keys = list(cells)
        if len(keys) < 2 * MIN_FIT_CELLS:
            return None
        means = np.array([cells[k].mean for k in keys])
        xy = (np.array(keys, float) + 0.5) * cell
        s = np.sort(means)
        n = len(s)
        csum = np.cumsum(s)
        i = np.arange(MIN_FIT_CELLS, n - MIN_FIT_CELLS + 1)
        m1, m2 = csum[i - 1] / i, (csum[-1] - csum[i - 1]) / (n - i)
        best = int(i[np.argmax(i * (n - i) * (m1 - m2) ** 2)])
        return xy, means > 0.5 * (s[best - 1] + s[best])

    def share(self, pts: np.ndarray, exclude: bool = False) -> np.ndarray:
        """The upper level's share p at the points; `exclude`: the points are cell centres, each one's own cell
        left out (a leave-one-out prediction of its level from its neighbours, what the fit scores)."""
        d_high = _nearest(pts, self.high, exclude)
        d_low = _nearest(pts, self.low, exclude)
        h = self.cell + np.minimum(d_low, d_high)
        return np.clip(0.5 + (d_low - d_high) / (4.0 * h), 0.0, 1.0)

    def values(self, pts: np.ndarray) -> np.ndarray:
        return self.delta * self.share(pts)

    def variances(self, pts: np.ndarray) -> np.ndarray:
        p = self.share(pts)
        return self.delta ** 2 * p * (1.0 - p)


def _nearest(pts: np.ndarray, centres: np.ndarray, exclude: bool = False) -> np.ndarray:
    """Distance from each point to the nearest centre; `exclude`: a centre at the point itself does not count."""
    if len(centres) == 0:
        return np.full(len(pts), math.inf)
    d = np.hypot(pts[:, None, 0] - centres[None, :, 0], pts[:, None, 1] - centres[None, :, 1])
    if exclude:
        d[d < 1e-9] = math.inf
    return d.min(axis=1)


class PhysicalMean(Protocol):
    """A physical model of a channel's error with one hyperparameter (e.g. ranging.detour_mean.DetourMean)."""

    def params(self, channel: str) -> Sequence:
        """Candidate values of the hyperparameter; the first is the null, a zero mean."""

    def values(self, channel: str, pts: np.ndarray, param) -> np.ndarray:
        """The model's error at the points (n x 2) with that value."""

    def variances(self, channel: str, pts: np.ndarray, param) -> np.ndarray:
        """The model's own variance at the points with that value (0 where it is sure)."""

    def clear_caches(self) -> None:
        """Forget what the model cached (for timing a cold lookup)."""

    def free_parameters(self, param) -> int:
        """How many free parameters a candidate value counts as in the fit's BIC (0 for the null)."""


@dataclass(frozen=True)
class CellMapConfig:
    cell: float = 0.2  # m: cell edge, also the lookup grid
    tile_cells: int = 10  # cells per tile edge (tiles are what gets recomputed, stored and shared)
    length_scale: float = 0.6  # m: GP squared-exponential kernel
    prior_sigma: float = 0.3  # m: error spread where the map knows nothing (GP prior sigma)
    within_cell_sigma: float = 0.02  # m: the error varies inside a cell too
    max_error: float = 3.0  # m: |e| above this is a blunder, never a systematic error
    robust_nu: float = 4.0  # Student-t degrees of freedom of the blunder weight
    robust_after: int = 3  # the Student-t weight applies once a cell has this many samples
    support: float = 3.0  # length scales: farther cells do not enter a prediction

    def __post_init__(self) -> None:
        if not (self.cell > 0 and self.tile_cells >= 1 and self.length_scale > 0 and self.prior_sigma > 0):
            raise ValueError("cell, tile_cells, length_scale and prior_sigma must be > 0")


@dataclass(frozen=True)
class RangeErrorMapConfig(CellMapConfig):
    """The range-error map's settings (m): the defaults of CellMapConfig, and how sure a ping's pose must be."""

    # A ping whose pose variance along its range (u^T Sigma_p u) exceeds this multiple of its range variance is
    # refused (`RangeErrorMap.add`): its error would be mostly the reference's, and a reference's error is a slide
    # shared by every ping of a pass (the lead's SLAM along an aisle), which the cells pool as independent, so a
    # wider variance per ping leaves the cell's mean as wrong and still sure. At 1 a mapped ping's reference errs
    # along its range by no more than the range itself does (GoT's stated noise). Off (inf) unless the lead's
    # reference is widened by the SLAM's drift (`FingerprintConfig.reference_drift`, which sets 1): measured mixed
    # (docs/localization.md), so not the default.
    max_pose_share: float = math.inf
    # The detour mean's part the lead's cells do not observe, as variance (`CellGPMap._model`): where the obstacle
    # model predicts a detour the map's cells of that beacon do not show (behind a shelf row the lead drove the other
    # side of), the map's error is the detour's change from what they saw, which no GP variance fitted along the
    # lead's line bounds (docs/localization.md, "The range map's variance across obstacles the lead did not map
    # behind"). Off: measured mixed.
    detour_variance: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.max_pose_share > 0:
            raise ValueError(f"range-error map: max_pose_share must be > 0, got {self.max_pose_share}")


class CellSums:
    """Pooled samples of one cell: sum of weights, of weighted errors, of weighted squared errors; sample count; and
    the weighted sums of the samples' reference covariance (xx, xy, yy: what the lead stated its position's error
    was, which a pass of samples shares; 0 in a map that does not carry it, e.g. a store or tile from before)."""

    __slots__ = ("w", "we", "we2", "n", "t", "version", "wrxx", "wrxy", "wryy")

    def __init__(self, w: float = 0.0, we: float = 0.0, we2: float = 0.0, n: int = 0, t: float = 0.0,
                 version: int = 0, wrxx: float = 0.0, wrxy: float = 0.0, wryy: float = 0.0):
        self.w, self.we, self.we2, self.n, self.t, self.version = w, we, we2, n, t, version
        self.wrxx, self.wrxy, self.wryy = wrxx, wrxy, wryy

    @property
    def mean(self) -> float:
        return self.we / self.w

    @property
    def scatter(self) -> float:
        return max(self.we2 / self.w - self.mean ** 2, 0.0)

    @property
    def has_reference(self) -> bool:
        return self.wrxx + self.wryy > 0.0

    @property
    def reference_cov(self) -> tuple[float, float, float]:
        """The samples' mean reference covariance (xx, xy, yy), weighted as their errors are."""
        return self.wrxx / self.w, self.wrxy / self.w, self.wryy / self.w

    def as_tuple(self) -> tuple:
        return (self.w, self.we, self.we2, self.n, self.t, self.version, self.wrxx, self.wrxy, self.wryy)


class CellGPMap:
    """Scalar fields over the floor, one per channel, by local GP regression over pooled cells. `add_error(channel,
    t, x, y, value, variance)` a sample, `lookup(channel, x, y)` -> (mean, variance)."""

    config_class: type[CellMapConfig] = CellMapConfig
    trend_slopes = True  # fit_prior's mean may tilt (a plane); False: a fitted constant
    # fit_prior may add a sharp-edged level to a channel's mean (LevelStep) where it fits better. Off: measured on
    # replays it helps every thesis-maze client (its x1.1 zone) and warehouse-long seed 1, and makes warehouse-long
    # seed 2's client2 worse (0.162 -> 0.190 m, NEES 24 -> 38: a shelf's shadow taken as a level makes the map sure
    # where its cells are wrong at the client; docs/localization.md, "The interference zones' range-error reduction")
    level_steps = False
    prior_lengths: tuple[float, ...] = (0.2, 0.4, 0.6, 1.0, 1.5, 2.5)  # fit_prior's grid (m)
    prior_sigmas: tuple[float, ...] = (0.01, 0.02, 0.04, 0.08, 0.15, 0.3, 0.5)  # fit_prior's grid (channel unit)

    def __init__(self, config: CellMapConfig | None = None, prior_mean: PhysicalMean | None = None):
        config = config if config is not None else self.config_class()
        self.config = config
        self.prior_mean = prior_mean  # physical model (e.g. a detour around a mapped wall); None: zero
        self.cells: dict[str, dict[CellKey, CellSums]] = {}
        self.version = 0
        self._grids: dict[tuple[str, TileKey], tuple[np.ndarray, np.ndarray]] = {}
        self._dirty: set[tuple[str, TileKey]] = set()
        self._changed: set[tuple[str, CellKey]] = set()
        # (beacon, tile) -> its cells' keys and the largest cell version: what is stored and shared per tile
        self._tiles: dict[RangeTileKey, set[CellKey]] = {}
        self._tile_versions: dict[RangeTileKey, int] = {}
        self.rejected = 0
        self.last_rejected = ""  # why the last sample was refused
        self._prior_var = config.prior_sigma ** 2
        # beacon -> (trend (c, a, b): mean c + a x + b y, prior variance, length scale, the physical mean's parameter
        # or None, a LevelStep or None, the physical model's unobserved variance as (parameter, share) pairs or None)
        # from fit_prior(); others use the configuration around a zero mean
        self.hyper: dict[str, tuple[tuple[float, float, float], float, float, object, LevelStep | None,
                                    tuple[tuple[object, float], ...] | None]] = {}
        self._noise_scales: dict[str, float] = {}  # channel -> noise_scale, until the channel's cells change
        self._uncovered: dict[tuple[str, int, int], tuple[float, float]] = {}  # _prior_lookup's cache
        self._detour_slopes: dict[tuple, tuple[float, float]] = {}  # detour_gradient's, per cell and parameter
        self._reference_grids: dict[TileKey, np.ndarray | None] = {}  # reference_cov's, per tile, until cells change

    # --- building -----------------------------------------------------------------------------------
    def add_error(self, beacon: str, t: float, x: float, y: float, e: float, var: float,
                  reference_cov=None) -> bool:
        """One sample e (variance var) of a channel at (x, y), with the covariance (2x2) of the reference position
        it was measured against, if any (pooled as `CellSums.reference_cov`); False (counted, `last_rejected` says
        why) for a non-finite value, position or variance, or |e| beyond max_error."""
        cfg = self.config
        if not (math.isfinite(e) and math.isfinite(var) and var > 0.0 and math.isfinite(x) and math.isfinite(y)):
            return self._reject(f"{beacon}: non-finite sample (value {e}, variance {var}, at {x}, {y})")
        if reference_cov is not None:
            rxx, rxy, ryy = float(reference_cov[0][0]), float(reference_cov[0][1]), float(reference_cov[1][1])
            if not (math.isfinite(rxx) and math.isfinite(rxy) and math.isfinite(ryy) and rxx >= 0.0 and ryy >= 0.0
                    and rxy * rxy <= rxx * ryy * (1.0 + 1e-9)):
                return self._reject(f"{beacon}: bad reference covariance {reference_cov!r}")
        if abs(e) > cfg.max_error:
            return self._reject(f"{beacon}: |{e:.3g}| beyond max_error {cfg.max_error}")
        key = (math.floor(x / cfg.cell), math.floor(y / cfg.cell))
        cells = self.cells.setdefault(beacon, {})
        c = cells.get(key)
        if c is None:
            c = cells[key] = CellSums()
        w = 1.0 / var
        if c.n >= cfg.robust_after:
            s2 = var + c.scatter
            w *= (cfg.robust_nu + 1.0) / (cfg.robust_nu + (e - c.mean) ** 2 / s2)
        self.version += 1
        c.w += w
        c.we += w * e
        c.we2 += w * e * e
        if reference_cov is not None:
            c.wrxx += w * rxx
            c.wrxy += w * rxy
            c.wryy += w * ryy
        c.n += 1
        c.t = t
        c.version = self.version
        self._touch(beacon, key)
        return True

    def _reject(self, why: str) -> bool:
        self.rejected += 1
        self.last_rejected = why
        return False

    def put_cell(self, beacon: str, key: CellKey, sums: CellSums) -> None:
        """Set a cell as stored or received (SQLite, a tile)."""
        self.cells.setdefault(beacon, {})[key] = sums
        self.version = max(self.version, sums.version)
        self._touch(beacon, key)

    def clear_cells(self) -> None:
        """Forget every cell and what was computed from them, for a rebuild from the samples (the lead's, re-placed
        on its optimised trajectory: `RobotAgent.place_on_optimised_trajectory`). The fitted prior stays; the version
        goes on counting, so a rebuilt cell is newer than any before it. A store or replica already holding the old
        cells keeps those the rebuild leaves empty (neither deletes cells)."""
        self.cells.clear()
        for cache in (self._grids, self._dirty, self._changed, self._tiles, self._tile_versions, self._noise_scales,
                      self._uncovered, self._reference_grids):
            cache.clear()
        self.rejected = 0
        self.last_rejected = ""

    def take_changed(self) -> list[tuple[str, CellKey, CellSums]]:
        out = [(b, k, self.cells[b][k]) for b, k in self._changed]
        self._changed.clear()
        return out

    def tiles(self) -> list[RangeTileKey]:
        return list(self._tiles)

    def tile_version(self, tile: RangeTileKey) -> int:
        """The largest version of the tile's cells (0: no such tile)."""
        return self._tile_versions.get(tile, 0)

    def tile_cells(self, tile: RangeTileKey) -> dict[CellKey, CellSums]:
        cells = self.cells.get(tile[0], {})
        return {k: cells[k] for k in self._tiles.get(tile, ())}

    def _reach(self) -> int:
        """Cells a prediction reaches: `support` of the longest length scale in use."""
        ell = max([self.config.length_scale] + [h[2] for h in self.hyper.values()])
        return math.ceil(self.config.support * ell / self.config.cell)

    def _prior(self, beacon: str) -> tuple[tuple[float, float, float], float, float, object, LevelStep | None,
                                          tuple[tuple[object, float], ...] | None]:
        """(mean trend, prior variance, length scale, physical mean's parameter, level step, the physical model's
        unobserved variance as (parameter, share) pairs) of a beacon's GP."""
        return self.hyper.get(beacon, ((0.0, 0.0, 0.0), self._prior_var, self.config.length_scale, None, None, None))

    @property
    def _model_variance(self) -> bool:
        """Whether the fit gives the physical model's unobserved part as variance (`_model`; the range map's
        `detour_variance`)."""
        return False

    def _unobserved(self, beacon: str, pts: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """The physical model's error at the points for each parameter its variance takes, with that parameter's
        share (`_model`; none without one)."""
        model = self._prior(beacon)[5]
        if self.prior_mean is None or model is None:
            return []
        return [(share, self.prior_mean.values(beacon, pts, param)) for param, share in model]

    def _physical(self, beacon: str, pts: np.ndarray) -> np.ndarray:
        """The physical model's error at the points with its fitted parameter (0 without a model or a fit)."""
        param = self._prior(beacon)[3]
        if self.prior_mean is None or param is None:
            return np.zeros(len(pts))
        return self.prior_mean.values(beacon, pts, param)

    def _mean_var(self, beacon: str, pts: np.ndarray) -> np.ndarray:
        """The mean's own variance at the points: the physical model's and the level step's (0 without them)."""
        _, _, _, param, step, _ = self._prior(beacon)
        out = np.zeros(len(pts))
        if self.prior_mean is not None and param is not None:
            out += self.prior_mean.variances(beacon, pts, param)
        if step is not None:
            out += step.variances(pts)
        return out

    def use_physical_mean(self, prior_mean: PhysicalMean | None, refit: bool = True) -> None:
        """A new physical model (a new occupancy map; None: none); `refit`: every channel's prior is refitted now
        when the map holds cells (else the parameters of the old model's fit stay until the next fit)."""
        self.prior_mean = prior_mean
        self._uncovered.clear()
        self._detour_slopes.clear()
        if refit and self.cells:
            self.fit_prior()

    def _mean(self, beacon: str, pts: np.ndarray) -> np.ndarray:
        prior = self._prior(beacon)
        (c, a, b), step = prior[0], prior[4]
        out = self._physical(beacon, pts) + c + a * pts[:, 0] + b * pts[:, 1]
        return out if step is None else out + step.values(pts)

    def _touch(self, beacon: str, key: CellKey) -> None:
        self._changed.add((beacon, key))
        if self._reference_grids:
            self._reference_grids.clear()
        self._noise_scales.pop(beacon, None)
        n = self.config.tile_cells
        tile = (beacon, (key[0] // n, key[1] // n))
        self._tiles.setdefault(tile, set()).add(key)
        self._tile_versions[tile] = max(self._tile_versions.get(tile, 0), self.cells[beacon][key].version)
        reach = self._reach()
        for tx in range((key[0] - reach) // n, (key[0] + reach) // n + 1):
            for ty in range((key[1] - reach) // n, (key[1] + reach) // n + 1):
                self._dirty.add((beacon, (tx, ty)))

    # --- lookup -------------------------------------------------------------------------------------
    def residual_length(self, beacon: str) -> float:
        """Distance (m) over which a channel's map error decorrelates, for a filter carrying it as an
        Ornstein-Uhlenbeck state along its path: exp(-s / L) equals the kernel's correlation exp(-1/2) at one length scale for L = 2."""
        return 2.0 * self._prior(beacon)[2]

    def lookup(self, beacon: str, x: float, y: float) -> tuple[float, float]:
        """Mean and variance of e_b at (x, y); the prior (physical model or 0, prior_sigma^2) away from data."""
        cfg = self.config
        ix, iy = math.floor(x / cfg.cell), math.floor(y / cfg.cell)
        n = cfg.tile_cells
        tile = (beacon, (ix // n, iy // n))
        if tile in self._dirty:
            self._build(tile)
        g = self._grids.get(tile)
        if g is None:
            if self.prior_mean is None:
                pt = np.array([[x, y]])
                return float(self._mean(beacon, pt)[0]), self._prior(beacon)[1] + float(self._mean_var(beacon, pt)[0])
            return self._prior_lookup(beacon, ix, iy)[:2]
        i = (ix % n) * n + iy % n
        return g[0][i], g[1][i]

    def _prior_lookup(self, beacon: str, ix: int, iy: int) -> tuple[float, float, bool]:
        """The prior at a cell no data reaches (mean, variance, whether the physical mean predicts a detour there),
        cached per cell (the physical mean costs a path search)."""
        key = (beacon, ix, iy)
        hit = self._uncovered.get(key)
        if hit is None:
            centre = np.array([[(ix + 0.5) * self.config.cell, (iy + 0.5) * self.config.cell]])
            var = self._prior(beacon)[1] + float(self._mean_var(beacon, centre)[0])
            detour = bool(self._physical(beacon, centre)[0] != 0.0)
            for share, unseen in self._unobserved(beacon, centre):  # no cell observes it here: all of it unobserved
                var += share * float(unseen[0]) ** 2
                detour = detour or unseen[0] != 0.0
            hit = self._uncovered[key] = (float(self._mean(beacon, centre)[0]), var, detour)
        return hit

    def clear_caches(self) -> None:
        """Forget the cached prior of cells no data reaches and the physical model's (for timing a cold lookup)."""
        self._uncovered.clear()
        self._detour_slopes.clear()
        if self.prior_mean is not None:
            self.prior_mean.clear_caches()

    def reference_cov(self, x: float, y: float) -> tuple[float, float, float] | None:
        """The covariance (xx, xy, yy, m^2) of the reference the map's samples near (x, y) were taken against, one
        for every channel (a ping of every beacon shares the lead's pose): the samples' mean over the cells of all
        channels that carry it (`CellSums.reference_cov`), each cell weighted by its information and the kernel at
        the configured length scale, within `support` length scales of (x, y)'s lookup cell; None where no such
        cell is."""
        cfg = self.config
        ix, iy = math.floor(x / cfg.cell), math.floor(y / cfg.cell)
        n = cfg.tile_cells
        tile = (ix // n, iy // n)
        if tile not in self._reference_grids:
            self._reference_grids[tile] = self._reference_grid(tile)
        g = self._reference_grids[tile]
        if g is None:
            return None
        row = g[(ix % n) * n + iy % n]
        return None if row[0] <= 0.0 else (float(row[1]), float(row[2]), float(row[3]))

    def _reference_grid(self, tile: TileKey) -> np.ndarray | None:
        """Per lookup cell of a tile (n^2 x 4): the kernel's weight of the cells carrying a reference covariance, and
        their weighted mean covariance (xx, xy, yy); None without such cells within reach."""
        cfg = self.config
        n = cfg.tile_cells
        tx, ty = tile
        reach = math.ceil(cfg.support * cfg.length_scale / cfg.cell)
        rows = [(k[0], k[1], c.w, c.wrxx, c.wrxy, c.wryy) for cells in self.cells.values() for k, c in cells.items()
                if c.has_reference and tx * n - reach <= k[0] < (tx + 1) * n + reach
                and ty * n - reach <= k[1] < (ty + 1) * n + reach]
        if not rows:
            return None
        a = np.array(rows, float)
        data = (a[:, :2] + 0.5) * cfg.cell
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        query = np.column_stack([((tx * n + ii.ravel()) + 0.5) * cfg.cell, ((ty * n + jj.ravel()) + 0.5) * cfg.cell])
        d2 = np.sum((query[:, None, :] - data[None, :, :]) ** 2, axis=-1)
        k = np.exp(-0.5 * d2 / cfg.length_scale ** 2) * (d2 <= (cfg.support * cfg.length_scale) ** 2)
        den = k @ a[:, 2]
        out = np.zeros((n * n, 4))
        ok = den > 1e-300
        out[ok, 0] = den[ok]
        out[ok, 1:] = (k[ok] @ a[:, 3:]) / den[ok, None]
        return out

    def covers(self, beacon: str, x: float, y: float) -> bool:
        """Whether a cell of the channel lies within the prediction's reach of (x, y)'s tile (`support` length
        scales): where not, `lookup` gives the prior alone."""
        n = self.config.tile_cells
        tile = (beacon, (math.floor(x / self.config.cell) // n, math.floor(y / self.config.cell) // n))
        if tile in self._dirty:
            self._build(tile)
        return tile in self._grids

    def rebuild(self) -> None:
        """Recompute every tile whose data changed (lookups do it lazily otherwise)."""
        for tile in list(self._dirty):
            self._build(tile)

    def _build(self, tile: tuple[str, TileKey]) -> None:
        self._dirty.discard(tile)
        beacon, (tx, ty) = tile
        cfg = self.config
        n = cfg.tile_cells
        cells = self.cells.get(beacon, {})
        prior_var, ell = self._prior(beacon)[1:3]
        reach = math.ceil(cfg.support * ell / cfg.cell)
        keys = [k for k in cells if tx * n - reach <= k[0] < (tx + 1) * n + reach
                and ty * n - reach <= k[1] < (ty + 1) * n + reach]
        if not keys:
            self._grids.pop(tile, None)
            return
        data = np.array([[(k[0] + 0.5) * cfg.cell, (k[1] + 0.5) * cfg.cell] for k in keys])
        sums = [cells[k] for k in keys]
        scale = self.noise_scale(beacon)
        obs_var = np.array([self._cell_var(c, scale) for c in sums])
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        query = np.column_stack([((tx * n + ii.ravel()) + 0.5) * cfg.cell, ((ty * n + jj.ravel()) + 0.5) * cfg.cell])
        e = np.array([c.mean for c in sums]) - self._mean(beacon, data)
        k_dd = self._kernel(data, data, prior_var, ell) + np.diag(obs_var)
        k_qd = self._kernel(query, data, prior_var, ell)
        chol = cholesky(k_dd, lower=True)
        v = solve_triangular(chol, k_qd.T, lower=True)
        alpha_half = solve_triangular(chol, e, lower=True)
        mean = self._mean(beacon, query) + v.T @ alpha_half
        var = np.maximum(prior_var - np.sum(v * v, axis=0), 1e-12) + self._mean_var(beacon, query)
        for share, unseen in self._unseen(beacon, data, query, chol, v):
            var += share * unseen * unseen
        self._grids[tile] = (mean.tolist(), var.tolist())

    def _unseen(self, beacon: str, data: np.ndarray, query: np.ndarray, chol: np.ndarray,
                v: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Per parameter of `_unobserved` (with its share), the physical model's error at the query points less
        what the GP infers of it from its values at the data points, k_qd K^-1 e_d (K's Cholesky factor and v =
        L^-1 k_dq given): the part of the model's field the cells do not observe (0 on the lead's line, the
        detour's growth across a row the lead did not drive behind)."""
        out = []
        for (share, at_query), (_, at_data) in zip(self._unobserved(beacon, query), self._unobserved(beacon, data)):
            if at_data.any():
                at_query = at_query - v.T @ solve_triangular(chol, at_data, lower=True)
            out.append((share, at_query))
        return out

    def _cell_var(self, c: CellSums, scale: float = 1.0) -> float:
        """Variance of a cell's pooled error: from the stated weights times the channel's noise scale or, if
        larger, from the samples' own scatter (a blunder that got in before the robust weight applied, or a field
        that varies in the cell)."""
        return max(scale / c.w, c.scatter / c.n) + self.config.within_cell_sigma ** 2

    def noise_scale(self, channel: str) -> float:
        """The channel's samples' variance over their stated variance, from the scatter of repeat samples in a
        cell: each cell's sum w (e - cell mean)^2 is chi-square with n - 1 degrees of freedom times that scale, so
        the median over cells of its ratio to the chi-square's own median (Wilson-Hilferty) estimates it robustly
        (a late echo in a cell of two does not set it); never below 1, the stated noise being the datasheet's floor,
        and 1 with fewer than MIN_NOISE_CELLS such cells. Where the lead passed once a cell holds 1-3 samples, too
        few for its own scatter, and the stated noise then set the map's variance: warehouse-long seed 1, range
        noise 0.06 m against a stated 0.05 m and a cell's mean 0.07-0.14 m off its truth against 0.045 m stated."""
        cached = self._noise_scales.get(channel)
        if cached is not None:
            return cached
        ratios = []
        for c in self.cells.get(channel, {}).values():
            if c.n > 1:
                k = c.n - 1
                ratios.append(max(c.we2 - c.we * c.we / c.w, 0.0) / k / (1.0 - 2.0 / (9.0 * k)) ** 3)
        scale = max(float(np.median(ratios)), 1.0) if len(ratios) >= MIN_NOISE_CELLS else 1.0
        self._noise_scales[channel] = scale
        return scale

    @staticmethod
    def _kernel(a: np.ndarray, b: np.ndarray, var: float, ell: float) -> np.ndarray:
        d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
        return var * np.exp(-0.5 * d2 / ell ** 2)

    # --- hyperparameters ----------------------------------------------------------------------------
    def fit_prior(self, lengths=None, sigmas=None, max_cells: int = 300) -> dict:
        """Per beacon, a linear mean trend c + a x + b y by weighted least squares over its cells (the speed of
        sound the receivers assume makes every range a fixed share too short or long: an error that grows with the
        distance from the beacon, close to a plane over a floor), then the prior sigma and length scale of the GP
        around it by type-II maximum likelihood over a grid, log p(e | sigma, l) = -1/2 e^T K^-1 e - 1/2 log|K|,
        K = sigma^2 k_l + the cells' own variances. Returns beacon -> (trend, sigma, length scale). With fewer than
        5 cells the trend is the pooled mean and sigma and length scale are the configured ones."""
        hyper = self.fitted_prior(lengths, sigmas, max_cells)
        self.use_prior(hyper)
        return {b: (h[0], math.sqrt(h[1]), h[2]) for b, h in hyper.items()}

    def fitted_prior(self, lengths=None, sigmas=None, max_cells: int = 300) -> dict:
        """What `fit_prior` fits, beacon -> (trend, prior variance, length scale, physical parameter), without using
        it: reads the cells only, so it may run on another thread over a copy of them. Grids: the class's
        prior_lengths and prior_sigmas unless given. With a physical mean, its parameter is one more hyperparameter,
        one for the whole map (the obstacles are the same for every channel): the value that maximises the sum over
        channels of each one's log marginal likelihood (its trend refitted to what the value leaves, its sigma and
        length scale at their best), charged the BIC's 1/2 log n (n the cells fitted) against the null, a zero mean.
        A model the cells do not support falls back to the map without it, and one channel's zone that happens to
        look like a detour does not make the others take it."""
        lengths = self.prior_lengths if lengths is None else lengths
        sigmas = self.prior_sigmas if sigmas is None else sigmas
        params = [None] if self.prior_mean is None else list(self.prior_mean.params(""))
        fits, out = {}, {}
        for beacon, cells in self.cells.items():
            w = sum(c.w for c in cells.values())
            if w <= 0.0:
                continue
            if len(cells) >= MIN_FIT_CELLS:
                fits[beacon] = self._fit_channel(beacon, cells, lengths, sigmas, max_cells, params)
            else:
                out[beacon] = ((sum(c.we for c in cells.values()) / w, 0.0, 0.0), self._prior_var,
                               self.config.length_scale, None, None, None)
        if fits:
            n = sum(f[0] for f in fits.values())
            # the BIC's charge, 1/2 log n per free parameter the value adds
            occam = [0.0] + [0.5 * math.log(n) * self._free_parameters(p) for p in params[1:]]
            totals = [sum(f[1][i][0] for f in fits.values()) - occam[i] for i in range(len(params))]
            which = max(range(len(params)), key=lambda i: (totals[i], -i))  # ties: the simpler (earlier) value
            param = None if which == 0 else params[which]
            model = (self._model(fits, params, totals, which) or None) \
                if self._model_variance and len(params) > 1 else None
            for beacon, (_, table) in fits.items():
                _, trend, var, ell, step = table[which]
                out[beacon] = (trend, var, ell, param, step, model)
        return out

    def _model(self, fits: dict, params: list, totals: list[float], which: int) -> tuple[tuple[object, float], ...]:
        """The physical model's unobserved variance, as (parameter, share) pairs. Where the fit took a parameter:
        that one, and the share of the model's squared size its error is, fitted on the lead's cells: the cells'
        squared residuals from the trend and the model less their own variance, regressed on the model's square
        with an intercept per channel (the GP's own stationary variance; one slope for the map, as the parameter
        is, in [0, 1]): how much larger a cell's residual is where the model predicts a larger detour. Where the fit
        took the null, the map does not correct for a detour, so where its cells do not observe one, the detour of
        each other parameter is the map's error with that parameter's probability (the BIC's, exp(total) over the
        sum over every parameter and the null; under MIN_MODEL_SHARE dropped): the variance of the detour
        averaged over the models the cells allow."""
        if which == 0:
            top = max(totals)
            weights = np.exp(np.array(totals) - top)
            weights /= weights.sum()
            return tuple((p, float(w)) for p, w in zip(params[1:], weights[1:]) if w >= MIN_MODEL_SHARE)
        param, num, den = params[which], 0.0, 0.0
        for beacon, (_, table) in fits.items():
            cells = self.cells[beacon]
            xy = (np.array(list(cells), float) + 0.5) * self.config.cell
            model = self.prior_mean.values(beacon, xy, param)
            _, (c, a, b), _, _, step = table[which]
            r = np.array([s.mean for s in cells.values()]) - c - a * xy[:, 0] - b * xy[:, 1] - model
            if step is not None:
                r -= step.values(xy)
            scale = self.noise_scale(beacon)
            y = r * r - np.array([self._cell_var(s, scale) for s in cells.values()])
            x = model * model
            x, y = x - x.mean(), y - y.mean()
            num += float(x @ y)
            den += float(x @ x)
        return ((param, min(max(num / den, 0.0), 1.0) if den > 0.0 else 1.0),)

    def _free_parameters(self, param) -> int:
        count = getattr(self.prior_mean, "free_parameters", None)
        return 1 if count is None else count(param)

    def _fit_channel(self, beacon: str, cells: dict[CellKey, CellSums], lengths, sigmas, max_cells: int,
                     params: list) -> tuple[int, list[tuple[float, tuple[float, float, float], float, float,
                                                              LevelStep | None]]]:
        """(cells fitted, per physical parameter (best log marginal likelihood, trend, prior variance, length
        scale, level step or None)) of one channel by type-II ML over the grids. With the map's `level_steps`, each
        parameter is fitted around the trend alone and around the trend plus a LevelStep (its level fitted with the
        trend), the step scored on each cell's level as its neighbours predict it (leave one out: a split of mere
        noise predicts nothing) and charged the BIC's 1/2 log n for each of its two parameters, level and
        threshold; the better one is kept."""
        cfg = self.config
        all_xy = (np.array(list(cells), float) + 0.5) * cfg.cell
        keys = sorted(cells)
        if len(keys) > max_cells:  # O(n^3): a regular subsample of the cells ranks a few candidates
            keys = keys[:: math.ceil(len(keys) / max_cells)]
        data = (np.array(keys, float) + 0.5) * cfg.cell
        measured = np.array([cells[k].mean for k in keys])
        split = LevelStep.split(cells, cfg.cell) if self.level_steps else None
        residuals, models = [], []  # per (parameter, step or not)
        for param in params:
            phys = None if param is None else self.prior_mean.values(beacon, all_xy, param)
            at = 0.0 if param is None else self.prior_mean.values(beacon, data, param)
            for with_step in (False, True) if split is not None else (False,):
                trend, delta = self._trend(beacon, cells, phys, split[1] if with_step else None)
                step = LevelStep(delta, split[0][split[1]], split[0][~split[1]], cfg.cell) if with_step else None
                base = measured - at - trend[0] - trend[1] * data[:, 0] - trend[2] * data[:, 1]
                if step is None:
                    residuals.append(base)
                else:  # scored on the levels the neighbours predict, the GP fitted around the cells' own
                    residuals += [base - step.delta * step.share(data, exclude=True), base - step.values(data)]
                models.append((trend, step))
        scale = self.noise_scale(beacon)
        noise = np.diag([self._cell_var(cells[k], scale) for k in keys])
        d2 = np.sum((data[:, None, :] - data[None, :, :]) ** 2, axis=-1)
        best = [(-math.inf, self._prior_var, cfg.length_scale)] * len(residuals)
        columns = np.column_stack(residuals)  # one triangular solve for every candidate mean's residuals
        for ell in lengths:
            corr = np.exp(-0.5 * d2 / ell ** 2)
            for sigma in sigmas:
                chol = cholesky(sigma * sigma * corr + noise, lower=True)
                logdet = float(np.sum(np.log(np.diag(chol))))
                solved = solve_triangular(chol, columns, lower=True)
                for i in range(len(residuals)):
                    a = solved[:, i]
                    ll = -0.5 * float(a @ a) - logdet
                    if ll > best[i][0]:
                        best[i] = (ll, sigma * sigma, ell)
        charge = math.log(len(keys))  # the step's two parameters, 1/2 log n each
        out, i = [], 0
        for trend, step in models:
            if step is None:
                out.append((best[i][0], trend, best[i][1], best[i][2], None))
                i += 1
                continue
            scored, fitted = best[i], best[i + 1]
            i += 2
            if scored[0] - charge > out[-1][0]:  # the step replaces the same parameter's fit without it
                out[-1] = (scored[0] - charge, trend, fitted[1], fitted[2], step)
        return len(keys), out

    def use_prior(self, hyper: dict) -> None:
        """Make these (trend, prior variance, length scale) the beacons' GP priors (from `fitted_prior`)."""
        self.hyper.update(hyper)
        self._grids.clear()
        self._uncovered.clear()
        # every tile near data is recomputed with the new prior: those a prediction from a tile with cells reaches
        span = -(-self._reach() // self.config.tile_cells)
        for b, (tx, ty) in self._tiles:
            for i in range(tx - span, tx + span + 1):
                for j in range(ty - span, ty + span + 1):
                    self._dirty.add((b, (i, j)))

    def _trend(self, beacon: str, cells: dict[CellKey, CellSums], phys: np.ndarray | None = None,
               upper: np.ndarray | None = None) -> tuple[tuple[float, float, float], float]:
        """Weighted least squares plane through a beacon's cells less the physical mean `phys` at them, in the
        cells' order (weights: the cells' information), and with `upper` (whether each cell is of a LevelStep's
        upper level) the step's level with it: ((c, a, b), level). A constant under a physical mean that predicts
        a detour at some cell: there the slopes take up the model's mismatch and carry it to where the lead never
        drove (warehouse-long seed 1, beacon 105 over three shelf rows: a slope of 0.045 m/m, -0.30 m where the
        client drove and the lead did not); the slopes are 0 when the cells do not span the floor in two
        directions (a single straight pass) or the map's `trend_slopes` is off."""
        keys = list(cells)
        xy = (np.array(keys, float) + 0.5) * self.config.cell
        e = np.array([cells[k].mean for k in keys]) - (0.0 if phys is None else phys)
        scale = self.noise_scale(beacon)
        w = np.array([1.0 / self._cell_var(cells[k], scale) for k in keys])
        centre = (w[:, None] * xy).sum(axis=0) / w.sum()
        d = xy - centre
        spread = np.linalg.eigvalsh((w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0) / w.sum())
        slopes = (self.trend_slopes and spread[0] >= 0.5 ** 2  # under 0.5 m of spread across the path: no plane
                  and (phys is None or not np.any(phys != 0.0)))
        columns = [np.ones(len(keys))] + ([d[:, 0], d[:, 1]] if slopes else [])
        if upper is not None:
            columns.append(upper.astype(float))
        a = np.column_stack(columns)
        coef = np.linalg.solve(a.T @ (w[:, None] * a), a.T @ (w * e))
        level = float(coef[-1]) if upper is not None else 0.0
        if not slopes:
            return (float(coef[0]), 0.0, 0.0), level
        return (float(coef[0] - coef[1] * centre[0] - coef[2] * centre[1]), float(coef[1]), float(coef[2])), level


def unscented_regression(f, x: float, y: float, cov) -> tuple[float, tuple[float, float], float]:
    """Statistical linear regression of a scalar f(p) over p ~ N((x, y), cov) by the unscented transform (2n + 1 =
    5 sigma points sqrt(3) sigma out along the Cholesky columns, weights 1/3 and 1/6: the Gaussian's fourth moment
    along each axis): (E f, the slope g = cov^-1 Cov(p, f), the residual variance Var f - g^T cov g)."""
    a, b, d = float(cov[0][0]), float(cov[0][1]), float(cov[1][1])
    l11 = math.sqrt(max(a, 0.0))
    l21 = b / l11 if l11 > 0.0 else 0.0
    l22 = math.sqrt(max(d - l21 * l21, 0.0))
    k = math.sqrt(3.0)
    pts = ((x, y), (x + k * l11, y + k * l21), (x - k * l11, y - k * l21), (x, y + k * l22), (x, y - k * l22))
    vals = [f(px, py) for px, py in pts]
    w0, wi = 1.0 / 3.0, 1.0 / 6.0
    mean = w0 * vals[0] + wi * (vals[1] + vals[2] + vals[3] + vals[4])
    var = w0 * (vals[0] - mean) ** 2 + wi * sum((v - mean) ** 2 for v in vals[1:])
    # Cov(p, f) = sum w (p_i - p)(f_i - mean): along the Cholesky columns, k L_i (f_+ - f_-) / 6
    c1, c2 = k * wi * (vals[1] - vals[2]), k * wi * (vals[3] - vals[4])
    cx, cy = l11 * c1, l21 * c1 + l22 * c2
    det = a * d - b * b
    if det <= 0.0:
        return mean, (0.0, 0.0), var
    gx, gy = (d * cx - b * cy) / det, (a * cy - b * cx) / det
    linear = gx * cx + gy * cy  # g^T cov g = g^T Cov(p, f)
    return mean, (gx, gy), max(var - linear, 0.0)


class RangeErrorMap(CellGPMap):
    """e_b(p) for every beacon b. `add(...)` a ping, `lookup(b, x, y)` -> (mean, variance) in m and m^2."""

    config: RangeErrorMapConfig
    config_class = RangeErrorMapConfig

    @property
    def _model_variance(self) -> bool:
        return self.config.detour_variance

    def add(self, beacon: str, t: float, x: float, y: float, bx: float, by: float, measured: float,
            range_var: float, pose_cov: np.ndarray | None = None, dz: float = 0.0,
            reference_cov: np.ndarray | None = None) -> bool:
        """One ping heard at the lead's pose (x, y) with covariance `pose_cov` (2x2); dz is the beacon's height
        above the receiver; `reference_cov` (2x2) the covariance of the reference's error that the ping shares with
        the others of its pass (the lead's SLAM drift beside its stated covariance), pooled in the cell for a client
        to carry as the map's offset (`reference_cov`; None: `pose_cov`). Returns False for a blunder, or for a pose
        too unsure along the range (`RangeErrorMapConfig.max_pose_share`)."""
        dx, dy = x - bx, y - by
        geometric = math.sqrt(dx * dx + dy * dy + dz * dz)
        var = range_var
        if pose_cov is not None and geometric > 1e-9:
            ux, uy = dx / geometric, dy / geometric
            pose_var = ux * ux * pose_cov[0][0] + 2.0 * ux * uy * pose_cov[0][1] + uy * uy * pose_cov[1][1]
            if pose_var > self.config.max_pose_share * range_var:
                return self._reject(f"{beacon}: pose sigma {math.sqrt(pose_var):.3g} m along the range beyond "
                                    f"{math.sqrt(self.config.max_pose_share * range_var):.3g} m")
            var += pose_var
        return self.add_error(beacon, t, x, y, measured - geometric, var,
                              pose_cov if reference_cov is None else reference_cov)

    def correction(self, beacon: str, x: float, y: float) -> tuple[float, float, float]:
        """What a range filter applies to beacon's range at (x, y): (mean, variance, decorrelation length). A beacon
        the map holds no sample of near (x, y) (`covers`) gets none (0, 0, inf) unless its physical mean predicts a
        detour there: the map's prior would only claim an error spread the filter's own bias state already carries,
        and weaken every range it is added to; and its fitted trend, carried from where the lead mapped to where it
        never did, is an extrapolation (a lead that refused the samples of half the floor fits it on the other
        half). Where the physical mean predicts a detour, the prior (that mean, the trend, the prior variance); with
        `detour_variance` also where a height the fit gives a share predicts one, that share of it squared added."""
        got = self._cell_correction(beacon, math.floor(x / self.config.cell), math.floor(y / self.config.cell))
        return (0.0, 0.0, math.inf) if got is None else (got[0], got[1], self.residual_length(beacon))

    def _cell_correction(self, beacon: str, ix: int, iy: int) -> tuple[float, float] | None:
        """`correction`'s (mean, variance) at a lookup cell; None where it gives none."""
        n = self.config.tile_cells
        tile = (beacon, (ix // n, iy // n))
        if tile in self._dirty:
            self._build(tile)
        g = self._grids.get(tile)
        if g is not None:  # a cell of the channel within the prediction's reach (`covers`)
            i = (ix % n) * n + iy % n
            return g[0][i], g[1][i]
        prior = self._prior(beacon)
        if self.prior_mean is None or (prior[3] is None and prior[5] is None):
            return None
        mean, var, detour = self._prior_lookup(beacon, ix, iy)
        return (mean, var) if detour else None

    def correction_gradient(self, beacon: str, x: float, y: float) -> tuple[float, float]:
        """d(correction mean)/d(x, y) (m/m) at (x, y): central differences of `correction` over the neighbouring
        lookup cells (the slope of the piecewise-linear surface through the cells' values, GP mean and physical
        mean alike), one-sided where a neighbour gets no correction, 0 along an axis where neither does or (x, y)
        itself gets none."""
        c = self.config.cell
        ix, iy = math.floor(x / c), math.floor(y / c)
        here = self._cell_correction(beacon, ix, iy)
        if here is None:
            return 0.0, 0.0
        return (self._slope(beacon, here[0], (ix + 1, iy), (ix - 1, iy)),
                self._slope(beacon, here[0], (ix, iy + 1), (ix, iy - 1)))

    def detour_gradient(self, beacon: str, x: float, y: float) -> tuple[float, float]:
        """d(physical mean)/d(x, y) (m/m) at (x, y) with the channel's fitted parameter: central differences of the
        detour mean over the neighbouring lookup cells' centres, the GP residual, trend and level held constant;
        (0, 0) where (x, y) gets no correction or the fit took no physical mean. Cached per cell and parameter."""
        c = self.config.cell
        ix, iy = math.floor(x / c), math.floor(y / c)
        if self._cell_correction(beacon, ix, iy) is None:
            return 0.0, 0.0
        key = (beacon, ix, iy, self._prior(beacon)[3])
        hit = self._detour_slopes.get(key)
        if hit is None:
            pts = np.array([[ix + 1.5, iy + 0.5], [ix - 0.5, iy + 0.5], [ix + 0.5, iy + 1.5], [ix + 0.5, iy - 0.5]]) * c
            v = self._physical(beacon, pts)
            hit = self._detour_slopes[key] = (float(v[0] - v[1]) / (2.0 * c), float(v[2] - v[3]) / (2.0 * c))
        return hit

    def correction_spread(self, beacon: str, x: float, y: float, cov) -> tuple[float, float, float, tuple[float, float],
                                                                              float] | None:
        """The correction at an uncertain position N((x, y), cov) by statistical linear regression
        (`unscented_regression`) of the map's surface, bilinear through the lookup cells' values (the mean over the
        position's covariance instead of at its cell): (E e_b, the map's variance at (x, y), its decorrelation
        length, the regression slope g, the residual variance Var e_b - g^T cov g that no linear model of e_b
        holds); None where (x, y) gets no correction. A neighbour cell that gets none takes (x, y)'s cell's value."""
        here, here_var, length = self.correction(beacon, x, y)
        if here_var <= 0.0:
            return None
        cells: dict[tuple[int, int], float] = {}
        mean, slope, residual = unscented_regression(lambda px, py: self._bilinear(beacon, px, py, here, cells),
                                                     x, y, cov)
        return mean, here_var, length, slope, residual

    def _bilinear(self, beacon: str, x: float, y: float, fallback: float, cells: dict) -> float:
        """The map's surface at (x, y): bilinear between the four nearest cell centres' correction means."""
        c = self.config.cell
        u, v = x / c - 0.5, y / c - 0.5
        i, j = math.floor(u), math.floor(v)
        fu, fv = u - i, v - j
        out = 0.0
        for di, dj, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
            if wt == 0.0:
                continue
            key = (i + di, j + dj)
            val = cells.get(key)
            if val is None:
                got = self._cell_correction(beacon, *key)
                val = cells[key] = fallback if got is None else got[0]
            out += wt * val
        return out

    def _slope(self, beacon: str, here: float, ahead: CellKey, behind: CellKey) -> float:
        """The correction's slope between the cells either side (one of them and here if the other gets none)."""
        up, down = self._cell_correction(beacon, *ahead), self._cell_correction(beacon, *behind)
        c = self.config.cell
        if up is not None and down is not None:
            return (up[0] - down[0]) / (2.0 * c)
        if up is not None:
            return (up[0] - here) / c
        if down is not None:
            return (here - down[0]) / c
        return 0.0
