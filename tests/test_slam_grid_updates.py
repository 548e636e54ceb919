"""A scan's cell updates by flat index into the grid, every free sample updated from the value before the scan (no
window masks to find each cell once), against the window-mask definition they replaced (copied below as the
reference): log-odds, sub-cell sums and change boxes must be the same to the bit, or a SLAM run's maps change."""

from __future__ import annotations

import numpy as np
import pytest

from assistloc_host.slam import grid as G
from assistloc_host.slam.grid import OccupancyGrid


def _reference_update(self: OccupancyGrid, fx: np.ndarray, fy: np.ndarray, hc: np.ndarray,
                      within: np.ndarray | None = None) -> None:
    """_update_cells before: the scan's window, one mask per kind of update, each cell once, a hit over a pass."""
    (hc0, hr0), (hc1, hr1) = hc.min(axis=0), hc.max(axis=0)
    c0, r0 = fx.min(initial=hc0), fy.min(initial=hr0)
    c1, r1 = fx.max(initial=hc1) + 1, fy.max(initial=hr1) + 1
    width = c1 - c0
    flat, full_width = G._flat(self.logodds)
    hit_cells = (hc[:, 1] - r0) * width + (hc[:, 0] - c0)
    hit = np.zeros((r1 - r0) * width, bool)
    hit[hit_cells] = True
    free = np.zeros((r1 - r0) * width, bool)
    free[(fy - r0) * width + fx - c0] = True
    free[hit_cells] = False
    flipped = []
    for mask, value in ((free, self.l_free), (hit, self.l_occ)):
        cells = np.flatnonzero(mask)
        at = cells // width * full_width + cells % width + r0 * full_width + c0
        old = flat[at]
        new = np.clip(old + value, -self.clamp, self.clamp)
        flat[at] = new
        flipped.append(cells[(old > 0.0) != (new > 0.0)])
    if within is not None:
        order = np.argsort(hit_cells, kind="stable")
        at = hit_cells[order]
        first = np.flatnonzero(np.r_[True, at[1:] != at[:-1]])
        adds = (np.add.reduceat(within[order, 0], first), np.add.reduceat(within[order, 1], first),
                np.diff(np.r_[first, len(at)]))
        for a, add in zip(self.sums, adds):
            sflat, stride = G._flat(a)
            freed, cells = ((c // width + r0) * stride + c % width + c0 for c in (flipped[0], at[first]))
            sflat[freed] = 0.0
            sflat[cells] += add
    self.version += 1
    self._seen = G._union(self._seen, (r0, c0, r1, c1))
    self._content = G._union(self._content, (r0, c0, r1, c1))
    if self._dirty == "all":
        return
    cells = np.concatenate(flipped)
    if len(cells):
        rows, cols = np.divmod(cells, width)
        self._dirty = G._union(self._dirty, (r0 + rows.min(), c0 + cols.min(), r0 + rows.max() + 1,
                                             c0 + cols.max() + 1))
    if within is not None:
        self._dirty = G._union(self._dirty, (hr0, hc0, hr1 + 1, hc1 + 1))


class _ReferenceGrid(OccupancyGrid):
    _update_cells = _reference_update


def _scans(rng: np.random.Generator, n: int, reach: float) -> list:
    """n scans from sensors off the cell lattice near the origin: hits on walls of random extent (some seen at
    grazing incidence, so rays pass through cells other rays hit), a few returns next to the sensor."""
    scans = []
    for _ in range(n):
        sensor = rng.uniform(-1.0, 1.0, 2) + 0.0123
        walls = []
        for _ in range(5):
            a, b = sensor + rng.uniform(-reach, reach, 2), sensor + rng.uniform(-reach, reach, 2)
            t = rng.uniform(0, 1, (rng.integers(20, 200), 1))
            walls.append(a + t * (b - a) + rng.normal(0, 0.01, (len(t), 2)))
        walls.append(sensor + rng.uniform(-0.1, 0.1, (5, 2)))
        scans.append((sensor, np.concatenate(walls)))
    return scans


def _pair(kind: str, subcell: bool, rng: np.random.Generator) -> tuple[OccupancyGrid, OccupancyGrid]:
    """The grid under test and the reference, alike: "fresh" (a submap's), "tracked" (fields made, so the change
    boxes are kept) or "room" (an empty_like of a grid with room: views into wider buffers, rows farther apart)."""
    pair = []
    for cls in (OccupancyGrid, _ReferenceGrid):
        if kind == "room":
            big = OccupancyGrid(0.05, size_m=60.0, room=True, subcell=subcell)
            big.ensure_contains(-31.0, -31.0, 31.0, 31.0)  # grown: its empty_like's arrays are views with room
            g = big.empty_like()
            g.__class__ = cls
        else:
            g = cls(0.05, size_m=2.0, subcell=subcell)
        if kind != "fresh":
            g.likelihood_fields()
        pair.append(g)
    return pair[0], pair[1]


def _preset(pair: tuple[OccupancyGrid, OccupancyGrid], rng: np.random.Generator) -> None:
    """The same log-odds (many just above and below 0, so passes and hits flip cells, some at the clamp) and sums
    in both grids, where the scans will reach."""
    shape = pair[0].shape
    lo = rng.choice(np.float32([-3.5, -0.3, -0.1, 0.0, 0.1, 0.2, 0.35, 0.5, 3.5]), shape)
    sums = [rng.uniform(0, 3, shape).astype(np.float32) for _ in range(3)]
    for g in pair:
        g.logodds[...] = lo
        for a, s in zip(g.sums or [], sums):
            a[...] = s


def _same(new: OccupancyGrid, ref: OccupancyGrid) -> None:
    assert new.logodds.shape == ref.logodds.shape
    assert np.array_equal(new.logodds.view(np.uint32), ref.logodds.view(np.uint32))
    for a, b in zip(new.sums or [], ref.sums or []):
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert (new._dirty, new._seen, new._content, new.version) == (ref._dirty, ref._seen, ref._content, ref.version)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("subcell", [False, True])
@pytest.mark.parametrize("kind", ["fresh", "tracked", "room"])
def test_flat_updates_equal_the_window_masks(kind: str, subcell: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    new, ref = _pair(kind, subcell, rng)
    if kind == "room":
        assert new.logodds.strides[0] > new.logodds.shape[1] * new.logodds.itemsize
    for g in (new, ref):  # into blank cells; the grid grows between batches
        g.integrate_many(_scans(np.random.default_rng(seed), 4, 6.0))
    _same(new, ref)
    if kind != "fresh":  # over cells near the occupancy threshold: passes and hits flip them, both ways
        _preset((new, ref), rng)
        before = np.array(new.logodds)
        scans = _scans(rng, 6, 4.0)
        for g in (new, ref):
            g.integrate_many(scans[:4])
            g.integrate(*scans[4])
            g.integrate_many(scans[5:])
        _same(new, ref)
        flips = (before > 0) != (new.logodds > 0)
        assert ((before > 0) & ~flips).sum() > 100 and (flips & (before > 0)).sum() > 100
        assert (flips & (before <= 0)).sum() > 100
    assert (new.logodds < 0).sum() > 10_000 and (new.logodds > 0).sum() > 1_000
