"""The sub-cell surfaces' fields made cheaper without changing them (SlamConfig.subcell_surfaces): the stamp in
chunks and within a box equals its definition, as does the sampling; a replaced map is let go one buffer a scan."""

from __future__ import annotations

import weakref

import numpy as np
import pytest

from assistloc_host.slam import grid
from assistloc_host.slam.grid import LikelihoodField, _DISK, _stamp_surface, _tent
from assistloc_host.slam.mapper import Slam, SlamConfig

from test_slam_rebuild_check import POSES, _scan


def reference_stamp(shape: tuple[int, int], i: np.ndarray, j: np.ndarray, ox: np.ndarray, oy: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The definition at level 0 (one hit a cell): each node holds the largest M(d) over the cells' surface points
    within the disk, and the offset to the point that gives it; among points that tie, the last in row-major order."""
    field, vectors = np.zeros(shape), np.zeros(shape, np.complex64)
    order = np.lexsort((j, i))
    for k in order:
        offsets = (ox[k] - 0.5 - _DISK[1]) + 1j * (oy[k] - 0.5 - _DISK[0])
        for di, dj, v, value in zip(_DISK[0], _DISK[1], offsets, _tent(np.abs(offsets))[0]):
            a, b = i[k] + di, j[k] + dj
            if 0 <= a < shape[0] and 0 <= b < shape[1] and value > 0 and value >= field[a, b]:  # a later tie wins
                field[a, b], vectors[a, b] = value, v
    return field, vectors


@pytest.mark.parametrize("chunk", [1 << 15, 3 * 29, 29])  # one chunk; three points a chunk; one a chunk
def test_the_stamp_in_chunks_and_within_a_box_equals_the_definition(chunk: int, monkeypatch) -> None:
    """Random surface points and points on cell centres two cells apart (the node between them ties): the field
    and the vectors as the definition has them, to the bit, however the candidates are chunked; stamped within a
    box, the same inside it and nothing written outside it."""
    monkeypatch.setattr(grid, "_CHUNK_SAMPLES", chunk)
    rng = np.random.default_rng(3)
    shape = (24, 30)
    cells = rng.choice(shape[0] * shape[1], 40, replace=False)
    i, j = np.divmod(np.sort(np.r_[cells[:30], 10 * 30 + np.arange(2, 28, 2)]), shape[1])
    i, j = np.divmod(np.unique(i * shape[1] + j), shape[1])
    ox, oy = rng.uniform(0, 1, len(i)), rng.uniform(0, 1, len(i))
    on_row = i == 10
    ox[on_row], oy[on_row] = 0.5, 0.5  # on their centres: ties between them
    n = np.ones(len(i))
    want_f, want_v = reference_stamp(shape, i, j, ox, oy)
    field, vectors = np.zeros(shape), np.zeros(shape, np.complex64)
    _stamp_surface(field, vectors, i, j, ox, oy, n, 1)
    assert np.array_equal(field, want_f) and np.array_equal(vectors, want_v)
    assert np.array_equal(vectors[10, 3:27:2], np.full(12, 1.0))  # the later (right) point won each tie
    box = (5, 7, 19, 22)
    field, vectors = np.full(shape, 7.0), np.full(shape, 7 + 7j, np.complex64)
    field[box[0]:box[2], box[1]:box[3]] = 0.0
    vectors[box[0]:box[2], box[1]:box[3]] = 0.0
    _stamp_surface(field, vectors, i, j, ox, oy, n, 1, box)
    inside = np.zeros(shape, bool)
    inside[box[0]:box[2], box[1]:box[3]] = True
    assert np.array_equal(field[inside], want_f[inside]) and np.array_equal(vectors[inside], want_v[inside])
    assert (field[~inside] == 7.0).all() and (vectors[~inside] == 7 + 7j).all()


def test_sampling_takes_the_surface_value_where_all_four_nodes_have_a_surface_and_else_the_bilinear() -> None:
    """Per point: where all four nodes around it hold a value, M of the blended offsets and its gradient; where one
    holds none (the fringe), the bilinear value of the nodes and its gradient."""
    rng = np.random.default_rng(5)
    field = rng.uniform(0.05, 1.0, (20, 20))
    field[rng.uniform(0, 1, field.shape) < 0.2] = 0.0
    vectors = (rng.uniform(-2, 2, field.shape) + 1j * rng.uniform(-2, 2, field.shape)).astype(np.complex64)
    fld = LikelihoodField(field, 0.05, (0.0, 0.0), vectors=vectors)
    pts = rng.uniform(0.1, 0.9, (400, 2))
    val, gx, gy = fld.sample(pts)
    plain = LikelihoodField(field, 0.05, (0.0, 0.0))
    bil = plain.sample(pts)
    u, v = pts[:, 0] / 0.05 - 0.5, pts[:, 1] / 0.05 - 0.5
    j, i = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j, v - i
    near = (field[i, j] > 0) & (field[i, j + 1] > 0) & (field[i + 1, j] > 0) & (field[i + 1, j + 1] > 0)
    assert near.any() and not near.all()
    a = ((1 - fv) * ((1 - fu) * vectors[i, j] + fu * vectors[i, j + 1])
         + fv * ((1 - fu) * vectors[i + 1, j] + fu * vectors[i + 1, j + 1]))
    m, slope = _tent(np.abs(a))
    du = (1 - fv) * (vectors[i, j + 1] - vectors[i, j]) + fv * (vectors[i + 1, j + 1] - vectors[i + 1, j])
    dv = (1 - fu) * (vectors[i + 1, j] - vectors[i, j]) + fu * (vectors[i + 1, j + 1] - vectors[i, j + 1])
    slope /= np.maximum(np.abs(a), 1e-9) * 0.05
    want = (np.where(near, m, bil[0]), np.where(near, slope * (a.conj() * du).real, bil[1]),
            np.where(near, slope * (a.conj() * dv).real, bil[2]))
    for got, exp in zip((val, gx, gy), want):
        assert np.allclose(got, exp, rtol=1e-12, atol=1e-12)


def _rebuild_on_next_scan(slam: Slam) -> None:
    """A solve that ends where the graph is, its rebuilt map (every keyframe) applied on the next scan."""
    g = slam.graph
    g.start_solve()
    g._x = np.array(g.nodes)
    g._phases = []  # ended
    rebuilt = slam._grid.empty_like()
    slam._integrate_many(rebuilt, g._x, slam.keyframes)
    slam._update = [rebuilt, [], set(range(len(g.nodes))), [0]]


def test_a_replaced_map_is_let_go_one_buffer_a_scan() -> None:
    """A rebuilt map replaces the matching map: the old map's buffers are not freed with it (that cost one scan
    60-90 ms on freiburg-campus) but one on each scan after, until none is left; a map replaced while an older one's
    buffers still wait lets those go at once (at most one old map waits)."""
    slam = Slam(SlamConfig(loop_closure=False))
    for k, pose in enumerate(POSES[:3]):
        slam.process(float(k), _scan(pose), pose)
    _rebuild_on_next_scan(slam)
    refs = [weakref.ref(b) for b in slam._grid.buffers()]
    assert len(refs) >= 4  # log-odds, known mask, three levels
    slam.process(3.0, _scan(POSES[3]), POSES[3])
    assert slam.rebuilds == 1
    alive = [sum(r() is not None for r in refs)]
    for k in range(len(refs)):
        slam.process(4.0 + k, _scan(POSES[3]), POSES[3])
        alive.append(sum(r() is not None for r in refs))
    assert alive == list(range(len(refs), -1, -1))
    _rebuild_on_next_scan(slam)
    second = [weakref.ref(b) for b in slam._grid.buffers()]
    slam.process(20.0, _scan(POSES[3]), POSES[3])
    slam.process(21.0, _scan(POSES[3]), POSES[3])  # one of the second map's let go
    _rebuild_on_next_scan(slam)
    slam.process(22.0, _scan(POSES[3]), POSES[3])
    assert slam.rebuilds == 3 and all(r() is None for r in second)
