"""Growth of a large matching grid (a rebuilt local map over a building's extent): the fields carried over equal
those made from scratch, and no level is recomputed over the whole grid (that took 100-350 ms a growth on the
25 M-cell long-loop logs)."""

from __future__ import annotations

import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from assistloc_host.slam.grid import LikelihoodField, OccupancyGrid
from test_slam_hot_path import scan_hits


def assert_fields_made_anew(g: OccupancyGrid, what: str) -> None:
    fresh = OccupancyGrid.from_logodds(g.logodds, g.resolution, g.origin)
    if g.sums is not None:  # subcell_surfaces: the fields from the cells' surface points
        fresh.sums = [np.array(a) for a in g.sums]
    for k, (a, b) in enumerate(zip(g.likelihood_fields(), fresh.likelihood_fields(), strict=True)):
        assert np.array_equal(a.field, b.field), f"{what}: level {k}"
        assert (a.vectors is None) == (g.sums is None) and (a.vectors is None or np.array_equal(a.vectors, b.vectors))
        assert np.array_equal(a.known, b.known) and np.array_equal(a.origin, b.origin), what


@pytest.mark.parametrize("subcell, room", [(False, False), (True, False), (True, True)])
def test_growth_of_a_large_grid_carries_its_fields_without_recomputing_them(monkeypatch, subcell: bool,
                                                                          room: bool) -> None:
    """A 60 m grid, blank but for a room in the middle and a wall half a metre from the side about to grow (its
    field reaches into the new margin): grown on every side by pads that are and are not multiples of the coarse
    levels' blocks, with a scan pending, every level equals its computation from scratch on the grown log-odds (a
    misaligned level or a stale border breaks it) and the growth computed no level's field from the occupancy. With
    subcell surfaces, the sums move with the cells and the levels' vectors too (with room: as views, the aligned levels
    refreshed along the old border only)."""
    g = OccupancyGrid(0.05, size_m=2.0, subcell=subcell, room=room)
    g.ensure_contains(-30.0, -30.0, 30.0, 30.0)
    g = g.empty_like()
    for k, pose in enumerate([(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3)]):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
    g.likelihood_fields()
    made = []
    real = LikelihoodField.from_occupied.__func__
    monkeypatch.setattr(LikelihoodField, "from_occupied",
                        classmethod(lambda cls, occ, *a, **kw: made.append(occ.shape) or real(cls, occ, *a, **kw)))
    res, offsets = g.resolution, set()
    for k, extra in enumerate([1, 2, 5, 6, 3, 4, 7, 8]):
        side = k % 4  # left, bottom, right, top
        origin = g.origin.copy()
        rows, cols = g.shape
        x1, y1 = origin + np.array([cols, rows]) * res
        at = [origin[0] + 0.52, origin[1] + 0.52, x1 - 0.52, y1 - 0.52][side]
        along, inward = np.linspace(-0.3, 0.3, 13) + 0.4 * k, at + (1.0 if side < 2 else -1.0)
        if side % 2 == 0:
            g.integrate((inward, 0.4 * k), np.column_stack([np.full(13, at), along]))
        else:
            g.integrate((0.4 * k, inward), np.column_stack([along, np.full(13, at)]))
        g.likelihood_fields()  # the wall is in the fields when its side grows
        pose = (0.3 * k - 1.0, 0.2, 0.5 * k)
        g.integrate(pose[:2], scan_hits(pose, seed=k + 10))  # pending
        box = [-1.0, -1.0, 1.0, 1.0]
        box[side] = [*origin, x1, y1][side] + (extra - 0.5) * res * (1 if side > 1 else -1)  # `extra` cells out
        made.clear()
        g.ensure_contains(*box)
        assert made == [], f"growth {k} computed fields from the occupancy of {made}"
        offsets.update(int(p) % 4 for p in np.rint((origin - g.origin) / res).astype(int) if p)
        assert_fields_made_anew(g, f"grown {k}")
    assert {1, 2, 3} <= offsets  # pads misaligned with the coarse levels' blocks, every way


def grown_on_every_side(g: OccupancyGrid, forget_room: bool, cells: int = 84) -> list[int]:
    """g grown `cells` cells (84, 4.2 m: pads that keep every level's blocks) on each side in turn, a scan
    integrated and the fields made after each growth; with forget_room the grid's buffers are dropped before each
    growth (every growth then allocates and copies, as before buffers had room). Returns the peak bytes allocated by
    each."""
    peaks = []
    res = g.resolution
    for k in range(4):
        rows, cols = g.shape
        x1, y1 = g.origin + np.array([cols, rows]) * res
        box = [-1.0, -1.0, 1.0, 1.0]
        box[k] = [*g.origin, x1, y1][k] + (cells - 80.5) * res * (1 if k > 1 else -1)
        if forget_room:
            g._room.clear()
        tracemalloc.start()
        try:
            g.ensure_contains(*box)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
        pose = (0.5 * k - 1.0, 0.3, 0.4 * k)
        g.integrate(pose[:2], scan_hits(pose, seed=k + 20))
        g.likelihood_fields()
    return peaks


def assert_same_cells(a: OccupancyGrid, b: OccupancyGrid) -> None:
    """Two grids holding the same cells: origin, log-odds, known mask and every level's field, to the bit."""
    assert np.array_equal(a.origin, b.origin) and np.array_equal(a.logodds, b.logodds)
    assert np.array_equal(a._known, b._known)
    for fa, fb in zip(a.likelihood_fields(), b.likelihood_fields(), strict=True):
        assert np.array_equal(fa.field, fb.field)


def rebuilt_120m() -> OccupancyGrid:
    """A matching grid (with room) grown to 120 m, rebuilt empty over it, two scans mapped and its fields made."""
    g = OccupancyGrid(0.05, size_m=2.0, room=True)
    g.ensure_contains(-60.0, -60.0, 60.0, 60.0)
    g = g.empty_like()
    for k, pose in enumerate([(0.0, 0.0, 0.0), (-1.0, 0.5, 0.3)]):
        g.integrate(pose[:2], scan_hits(pose, seed=k))
    g.likelihood_fields()
    return g


def test_most_growths_move_a_view_instead_of_copying() -> None:
    """A rebuilt 120 m grid (arrays of 88 MB) with a room mapped, grown on each side by 4.2 m (within the room its
    buffers leave around it): no growth allocates a twentieth of the arrays (before: a new array of
    the grown size each), and the log-odds, the known mask and every level are those of growing by copies, to the
    bit (and those made from scratch); so they are after growths by 83 cells, which misalign the coarse levels
    (stamped anew in their buffers, cleared first)."""
    moved, copied = rebuilt_120m(), rebuilt_120m()
    arrays = moved.logodds.nbytes + moved._known.nbytes + sum(f.field.nbytes for f in moved.likelihood_fields())
    buffers = {key: room[1] for key, room in moved._room.items()}
    peaks = grown_on_every_side(moved, forget_room=False)
    assert max(peaks) < arrays / 20, f"growths allocated {peaks} bytes, arrays of {arrays}"
    assert all(moved._room[key][1] is buf for key, buf in buffers.items()), "a growth allocated a new buffer"
    assert moved.logodds.base is not None  # a view
    grown_on_every_side(copied, forget_room=True)
    assert_same_cells(moved, copied)
    assert_fields_made_anew(moved, "moved views")
    grown_on_every_side(moved, forget_room=False, cells=83)
    grown_on_every_side(copied, forget_room=True, cells=83)
    assert_same_cells(moved, copied)
    assert_fields_made_anew(moved, "misaligned in the same buffers")


def test_a_rebuilt_grid_touches_no_memory_until_mapped() -> None:
    """empty_like of a 25 M-cell grid (100 MB of log-odds) leaves its pages unmapped (np.zeros_like wrote every one:
    60-90 ms on the long-loop logs' rebuild scans)."""
    statm = Path("/proc/self/statm")
    if not statm.exists():
        pytest.skip("resident memory is read from /proc/self/statm (Linux)")
    g = OccupancyGrid(0.05, size_m=2.0, room=True)
    g.ensure_contains(-125.0, -125.0, 125.0, 125.0)
    page = os.sysconf("SC_PAGE_SIZE")
    before = int(statm.read_text().split()[1]) * page
    fresh = g.empty_like()
    grown = int(statm.read_text().split()[1]) * page - before
    assert fresh.shape == g.shape and not fresh.logodds.any()
    assert grown < g.logodds.nbytes / 10, f"{grown / 1e6:.0f} MB resident for {g.logodds.nbytes / 1e6:.0f} MB"


def test_a_grid_without_address_space_for_its_room_grows_by_copies(monkeypatch) -> None:
    """Where the room's buffer cannot be mapped (a 32-bit system has 3 GB of address space, a grid with room asks
    for about 1.5 GB per grid, two during a rebuild), the grid grows by copies instead, to the same cells."""
    import assistloc_host.slam.grid as grid_module

    def no_room(shape, dtype):
        raise OSError(12, "Cannot allocate memory")

    roomy = rebuilt_120m()
    monkeypatch.setattr(grid_module, "_small_pages", no_room)
    cramped = rebuilt_120m()
    assert cramped.logodds.base is None or cramped.logodds.base.shape == cramped.logodds.shape  # no room around it
    grown_on_every_side(roomy, forget_room=False, cells=83)
    grown_on_every_side(cramped, forget_room=False, cells=83)
    assert_same_cells(roomy, cramped)
    assert_fields_made_anew(cramped, "grown by copies")
