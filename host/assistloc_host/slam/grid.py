"""Log-odds occupancy grid that grows with the explored area, and the likelihood-field pyramid scans match against."""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt

_GROW_MARGIN_M = 4.0  # grow by at least this much so growth is rare


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class OccupancyGrid:
    """Log-odds occupancy (rows = y, cols = x); cell (0, 0) has its lower-left corner at `origin`.

    Free and occupied updates are the Hector values (p = 0.4 / 0.9). The log-odds are clamped, so a few passes that
    see through a cell clear it again: obstacles that move away fade out of the map.
    """

    def __init__(self, resolution: float = 0.05, size_m: float = 10.0, center: tuple[float, float] = (0.0, 0.0),
                 p_free: float = 0.4, p_occ: float = 0.9, clamp: float = 3.5) -> None:
        if resolution <= 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        self.resolution = float(resolution)
        n = int(math.ceil(size_m / resolution))
        self.origin = np.array([center[0] - n * resolution / 2, center[1] - n * resolution / 2])
        self.logodds = np.zeros((n, n), dtype=np.float32)
        self.l_free = _logit(p_free)
        self.l_occ = _logit(p_occ)
        self.clamp = clamp
        self.version = 0  # bumped on every change; caches key on it
        self._fields: tuple[int, list[LikelihoodField]] | None = None

    @classmethod
    def from_logodds(cls, logodds: np.ndarray, resolution: float, origin) -> "OccupancyGrid":
        g = cls(resolution, size_m=resolution)
        g.logodds = np.ascontiguousarray(logodds, dtype=np.float32)
        g.origin = np.asarray(origin, float)[:2].copy()
        return g

    @property
    def shape(self) -> tuple[int, int]:
        return self.logodds.shape

    def occupied(self) -> np.ndarray:
        return self.logodds > 0.0

    def known(self) -> np.ndarray:
        return self.logodds != 0.0

    def probability(self) -> np.ndarray:
        return 1.0 - 1.0 / (1.0 + np.exp(self.logodds.astype(float)))

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Integer (col, row) of points (N, 2)."""
        return np.floor((xy - self.origin) / self.resolution).astype(np.int64)

    def ensure_contains(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow the arrays (keeping content) so the box fits with a margin."""
        res = self.resolution
        rows, cols = self.logodds.shape
        x1, y1 = self.origin[0] + cols * res, self.origin[1] + rows * res
        if xmin >= self.origin[0] and ymin >= self.origin[1] and xmax < x1 and ymax < y1:
            return
        pad = int(math.ceil(_GROW_MARGIN_M / res))
        left = pad if xmin < self.origin[0] else 0
        left += max(0, int(math.ceil((self.origin[0] - xmin) / res)))
        bottom = pad if ymin < self.origin[1] else 0
        bottom += max(0, int(math.ceil((self.origin[1] - ymin) / res)))
        right = (pad + max(0, int(math.ceil((xmax - x1) / res)))) if xmax >= x1 else 0
        top = (pad + max(0, int(math.ceil((ymax - y1) / res)))) if ymax >= y1 else 0
        self.logodds = np.pad(self.logodds, ((bottom, top), (left, right)))
        self.origin = self.origin - np.array([left * res, bottom * res])
        self.version += 1

    def integrate(self, sensor_xy, endpoints: np.ndarray, free_only: np.ndarray | None = None) -> None:
        """Add one scan: cells along each ray are observed free, end cells occupied (inverse sensor model).

        endpoints (N, 2) in the map frame; rows flagged in free_only (no return within range, ray clipped) only
        clear cells.
        """
        if len(endpoints) == 0:
            return
        sx, sy = float(sensor_xy[0]), float(sensor_xy[1])
        lo, hi = endpoints.min(axis=0), endpoints.max(axis=0)
        self.ensure_contains(min(lo[0], sx), min(lo[1], sy), max(hi[0], sx), max(hi[1], sy))
        res = self.resolution
        rows, cols = self.logodds.shape
        d = endpoints - np.array([sx, sy])
        length = np.hypot(d[:, 0], d[:, 1])
        step = res * 0.7
        # Free samples stop one cell short of the hit so the hit cell itself is never cleared by its own ray.
        n = np.maximum(((length - res) / step).astype(np.int64), 0)
        ray = np.repeat(np.arange(len(n)), n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        frac = (k * step / np.maximum(length[ray], 1e-9))
        fx = sx + d[ray, 0] * frac
        fy = sy + d[ray, 1] * frac
        fc = ((fy - self.origin[1]) / res).astype(np.int64) * cols + ((fx - self.origin[0]) / res).astype(np.int64)
        hits = endpoints if free_only is None else endpoints[~free_only]
        hc = self.cell_of(hits)
        # Each cell gets at most one update per scan, and a hit wins over a pass-through.
        free = np.zeros(rows * cols, bool)
        free[fc] = True
        hit = np.zeros(rows * cols, bool)
        hit[hc[:, 1] * cols + hc[:, 0]] = True
        free &= ~hit
        flat = self.logodds.reshape(-1)
        flat[free] += self.l_free
        flat[hit] += self.l_occ
        np.clip(flat, -self.clamp, self.clamp, out=flat)
        self.version += 1

    def likelihood_fields(self, levels: int = 3) -> list["LikelihoodField"]:
        """Matching maps, finest first: level k has cells 2^k times larger (max-pooled occupancy)."""
        if self._fields is not None and self._fields[0] == self.version and len(self._fields[1]) == levels:
            return self._fields[1]
        occ = self.occupied()
        fields = [LikelihoodField.from_occupied(occ, self.resolution * (1 << k), self.origin, 1 << k)
                  for k in range(levels)]
        self._fields = (self.version, fields)
        return fields


class LikelihoodField:
    """Smooth map M(x, y) = exp(-d² / 2σ²), d = distance to the nearest occupied cell; bilinear with gradient."""

    def __init__(self, field: np.ndarray, cell: float, origin) -> None:
        self.field = field
        self.cell = cell
        self.origin = np.asarray(origin, float)

    @classmethod
    def from_occupied(cls, occ: np.ndarray, cell: float, origin, factor: int = 1, sigma: float | None = None):
        if factor > 1:
            rows, cols = occ.shape
            r2, c2 = -(-rows // factor) * factor, -(-cols // factor) * factor
            padded = np.zeros((r2, c2), bool)
            padded[:rows, :cols] = occ
            occ = padded.reshape(r2 // factor, factor, c2 // factor, factor).any(axis=(1, 3))
        sigma = sigma or cell
        if occ.any():
            dist = distance_transform_edt(~occ) * cell
            field = np.exp(-0.5 * (dist / sigma) ** 2)
        else:
            field = np.zeros(occ.shape)
        return cls(field, cell, origin)

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear value and gradient (d/dx, d/dy) at points (N, 2); 0 outside the map."""
        u = (xy[:, 0] - self.origin[0]) / self.cell - 0.5
        v = (xy[:, 1] - self.origin[1]) / self.cell - 0.5
        j = np.floor(u).astype(np.int64)
        i = np.floor(v).astype(np.int64)
        fu, fv = u - j, v - i
        rows, cols = self.field.shape
        ok = (j >= 0) & (i >= 0) & (j < cols - 1) & (i < rows - 1)
        j = np.where(ok, j, 0)
        i = np.where(ok, i, 0)
        f = self.field
        m00, m01, m10, m11 = f[i, j], f[i, j + 1], f[i + 1, j], f[i + 1, j + 1]
        val = (1 - fv) * ((1 - fu) * m00 + fu * m01) + fv * ((1 - fu) * m10 + fu * m11)
        gx = ((1 - fv) * (m01 - m00) + fv * (m11 - m10)) / self.cell
        gy = ((1 - fu) * (m10 - m00) + fu * (m11 - m01)) / self.cell
        return np.where(ok, val, 0.0), np.where(ok, gx, 0.0), np.where(ok, gy, 0.0)
