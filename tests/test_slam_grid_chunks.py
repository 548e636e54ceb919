"""The grid's integration of many scans in chunks of free samples against the batch-at-once definition it replaced
(copied below as the reference): the log-odds and the change boxes must be the same to the bit, or a SLAM run's map
and trajectory change."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.slam import grid as G
from assistloc_host.slam.grid import OccupancyGrid


def _reference_fitting(self: OccupancyGrid, todo: list) -> None:
    """_integrate_fitting before the chunks: every scan's free samples of the batch formed at once."""
    if self.logodds.strides[1] != self.logodds.itemsize:
        self.logodds = np.ascontiguousarray(self.logodds)
    res = self.resolution
    counts = np.array([len(t[1]) for t in todo])
    hits = todo[0][1] if len(todo) == 1 else np.concatenate([t[1] for t in todo])
    sensors = np.array([t[0] for t in todo])
    d = hits - np.repeat(sensors, counts, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    step = res * 0.7
    margin = G._free_margin(G._incidence(hits, d, length, counts), res, counts)
    n = np.maximum(((length - margin) / step).astype(np.int64), 0)
    frac = np.arange(n.sum(), dtype=float)
    frac -= np.repeat((np.cumsum(n) - n).astype(float), n)
    frac *= step
    frac /= np.repeat(np.maximum(length, 1e-9), n)
    samples = np.add.reduceat(n, np.cumsum(counts) - counts)

    def free_cells(a: int) -> np.ndarray:
        v = np.repeat(d[:, a], n)
        v *= frac
        v += np.repeat(sensors[:, a], samples)
        v -= self.origin[a]
        v /= res
        return v.astype(np.int64)

    fx, fy = free_cells(0), free_cells(1)
    fill, fills = G._surface_fill(hits, counts, res)
    hit_cells, fill_cells = self.cell_of(hits), self.cell_of(fill)
    ends = [np.cumsum(samples), np.cumsum(counts), np.cumsum(fills)]
    for k in range(len(todo)):
        (s0, s1), (h0, h1), (f0, f1) = ((e[k] - c[k], e[k]) for e, c in zip(ends, (samples, counts, fills)))
        self._update_cells(fx[s0:s1], fy[s0:s1], np.concatenate([hit_cells[h0:h1], fill_cells[f0:f1]]))


class _ReferenceGrid(OccupancyGrid):
    _integrate_fitting = _reference_fitting


def _scans(seed: int, count: int, rays: int, reach: float) -> list:
    """Scans of an outdoor-like world: rays up to `reach` m to a noisy ring of walls (some seen at grazing incidence,
    some returns close to the sensor, a scan with under three hits), from poses off the cell lattice."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        sensor = rng.uniform(-3.0, 3.0, 2) + 0.0123
        m = 2 if i == count // 2 else rays
        a = np.sort(rng.uniform(-math.pi, math.pi, m))
        r = reach * (0.3 + 0.7 * np.abs(np.sin(3 * a + i))) + 0.02 * rng.standard_normal(m)
        r[rng.random(m) < 0.05] = rng.uniform(0.02, 0.5)  # returns next to the sensor
        hits = sensor + np.column_stack([r * np.cos(a), r * np.sin(a)])
        # a wall along a ray: consecutive hits almost in line with the beam (grazing incidence)
        hits[: m // 10] = sensor + np.outer(np.linspace(5.0, 5.3, m // 10), [math.cos(0.2 * i), math.sin(0.2 * i)])
        out.append((sensor, hits))
    return out


@pytest.mark.parametrize("seed,count,rays,reach", [(0, 40, 250, 45.0), (1, 6, 720, 80.0), (2, 70, 60, 4.0)])
def test_chunked_integration_equals_the_batch_definition(seed, count, rays, reach):
    scans = _scans(seed, count, rays, reach)
    n_samples = sum(np.hypot(*(h - s).T).sum() for s, h in scans) / (0.05 * 0.7)
    assert n_samples > 3 * G._CHUNK_SAMPLES  # chunk boundaries are crossed
    new, ref = OccupancyGrid(0.05, size_m=2.0), _ReferenceGrid(0.05, size_m=2.0)
    new.likelihood_fields(), ref.likelihood_fields()  # change boxes tracked, as on a map being matched against
    for g in (new, ref):
        g.integrate_many(scans[:3])  # then one at a time, then the rest batched (growth between batches)
        for s in scans[3:6]:
            g.integrate(*s)
        g.integrate_many(scans[6:])
    assert new.logodds.shape == ref.logodds.shape
    assert np.array_equal(new.logodds, ref.logodds)
    assert (new.logodds != 0).sum() > 10_000
    assert (new._dirty, new._seen, new._content, new.version) == (ref._dirty, ref._seen, ref._content, ref.version)


def test_scans_without_free_samples_among_others():
    rng = np.random.default_rng(1)
    near = [(np.array([0.3, 0.2]), np.array([0.3, 0.2]) + rng.uniform(-0.03, 0.03, (50, 2))) for _ in range(3)]
    scans = [near[0], (np.zeros(2), rng.uniform(-3.0, 3.0, (100, 2))), near[1], near[2]]
    new, ref = OccupancyGrid(0.05, size_m=2.0), _ReferenceGrid(0.05, size_m=2.0)
    for g in (new, ref):
        g.integrate_many(scans)
        g.integrate_many(near[:1])  # a batch with no free sample at all
    assert np.array_equal(new.logodds, ref.logodds)
    assert (new.logodds < 0).sum() > 1000
