"""Log-odds occupancy grid that grows with the explored area, and the likelihood-field pyramid scans match against."""

from __future__ import annotations

import math
import mmap

import numpy as np

_GROW_MARGIN_M = 4.0  # grow by at least this much so growth is rare
_ROOM_MIN_CELLS = 1 << 20  # a grid with room gets it from this size on (below, a growth's copy is a few ms)
_BATCH_SCANS = 32  # integrate_many samples at most this many scans' rays together (bounded temporaries)
_CHUNK_SAMPLES = 1 << 15  # free samples formed at once (their temporaries fit in a core's cache)
# 10⁸ cells: 400 MB of log-odds plus about as much for the likelihood fields; 500 m x 500 m at 5 cm, larger than any
# building in the public SLAM logs. A pose from a corrupt or diverged input must not make the grid allocate TiB.
MAX_CELLS = 100_000_000


class MapTooLargeError(ValueError):
    """The map would grow beyond MAX_CELLS cells."""


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class OccupancyGrid:
    """Log-odds occupancy (rows = y, cols = x); cell (0, 0) has its lower-left corner at `origin`.

    Free and occupied updates are the Hector values (p = 0.4 / 0.9). The log-odds are clamped, so a few passes that
    see through a cell clear it again: obstacles that move away fade out of the map.

    With `room` (the map a robot matches against, which grows to a building's extent) the arrays are views into
    buffers of MAX_CELLS cells (only virtual: np.zeros maps a page when first touched, and nothing is written outside
    the views), so a growth moves the views instead of copying what is mapped; without (a loop-closure submap, small
    and cached by the hundred) a growth copies.
    """

    def __init__(self, resolution: float = 0.05, size_m: float = 10.0, center: tuple[float, float] = (0.0, 0.0),
                 p_free: float = 0.4, p_occ: float = 0.9, clamp: float = 3.5, room: bool = False,
                 surface_max_gap: float = 0.25, surface_follow_gap: float | None = None,
                 range_sigma: tuple[float, float] = (0.002, 0.005), subcell: bool = False,
                 coarse_fine_field: str | None = None) -> None:
        if resolution <= 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if coarse_fine_field not in (None, "offsets"):
            raise ValueError(f"coarse_fine_field must be None or 'offsets', not {coarse_fine_field!r}")
        if subcell and coarse_fine_field:
            raise ValueError("coarse_fine_field and subcell: choose one (sub-cell surfaces place every level's walls)")
        self.resolution = float(resolution)
        self.surface_max_gap = surface_max_gap  # consecutive hits closer than this are joined (_surface_fill)
        # ... and, if set, farther ones up to this on one continuous surface (_on_one_surface), judged against the
        # sensor's range noise range_sigma = (const, rel): sigma = const + rel * r
        self.surface_follow_gap = surface_follow_gap
        self.range_sigma = range_sigma
        n = int(math.ceil(size_m / resolution))
        self.origin = np.array([center[0] - n * resolution / 2, center[1] - n * resolution / 2])
        self.logodds = np.zeros((n, n), dtype=np.float32)
        # With `subcell`, where in its cell each cell's surface lies: per cell the sums of its hits' offsets from the
        # cell's lower-left corner (in cells) and their count (_SUMS), restarted when the cell turns free; the fields
        # then measure d to that mean point instead of the cell's centre (_stamp_surface).
        self.sums: list[np.ndarray] | None = [np.zeros((n, n), np.float32) for _ in _SUMS] if subcell else None
        # The coarse levels from the fine cells, not from the max-pooled occupancy (_stamp), which puts a wall on the
        # coarse lattice, up to half a coarse cell from where the fine map has it. "offsets": the level is stamped
        # as sub-cell surfaces are (_stamp_surface), the points the fine cells' centres (pooled per level cell),
        # sampled by interpolating the offset to them.
        self.coarse_fine_field = coarse_fine_field
        self.l_free = _logit(p_free)
        self.l_occ = _logit(p_occ)
        self.clamp = clamp
        self.version = 0  # bumped on every change
        self._fields: list[LikelihoodField] | None = None
        self._known: np.ndarray | None = None
        # Cells whose occupancy flipped since the fields were made: a box, "all", or None (nothing; on a grid that has
        # never had fields, a blank one: its fields start as zeros and only the box it got since is computed). The
        # fields depend on occupancy only; a free pass through free space changes just the known mask, tracked apart
        # (`_seen`), so a long ray does not make its whole box's distance transform be redone.
        self._dirty: tuple[int, int, int, int] | str | None = None
        self._seen: tuple[int, int, int, int] | None = None
        # Every cell ever updated lies in this box (None: none), so the log-odds, the known mask and the fields are 0
        # outside it (the fields beyond their reach around it): a growth copies that box, not the grid.
        self._content: tuple[int, int, int, int] | None = None
        self.room = room
        # What a growth left: per array ("logodds", "known", the sums, field level k, level k's ("vectors", k)),
        # (the array, its buffer, its first row and column in it); the buffer is zero outside the array.
        self._room: dict[str | int | tuple[str, int], tuple[np.ndarray, np.ndarray, int, int]] = {}
        self._grown = (False, False, False, False)  # the sides (bottom, left, top, right) the map has grown on

    def empty_like(self) -> "OccupancyGrid":
        """An unobserved grid over the same cells (a rebuild that need not grow step by step)."""
        g = OccupancyGrid(self.resolution, size_m=self.resolution, room=self.room, surface_max_gap=self.surface_max_gap,
                          surface_follow_gap=self.surface_follow_gap, range_sigma=self.range_sigma,
                          subcell=self.sums is not None, coarse_fine_field=self.coarse_fine_field)
        g._grown = self._grown  # the map grows on where it grew
        g.logodds = g._roomy("logodds", self.shape, self.logodds.dtype)  # with room: its first growths move a view
        if g.sums is not None:
            g.sums = [g._roomy(key, self.shape, np.float32) for key in _SUMS]
        g.origin = self.origin.copy()
        g.l_free, g.l_occ, g.clamp = self.l_free, self.l_occ, self.clamp
        return g

    def buffers(self) -> list[np.ndarray]:
        """The arrays that own the grid's memory (the bases of its views), to be let go of one at a time."""
        arrays = [self.logodds, self._known, *(self.sums or []), *(room[1] for room in self._room.values())]
        for fld in self._fields or []:
            arrays += [fld.field, fld.vectors]
        roots = {}
        for a in arrays:
            while isinstance(a, np.ndarray) and isinstance(a.base, np.ndarray):
                a = a.base
            if isinstance(a, np.ndarray):
                roots[id(a)] = a
        return list(roots.values())

    @classmethod
    def from_logodds(cls, logodds: np.ndarray, resolution: float, origin) -> "OccupancyGrid":
        g = cls(resolution, size_m=resolution)
        g.logodds = np.ascontiguousarray(logodds, dtype=np.float32)
        g.origin = np.asarray(origin, float)[:2].copy()
        g._dirty = "all"
        g._content = (0, 0, *g.logodds.shape)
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

    def contains(self, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
        """The box lies inside the grid's arrays."""
        rows, cols = self.logodds.shape
        x1, y1 = self.origin[0] + cols * self.resolution, self.origin[1] + rows * self.resolution
        return bool(xmin >= self.origin[0] and ymin >= self.origin[1] and xmax < x1 and ymax < y1)

    def ensure_contains(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow the arrays (keeping content) so the box fits with a margin."""
        if self.contains(xmin, ymin, xmax, ymax):
            return
        res = self.resolution
        rows, cols = self.logodds.shape
        x1, y1 = self.origin[0] + cols * res, self.origin[1] + rows * res
        pad = int(math.ceil(_GROW_MARGIN_M / res))
        left = pad if xmin < self.origin[0] else 0
        left += max(0, int(math.ceil((self.origin[0] - xmin) / res)))
        bottom = pad if ymin < self.origin[1] else 0
        bottom += max(0, int(math.ceil((self.origin[1] - ymin) / res)))
        right = (pad + max(0, int(math.ceil((xmax - x1) / res)))) if xmax >= x1 else 0
        top = (pad + max(0, int(math.ceil((ymax - y1) / res)))) if ymax >= y1 else 0
        if (rows + bottom + top) * (cols + left + right) > MAX_CELLS:
            raise MapTooLargeError(
                f"map would span x {min(xmin, self.origin[0]):.1f}..{max(xmax, x1):.1f} m, "
                f"y {min(ymin, self.origin[1]):.1f}..{max(ymax, y1):.1f} m: more than {MAX_CELLS:,} cells of "
                f"{res} m (a pose far off the mapped area: corrupt input or a diverged estimate)")
        shape = (rows + bottom + top, cols + left + right)
        self._grown = tuple(a or n > 0 for a, n in zip(self._grown, (bottom, left, top, right)))
        self.logodds = self._moved("logodds", self.logodds, shape, bottom, left, self._content)
        if self.sums is not None:  # offsets from their own cell's corner: a growth by whole cells keeps them
            self.sums = [self._moved(key, a, shape, bottom, left, self._content) for key, a in zip(_SUMS, self.sums)]
        self.origin = self.origin - np.array([left * res, bottom * res])
        self.version += 1
        self._grow_fields(bottom, left, rows, cols)

    def _moved(self, key: str | int, a: np.ndarray, shape: tuple[int, int], dr: int, dc: int,
               box: tuple[int, int, int, int] | None) -> np.ndarray:
        """a at offset (dr, dc) in zeros of `shape`, a being 0 outside the box (r0, c0, r1, c1; None: all 0): where
        a is the view a growth left (`_room`) and its buffer holds the new extent, a view of it moved by (dr, dc)
        (nothing copied); else a view into a new buffer with room around it, only the box copied in."""
        out = self._view_moved(key, a, shape, dr, dc)
        if out is not None:
            return out
        out = self._roomy(key, shape, a.dtype)
        if box is not None:
            r0, c0, r1, c1 = box
            out[r0 + dr:r1 + dr, c0 + dc:c1 + dc] = a[r0:r1, c0:c1]
        return out

    def _view_moved(self, key: str | int | tuple[str, int], a: np.ndarray, shape: tuple[int, int], dr: int, dc: int
                    ) -> np.ndarray | None:
        """_moved's view of the buffer a growth left for a, if a is that view and the buffer holds the new extent."""
        room = self._room.get(key)
        if room is None or room[0] is not a:
            return None
        _, buf, r, c = room
        r, c = r - dr, c - dc
        if r < 0 or c < 0 or r + shape[0] > buf.shape[0] or c + shape[1] > buf.shape[1]:
            return None
        out = buf[r:r + shape[0], c:c + shape[1]]
        self._room[key] = (out, buf, r, c)
        return out

    def _roomy(self, key: str | int | tuple[str, int], shape: tuple[int, int], dtype) -> np.ndarray:
        """Zeros of `shape`, on a grid with room a view into a new buffer with room on each side (`_room`): the
        buffer holds MAX_CELLS (the most a grid may have; counted in fine cells, level k's are 4^k), its room on a
        side the map has grown on four times that on another (it grows on where it grew; a rebuilt grid's, the sides
        of the grid it replaces)."""
        level = key if isinstance(key, int) else key[1] if isinstance(key, tuple) else 0  # ("vectors", k): level k's
        cells = shape[0] * shape[1] * (1 << 2 * level)
        share = np.zeros(4)
        if self.room and cells >= _ROOM_MIN_CELLS:
            # (1 + x (w_b + w_t)) (1 + x (w_l + w_r)) = MAX_CELLS / cells, for x
            w = np.where(self._grown, 1.0, 0.25)
            a, c = w[0] + w[2], w[1] + w[3]
            x = (math.sqrt((a + c) ** 2 + 4 * a * c * (MAX_CELLS / cells - 1.0)) - (a + c)) / (2 * a * c)
            share = x * w
        b, l, t, r = (int(n * a) for n, a in zip(shape * 2, share))
        buf = None
        if share.any():
            try:
                buf = _small_pages((shape[0] + b + t, shape[1] + l + r), dtype)
            except (OSError, OverflowError):  # no address space for the room (a 32-bit system): copy on growth
                b = l = 0
        if buf is None:
            buf = np.zeros(shape, dtype)
        out = buf[b:b + shape[0], l:l + shape[1]]
        self._room[key] = (out, buf, b, l)
        return out

    def _grow_fields(self, bottom: int, left: int, rows: int, cols: int) -> None:
        """Carry the fields over a growth that put `bottom` rows below and `left` columns left of the old rows x cols.

        Recomputing them over the whole grid took 100-350 ms a growth on a 25 M-cell map, and copying the padded
        arrays about as much, and recomputing a level densely over the box of updated cells (`_content`) 70-120 ms.
        Most growths now move a view in a buffer with room (`_view_moved`): the log-odds and the known mask, and a
        level whose blocks stay aligned (both pads multiples of its factor: it pools the same cells), which is then
        recomputed along the old border only, where occupied cells reach into the new margin. A level that is not
        aligned is stamped anew from the occupied cells (`_stamp`: they are few, walls are lines) into its buffer
        cleared where it held values (writing to pages not yet mapped costs a fault each: 80 ms on 20 M cells), and
        a level without room left into new zeros; where the log-odds or the known mask have no room left, the box is
        copied (`_moved`). Pending changes (dirty, seen) move with the cells; a blank grid stays blank."""
        old = self._content
        self._dirty, self._seen, self._content = (
            box if box is None or box == "all" else (box[0] + bottom, box[1] + left, box[2] + bottom, box[3] + left)
            for box in (self._dirty, self._seen, self._content))
        if self._dirty == "all" or self._fields is None:
            return
        shape = self.logodds.shape
        known = self._known = self._moved("known", self._known, shape, bottom, left, old)
        occupied = None
        for k, fld in enumerate(self._fields):
            f = 1 << k
            own = (-(-shape[0] // f), -(-shape[1] // f))
            moved = self._view_moved(k, fld.field, own, bottom // f, left // f)
            vectors = None if fld.vectors is None else self._view_moved(("vectors", k), fld.vectors, own,
                                                                        bottom // f, left // f)
            if moved is None or bottom % f or left % f or (fld.vectors is not None and vectors is None):
                if moved is None:
                    moved = self._roomy(k, own, fld.field.dtype)
                elif old is not None:  # the same buffer, about where the content was (its pages already mapped)
                    r0, c0, r1, c1 = _reach_box(old, f, fld.field.shape)
                    fld.field[r0:r1, c0:c1] = 0.0
                if fld.vectors is not None and vectors is None:
                    vectors = self._roomy(("vectors", k), own, np.complex64)
                elif vectors is not None and old is not None:
                    r0, c0, r1, c1 = _reach_box(old, f, fld.vectors.shape)
                    fld.vectors[r0:r1, c0:c1] = 0.0
                new = self._fields[k] = LikelihoodField(moved, fld.cell, self.origin, known, f, vectors)
                if self._content is not None:
                    if occupied is None:
                        occupied = self._occupied_cells()
                    if vectors is None:
                        _stamp(new.field, *occupied[:2], f)
                    else:
                        if len(occupied) == 2:  # with their surface points, once for all levels
                            occupied = (*occupied, *_surface_points(self.sums, *occupied))
                        _stamp_surface(new.field, vectors, *occupied, f)
                continue
            new = self._fields[k] = LikelihoodField(moved, fld.cell, self.origin, known, f, vectors)
            if old is None:
                continue
            (r0, c0, r1, c1), b1, a1 = self._content, bottom + rows, left + cols
            for box in ((bottom, c0, bottom + 1, c1), (b1 - 1, c0, b1, c1), (r0, left, r1, left + 1),
                        (r0, a1 - 1, r1, a1)):  # the old border where the box meets it
                if box[0] < box[2] and box[1] < box[3]:
                    new.refresh(self.logodds, *box, f, self.sums)

    def _level_vectors(self, k: int) -> bool:
        """Whether level k keeps offsets to its surface points (sub-cell surfaces, or coarse_fine_field "offsets")."""
        return self.sums is not None or (self.coarse_fine_field == "offsets" and k > 0)

    def _occupied_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the occupied cells (all in the content box)."""
        return _occupied_in(self.logodds, self._content)

    def integrate(self, sensor_xy, endpoints: np.ndarray) -> None:
        """Add one scan: cells along each ray are observed free, end cells occupied (inverse sensor model).

        endpoints (N, 2) are the hits in the map frame, in scan order.
        """
        self.integrate_many([(sensor_xy, endpoints)])

    def integrate_many(self, scans) -> None:
        """Add scans (sensor_xy, endpoints) in order, as integrate() one after the other does; the rays of consecutive
        scans that need no growth of the grid are sampled together (fewer, larger array operations: a map rebuild
        integrates tens of keyframes), each scan's cells are then updated in turn."""
        todo = []
        for sensor_xy, endpoints in scans:
            if len(endpoints) == 0:
                continue
            sx, sy = float(sensor_xy[0]), float(sensor_xy[1])
            lo, hi = endpoints.min(axis=0), endpoints.max(axis=0)
            todo.append(((sx, sy), endpoints,
                         (min(lo[0], sx) - 0.5, min(lo[1], sy) - 0.5, max(hi[0], sx) + 0.5, max(hi[1], sy) + 0.5)))
        i = 0
        while i < len(todo):
            self.ensure_contains(*todo[i][2])
            j = i + 1
            while (j < len(todo) and j - i < _BATCH_SCANS and todo[j][1].dtype == todo[i][1].dtype
                   and self.contains(*todo[j][2])):
                j += 1
            self._integrate_fitting(todo[i:j])
            i = j

    def _integrate_fitting(self, todo: list) -> None:
        """integrate() of scans ((sx, sy), endpoints, box) the grid already holds."""
        if self.logodds.strides[1] != self.logodds.itemsize:  # updated through a flat view below
            self.logodds = np.ascontiguousarray(self.logodds)
        res = self.resolution
        counts = np.array([len(t[1]) for t in todo])
        hits = todo[0][1] if len(todo) == 1 else np.concatenate([t[1] for t in todo])
        sensors = np.array([t[0] for t in todo])
        d = hits - np.repeat(sensors, counts, axis=0)
        length = np.hypot(d[:, 0], d[:, 1])
        step = res * 0.7
        # Free samples stop short of the hit: by one cell, and on surfaces seen at grazing incidence by the length
        # over which the ray runs within 1.5 cells of the surface, or far walls erode under the rays sliding along
        # them and the eroded pattern drags the matcher along corridors.
        margin = _free_margin(_incidence(hits, d, length, counts), res, counts)
        n = np.maximum(((length - margin) / step).astype(np.int64), 0)
        samples = np.add.reduceat(n, np.cumsum(counts) - counts)  # per scan
        also = None if self.surface_follow_gap is None else _on_one_surface(
            hits, d, length, counts, self.surface_follow_gap, self.range_sigma)
        fill, fills = _surface_fill(hits, counts, res, self.surface_max_gap, also)
        hit_cells, fill_cells = self.cell_of(hits), self.cell_of(fill)
        if self.sums is not None:  # where in its cell each hit and fill sample lies (cells)
            hit_at = np.concatenate([(hits - self.origin) / res - hit_cells, (fill - self.origin) / res - fill_cells])
        ray_end, sample_end, fill_end = np.cumsum(counts), np.cumsum(samples), np.cumsum(fills)
        k = 0
        while k < len(todo):
            # The free samples of the next scans, up to _CHUNK_SAMPLES of them (at least one scan): a long outdoor
            # scan has 50,000, a rebuild's batch a million, and the per-sample temporaries of a chunk stay in cache.
            m = max(k + 1, int(np.searchsorted(sample_end, sample_end[k] - samples[k] + _CHUNK_SAMPLES, "right")))
            r0, r1 = ray_end[k] - counts[k], ray_end[m - 1]
            fx, fy = _free_cells(d[r0:r1], n[r0:r1], length[r0:r1], sensors[k:m], samples[k:m], self.origin, res, step)
            s0 = 0
            for j in range(k, m):
                s1 = s0 + samples[j]
                within = None if self.sums is None else np.concatenate(
                    [hit_at[ray_end[j] - counts[j]:ray_end[j]],
                     hit_at[len(hits) + fill_end[j] - fills[j]:len(hits) + fill_end[j]]])
                self._update_cells(fx[s0:s1], fy[s0:s1],
                                   np.concatenate([hit_cells[ray_end[j] - counts[j]:ray_end[j]],
                                                   fill_cells[fill_end[j] - fills[j]:fill_end[j]]]), within)
                s0 = s1
            k = m

    def _update_cells(self, fx: np.ndarray, fy: np.ndarray, hc: np.ndarray, within: np.ndarray | None = None) -> None:
        """One scan's update: free cells (fx, fy; overwritten), hit cells hc (N, 2) as (col, row), the hits' offsets
        in their cells `within` (N, 2; with sums)."""
        # Each cell gets at most one update per scan and a hit wins over a pass; the window (the box of the scan's
        # cells) is what it has seen.
        (hc0, hr0), (hc1, hr1) = hc.min(axis=0), hc.max(axis=0)
        c0, r0 = fx.min(initial=hc0), fy.min(initial=hr0)
        c1, r1 = fx.max(initial=hc1) + 1, fy.max(initial=hr1) + 1
        flat, stride = _flat(self.logodds)
        # Cells by flat index into the grid. A cell passed by several samples of the scan gets the same update from
        # each (all read its value before the scan), so it is updated once without the duplicates being found; a
        # hit's cell is read before the passes are written and written after them, so the hit wins over a pass.
        hits = hc[:, 1] * stride + hc[:, 0]
        fy *= stride
        fy += fx
        before = flat[hits]
        passed = _add_clamped(flat, fy, flat[fy], self.l_free, self.clamp)
        flipped = [_not_in(passed, hits) if len(passed) else passed,  # a hit's cell flips by its hit only
                   _add_clamped(flat, hits, before, self.l_occ, self.clamp)]
        if within is not None:
            self._add_sums(hits, within, flipped[0], stride)
        self.version += 1
        self._seen = _union(self._seen, (r0, c0, r1, c1))
        self._content = _union(self._content, (r0, c0, r1, c1))
        if self._dirty == "all":  # the fields are recomputed in full anyway
            return
        cells = np.concatenate(flipped)
        if len(cells):
            rows, cols = np.divmod(cells, stride)
            self._dirty = _union(self._dirty, (rows.min(), cols.min(), rows.max() + 1, cols.max() + 1))
        if within is not None:  # a hit moves its cell's surface point, occupied or not: the fields change there too
            self._dirty = _union(self._dirty, (hr0, hc0, hr1 + 1, hc1 + 1))

    def _add_sums(self, at: np.ndarray, within: np.ndarray, freed: np.ndarray, stride: int) -> None:
        """Add the hits (cells `at`, flat indices into the log-odds, whose rows are `stride` apart; offsets `within`)
        to their cells' sums; restart the sums of the cells `freed` (likewise): what a cell held before it was seen
        through was another surface (an obstacle that moved away)."""
        order = np.argsort(at, kind="stable")  # summed per cell (np.add.at: 3x slower)
        at = at[order]
        first = np.flatnonzero(np.r_[True, at[1:] != at[:-1]])
        cells = at[first]
        adds = (np.add.reduceat(within[order, 0], first), np.add.reduceat(within[order, 1], first),
                np.diff(np.r_[first, len(at)]))
        flats = [_flat(a) for a in self.sums]
        index = {stride: (freed, cells)}  # per row stride (the three arrays' are alike): the cells' flat indices
        for (flat, own), add in zip(flats, adds):
            if own not in index:
                index[own] = tuple(a // stride * own + a % stride for a in (freed, cells))
            freed_at, cells_at = index[own]
            flat[freed_at] = 0.0
            flat[cells_at] += add

    def likelihood_fields(self, levels: int = 3) -> list["LikelihoodField"]:
        """Matching maps, finest first: level k has cells 2^k times larger (max-pooled occupancy; with
        coarse_fine_field "offsets", the coarse levels stamped from the fine cells' centres as surface points).

        Kept between calls and recomputed only around the cells changed since (plus the fields' reach); on a grid
        that was blank when made (`empty_like`), only around what it got since, so a rebuilt local map costs what its
        keyframes cover, not the whole building.
        """
        blank = self._fields is None and self._dirty != "all"
        if blank:  # blank so far: a fresh grid being rebuilt near the robot, or a loop-closure submap
            self._known = self._roomy("known", self.shape, bool)
            rows, cols = self.shape
            own = [(-(-rows // (1 << k)), -(-cols // (1 << k))) for k in range(levels)]
            self._fields = [LikelihoodField(self._roomy(k, own[k], float), self.resolution * (1 << k), self.origin,
                                            self._known, 1 << k,
                                            self._roomy(("vectors", k), own[k], np.complex64)
                                            if self._level_vectors(k) else None)
                            for k in range(levels)]
            for fld in self._fields:
                fld.blank = fld.vectors is not None
        if self._fields is None or len(self._fields) != levels or self._dirty == "all":
            self._known = self.known()
            occ = self.occupied()
            if any(self._level_vectors(k) for k in range(levels)):
                i, j = np.divmod(np.flatnonzero(occ), occ.shape[1])
                at = _surface_points(self.sums, i, j)
            self._fields = []
            for k in range(levels):
                if not self._level_vectors(k):
                    self._fields.append(LikelihoodField.from_occupied(
                        occ, self.resolution * (1 << k), self.origin, 1 << k, known=self._known))
                else:
                    own = (-(-occ.shape[0] // (1 << k)), -(-occ.shape[1] // (1 << k)))
                    fld = LikelihoodField(np.zeros(own), self.resolution * (1 << k), self.origin, self._known,
                                          1 << k, np.zeros(own, np.complex64))
                    _stamp_surface(fld.field, fld.vectors, i, j, *at, 1 << k)
                    self._fields.append(fld)
        else:
            if self._seen is not None:
                r0, c0, r1, c1 = self._seen
                self._known[r0:r1, c0:c1] = self.logodds[r0:r1, c0:c1] != 0.0
            with_vectors = any(fld.vectors is not None for fld in self._fields)
            if blank and not with_vectors and self._dirty is not None:
                # Every occupied cell flipped since the grid was blank, so lies in the dirty box: each level is the
                # stamp of those cells into its zeros (_stamp: to the bit what refresh computes over the box from
                # the pooled occupancy, without the box's rasters and copy), the cells found once for all levels.
                i, j = _occupied_in(self.logodds, self._dirty)
                for k, fld in enumerate(self._fields):
                    _stamp(fld.field, i, j, 1 << k)
            elif self._dirty is not None:
                cells = None
                if with_vectors:  # the occupied cells of all levels' contexts at once
                    reach = None
                    for k, fld in enumerate(self._fields):
                        e0, f0, e1, f1 = _refresh_boxes(self._dirty, 1 << k, fld.field.shape)[1]
                        reach = _union(reach, (e0 << k, f0 << k, e1 << k, f1 << k))
                    cells = _surface_cells(self.logodds, self.sums, reach)
                for k, fld in enumerate(self._fields):
                    fld.refresh(self.logodds, *self._dirty, 1 << k, self.sums, cells)
        self._dirty = self._seen = None
        return self._fields


def _free_cells(d: np.ndarray, n: np.ndarray, length: np.ndarray, sensors: np.ndarray, samples: np.ndarray,
                origin: np.ndarray, res: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Column and row of the free samples of rays d (sensor to hit, `length` long), n of them at k * step of the way
    along each ray, the rays of scans `samples` samples each seen from `sensors`: per axis
    floor((sensor + d * (k * step / length) - origin) / res), in place in one buffer; the samples lie inside the grid
    (ensure_contains), so truncation is the floor."""
    # k by repeating per ray values (cheaper than gathering by ray index), exact in float.
    frac = np.arange(n.sum(), dtype=float)
    frac -= np.repeat((np.cumsum(n) - n).astype(float), n)
    frac *= step
    frac /= np.repeat(np.maximum(length, 1e-9), n)
    ends = np.cumsum(samples)
    cells = []
    for a in (0, 1):
        v = np.repeat(d[:, a], n)
        v *= frac
        for s0, s1, sensor in zip(ends - samples, ends, sensors[:, a]):  # the sensor added per scan, not repeated
            v[s0:s1] += sensor
        v -= origin[a]
        v /= res
        cells.append(v.astype(np.int64))
    return cells[0], cells[1]


def _add_clamped(logodds: np.ndarray, at: np.ndarray, old: np.ndarray, value: float, clamp: float) -> np.ndarray:
    """Set the log-odds (the grid, flat) at the flat indices `at`, whose values are `old`, to old + value clamped to
    ±clamp; returns the indices whose occupancy (log-odds > 0) flipped."""
    new = old + value
    np.minimum(np.maximum(new, -clamp, out=new), clamp, out=new)  # np.clip, without its overhead
    logodds[at] = new
    return at[(old > 0.0) != (new > 0.0)]


def _not_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a's elements that are not in b (b not empty), by a search in b sorted (np.isin: 30 times slower here)."""
    b = np.sort(b)
    return a[b[np.minimum(np.searchsorted(b, a), len(b) - 1)] != a]


def _union(box: tuple[int, int, int, int] | None, other: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """The smallest box (r0, c0, r1, c1) holding both (box None: other)."""
    if box is None:
        return other
    return (min(box[0], other[0]), min(box[1], other[1]), max(box[2], other[2]), max(box[3], other[3]))


_REACH_SIGMAS = 3  # the field is cut to 0 beyond 3 sigma, so a change reaches only that far


def _small_pages(shape: tuple[int, int], dtype) -> np.ndarray:
    """Zeros of `shape` in anonymous memory without transparent huge pages (numpy madvises them): a buffer far wider
    than the map it holds would have the rows the map touches resident over its whole width (2 MB a fault)."""
    count = shape[0] * shape[1]
    mem = mmap.mmap(-1, max(count * np.dtype(dtype).itemsize, 1), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    if hasattr(mmap, "MADV_NOHUGEPAGE"):  # Linux only; elsewhere no huge pages to refuse
        mem.madvise(mmap.MADV_NOHUGEPAGE)
    return np.frombuffer(mem, dtype, count=count).reshape(shape)


def _flat(a: np.ndarray) -> tuple[np.ndarray, int]:
    """A 2-D array whose rows are contiguous (a view into a larger buffer, say) as a 1-D view of its memory from
    a[0, 0] to a[-1, -1], and its row stride in elements: a[i, j] is flat[i * stride + j]."""
    stride = a.strides[0] // a.itemsize
    n = (a.shape[0] - 1) * stride + a.shape[1] if a.size else 0
    return np.lib.stride_tricks.as_strided(a, shape=(n,), strides=(a.itemsize,)), stride


def _reach_box(box: tuple[int, int, int, int], factor: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """The cells of a level (cells `factor` fine cells wide, `shape` of them) that the field of occupied fine cells
    within box reaches: the box's blocks and _REACH_SIGMAS cells around them."""
    r = _REACH_SIGMAS
    return (max(box[0] // factor - r, 0), max(box[1] // factor - r, 0),
            min((box[2] - 1) // factor + 1 + r, shape[0]), min((box[3] - 1) // factor + 1 + r, shape[1]))


def _pool(occ: np.ndarray, factor: int) -> np.ndarray:
    """Max-pool a boolean raster by an integer factor (ragged edges padded free): the OR of its factor² strided
    sub-rasters (numpy's any over the two block axes of a reshape is ten times slower)."""
    rows, cols = occ.shape
    r2, c2 = -(-rows // factor) * factor, -(-cols // factor) * factor
    padded = np.zeros((r2, c2), bool)
    padded[:rows, :cols] = occ
    out = np.zeros((r2 // factor, c2 // factor), bool)
    for a in range(factor):
        for b in range(factor):
            out |= padded[a::factor, b::factor]
    return out


def _disk_offsets(radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell offsets (di, dj) within `radius` cells and exp(-d²/2) at their distance d, farthest first."""
    di, dj = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    di, dj = di.ravel(), dj.ravel()
    n = di ** 2 + dj ** 2
    order = np.argsort(-n, kind="stable")
    order = order[n[order] <= radius ** 2]
    # d as a distance transform gives it (the root of the integer squared distance), so the values are the same
    return di[order], dj[order], np.exp(-0.5 * np.sqrt(n[order].astype(float)) ** 2)


_DISK = _disk_offsets(_REACH_SIGMAS)


def _field_of(occ: np.ndarray, cell: float) -> np.ndarray:
    """exp(-d²/2σ²) with σ = one cell, d = distance to the nearest occupied cell; 0 beyond the reach.

    Occupied cells are few (walls are lines), so instead of a distance transform of the whole raster each occupied
    cell stamps the disk of its reach, farthest offsets first: where disks overlap the nearest cell's value is written
    last, which is the max, i.e. the value at the smallest distance (grayscale dilation by the disk's weights)."""
    rows, cols = occ.shape
    r = _REACH_SIGMAS
    width = cols + 2 * r
    padded = np.zeros((rows + 2 * r) * width)
    i, j = np.divmod(np.flatnonzero(occ), cols)  # np.nonzero(occ), a tenth of its cost on a 2-D raster
    base = (i + r) * width + (j + r)
    for di, dj, value in zip(*_DISK):
        padded[base + (di * width + dj)] = value
    return padded.reshape(rows + 2 * r, width)[r:r + rows, r:r + cols]


def _stamp(field: np.ndarray, i: np.ndarray, j: np.ndarray, factor: int) -> None:
    """_field_of into `field` (zeros, cells `factor` fine cells wide) from the occupied fine cells (i, j), without
    a raster of the occupancy: each cell holding one stamps its disk (cut at the field's edges), farthest offsets
    first, so the values are _field_of's of the max-pooled occupancy, to the bit."""
    rows, cols = field.shape
    at = np.sort((i // factor) * cols + j // factor)
    if len(at):
        at = at[np.r_[True, at[1:] != at[:-1]]]  # unique (np.unique: ten times slower here)
    oi, oj = np.divmod(at, cols)
    flat, stride = _flat(field)
    r = _REACH_SIGMAS
    edge = (oi < r) | (oj < r) | (oi >= rows - r) | (oj >= cols - r)
    inner = oi[~edge] * stride + oj[~edge]
    ei, ej = oi[edge], oj[edge]
    for di, dj, value in zip(*_DISK):
        flat[inner + (di * stride + dj)] = value
        ti, tj = ei + di, ej + dj
        ok = (ti >= 0) & (tj >= 0) & (ti < rows) & (tj < cols)
        flat[ti[ok] * stride + tj[ok]] = value


_SUMS = ("sum_x", "sum_y", "hits")  # OccupancyGrid.sums: the keys of their buffers (_roomy)


def _refresh_boxes(box: tuple[int, int, int, int], factor: int, shape: tuple[int, int]
                   ) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """Of a refresh of the fine-cell box (r0, c0, r1, c1) on a level of `shape` cells `factor` fine cells wide: the
    level's cells it recomputes (the box's and as far around as the field reaches) and those that reach them, each
    as (r0, c0, r1, c1) of the level."""
    reach = _REACH_SIGMAS + 1  # in own cells (sigma = one cell)
    rows, cols = shape
    a0, b0 = max(box[0] // factor - reach, 0), max(box[1] // factor - reach, 0)
    a1, b1 = min((box[2] - 1) // factor + 1 + reach, rows), min((box[3] - 1) // factor + 1 + reach, cols)
    return (a0, b0, a1, b1), (max(a0 - reach, 0), max(b0 - reach, 0), min(a1 + reach, rows), min(b1 + reach, cols))


def _occupied_in(logodds: np.ndarray, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the occupied cells within box (r0, c0, r1, c1; clipped to the grid), in row-major order."""
    r0, c0, r1, c1 = box
    occ = logodds[r0:r1, c0:c1] > 0.0
    i, j = np.divmod(np.flatnonzero(occ), occ.shape[1])
    return i + r0, j + c0


def _surface_cells(logodds: np.ndarray, sums: list[np.ndarray] | None, box: tuple[int, int, int, int],
                   cells: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, ...]:
    """The occupied fine cells (rows i, columns j) within box (r0, c0, r1, c1), in row-major order, and their
    surface points (_surface_points): i, j, ox, oy, n; taken from `cells`, the same of a box holding this one, where
    given."""
    if cells is None:
        i, j = _occupied_in(logodds, box)
        return i, j, *_surface_points(sums, i, j)
    r0, c0, r1, c1 = box
    i, j = cells[0], cells[1]
    inside = (i >= r0) & (j >= c0) & (i < r1) & (j < c1)
    return cells if inside.all() else tuple(a[inside] for a in cells)


def _surface_points(sums: list[np.ndarray] | None, i: np.ndarray, j: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of the cells (rows i, columns j): the mean offset (x, y) of their hits from the cell's lower-left corner, in
    cells, and the hits' count, from the grid's sums (a cell without hits, say from a loaded map: its centre, 1;
    without sums, every cell's centre)."""
    if sums is None:
        return np.full(len(i), 0.5), np.full(len(i), 0.5), np.ones(len(i))
    sx, sy, n = (_at(a, i, j).astype(float) for a in sums)
    none = n == 0.0
    n[none] = 1.0
    sx[none] = sy[none] = 0.5 * n[none]
    return sx / n, sy / n, n


def _at(a: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """a[i, j] of a 2-D array with contiguous rows, by flat index (a view into a grown grid's buffer included)."""
    flat, stride = _flat(a)
    return flat[i * stride + j]


_TENT = np.r_[np.exp(-0.5 * np.arange(4.0) ** 2), 0.0, 0.0]  # at whole cells; 0 from the reach on
_TENT_SLOPE = _TENT[1:] - _TENT[:-1]  # from k to k + 1


def _tent(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bilinear field's profile across a surface through its nodes: exp(-k²/2) at whole cells k of the distance
    d (in cells), linear in between, 0 from 4 cells on; and its slope dM/dd."""
    d = np.minimum(d, 4.5)
    k = d.astype(np.int64)
    slope = _TENT_SLOPE[k]
    return _TENT[k] + slope * (d - k), slope


def _stamp_surface(field: np.ndarray, vectors: np.ndarray, i: np.ndarray, j: np.ndarray, ox: np.ndarray,
                   oy: np.ndarray, n: np.ndarray, factor: int, box: tuple[int, int, int, int] | None = None) -> None:
    """_stamp with d the distance to the cells' surface points: the fine cells (i, j) whose hits lie at (ox, oy)
    from their lower-left corners (in fine cells; n of them) pool into the level's cells (`factor` fine cells wide)
    as the count-weighted mean; each of those writes M(d) (_tent) over its disk into `field` where no nearer point
    does, and into `vectors` the offset from the node (cell centre) to the point, x + iy in the level's cells
    (sampled by LikelihoodField._surface_value). Only the nodes within `box` (r0, c0, r1, c1 of the level; None:
    all) are written; there both arrays must be zeros.

    Where points tie, the vector of the last in row-major order wins. The field's maxima are taken first over all
    candidates, then each candidate that holds its node's maximum writes its vector, in order. The candidates are
    formed in chunks of _CHUNK_SAMPLES (a level stamped anew has millions, whose temporaries then stay in cache)."""
    if len(i) == 0:
        return
    rows, cols = field.shape
    at = (i // factor) * cols + j // factor
    if factor > 1 or (at[1:] < at[:-1]).any():  # occupied cells come in row-major order: at level 0 already sorted
        order = np.argsort(at, kind="stable")
        at, i, j, ox, oy, n = at[order], i[order], j[order], ox[order], oy[order], n[order]
    first = np.flatnonzero(np.r_[True, at[1:] != at[:-1]])
    wsum = np.add.reduceat(n, first) * factor
    # the pooled point from its level cell's centre, in level cells
    px = np.add.reduceat(n * (j % factor + ox), first) / wsum - 0.5
    py = np.add.reduceat(n * (i % factor + oy), first) / wsum - 0.5
    oi, oj = np.divmod(at[first], cols)
    flat, stride = _flat(field)
    vflat, vstride = _flat(vectors)
    step = max(1, _CHUNK_SAMPLES // len(_DISK[0]))
    chunks = [_disk_candidates(oi[a:a + step], oj[a:a + step], px[a:a + step], py[a:a + step],
                               box or (0, 0, rows, cols), stride) for a in range(0, len(oi), step)]
    for t, _, value in chunks:  # the maxima
        np.maximum.at(flat, t, value)
    for t, v, value in chunks:  # the vectors of the candidates that hold them
        nearest = (value == flat[t]) & (value > 0.0)
        t = t[nearest]
        if vstride != stride:
            t = (t // stride) * vstride + t % stride
        vflat[t] = v[nearest]


def _disk_candidates(oi: np.ndarray, oj: np.ndarray, px: np.ndarray, py: np.ndarray, box: tuple[int, int, int, int],
                     stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of points (px, py) from the centres of the level cells (oi, oj), over each one's disk (_DISK, point-major) and
    within box (r0, c0, r1, c1): the nodes' flat indices (rows `stride` apart), the offsets from the nodes to the
    point (x + iy, in cells) and M there (_tent)."""
    di, dj = _DISK[0], _DISK[1]
    r0, c0, r1, c1 = box
    r = _REACH_SIGMAS
    v = np.empty((len(oi), len(di)), complex)
    np.subtract(px[:, None], dj, out=v.real)
    np.subtract(py[:, None], di, out=v.imag)
    t = (oi * stride + oj)[:, None] + (di * stride + dj)
    edge = (oi < r0 + r) | (oj < c0 + r) | (oi >= r1 - r) | (oj >= c1 - r)  # only their disks can leave the box
    if edge.any():
        ti, tj = oi[edge, None] + di, oj[edge, None] + dj
        ok = np.ones(t.shape, bool)
        ok[edge] = (ti >= r0) & (tj >= c0) & (ti < r1) & (tj < c1)
        t, v = t[ok], v[ok]
    else:
        t, v = t.ravel(), v.ravel()
    return t, v, _tent(np.abs(v))[0]


def _surface_fill(hits: np.ndarray, counts: np.ndarray, res: float, max_gap: float = 0.25,
                  also: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Samples on the segment from each hit to the next of its scan (scans of `counts` hits laid end to end) where
    the two are closer than max_gap, or where `also` (per consecutive pair, _on_one_surface) says so, and how many
    fall in each scan.

    Consecutive returns that close together lie on one surface; filling the gap keeps a wall seen at a shallow angle
    continuous in the map instead of a row of dots the matcher would lock onto.
    """
    seg = hits[1:] - hits[:-1]
    gap = np.hypot(seg[:, 0], seg[:, 1])
    near = gap < max_gap
    use = (near if also is None else near | also) & (gap > res * 0.5)
    use[np.cumsum(counts)[:-1] - 1] = False  # nothing joins one scan's last hit to the next scan's first
    n = np.ceil(gap[use] / (res * 0.5)).astype(np.int64)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    fill = np.repeat(seg[use], n, axis=0)
    fill *= frac[:, None]
    fill += np.repeat(hits[:-1][use], n, axis=0)  # start + seg * frac
    scan = np.repeat(np.arange(len(counts)), counts)[:-1][use]
    return fill, np.bincount(scan, n, len(counts)).astype(np.int64)


def _on_one_surface(hits: np.ndarray, d: np.ndarray, length: np.ndarray, counts: np.ndarray, max_gap: float,
                    range_sigma: tuple[float, float]) -> np.ndarray:
    """Per consecutive pair (i, i+1) of a scan (scans of `counts` hits laid end to end; d the beams, of the given
    length): the two lie on one continuous surface, at most max_gap apart.

    That is: hits i-1 .. i+2 are four consecutive beams (each step at most 1.5 times the scan's median step, so no
    beam between them went elsewhere or returned nothing), and i-1 and i+2 lie on the line through i and i+1 within
    the range noise. A range error moves a hit along its beam, sigma(r) sin(g) off the surface (g between beam and
    surface); off the line through two such hits and extrapolated one gap, sqrt(6) times that; the bound is 3 of
    those. The gap is then the one beam step's r dtheta / sin(g) at that range and incidence. At an occluding edge
    (the far hit behind a near one) and at the ends of an opening the four are not on one line. No floor: seen
    almost along the beams (sin g of 0.01-0.04), any four hits of a range jump lie within a cm of such a line.
    """
    out = np.zeros(max(len(hits) - 1, 0), bool)
    if len(hits) < 4:
        return out
    step = np.abs(np.arctan2(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0], np.einsum("ij,ij->i", d[:-1], d[1:])))
    ends = np.cumsum(counts)
    one = np.zeros(len(step), bool)  # pair k = (k, k+1): one beam step of its scan
    for a, b in zip(ends - counts, ends):  # a scan's pairs are a .. b-2
        if b - a >= 2:
            one[a:b - 1] = step[a:b - 1] <= 1.5 * np.median(step[a:b - 1])
    k = np.arange(1, len(hits) - 2)
    k = k[one[k - 1] & one[k] & one[k + 1]]  # pairs across scans are not one (cleared above, never set)
    seg = hits[k + 1] - hits[k]
    gap = np.hypot(seg[:, 0], seg[:, 1])
    keep = (gap <= max_gap) & (gap > 0)
    k, seg, gap = k[keep], seg[keep], gap[keep]
    normal = np.column_stack([-seg[:, 1], seg[:, 0]]) / gap[:, None]
    off_prev = np.einsum("ij,ij->i", hits[k - 1] - hits[k], normal)
    off_next = np.einsum("ij,ij->i", hits[k + 2] - hits[k], normal)
    sin_g = np.abs(np.einsum("ij,ij->i", d[k], normal)) / np.maximum(length[k], 1e-12)
    r = np.max([length[k - 1], length[k], length[k + 1], length[k + 2]], axis=0)
    tol = 3.0 * math.sqrt(6.0) * (range_sigma[0] + range_sigma[1] * r) * sin_g
    out[k[(np.abs(off_prev) <= tol) & (np.abs(off_next) <= tol)]] = True
    return out


def incidence_sin(endpoints: np.ndarray, d: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Per hit, sin of the angle between the beam (d, of the given length) and the surface, whose direction is taken
    from the hit's neighbours in scan order; NaN across a depth jump (neighbours farther apart than 0.3 m), where
    the surface is not known."""
    return _incidence(endpoints, d, length, np.array([len(endpoints)]))


def _incidence(endpoints: np.ndarray, d: np.ndarray, length: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """incidence_sin of scans of `counts` hits laid end to end (all NaN in a scan of fewer than three)."""
    tangent = np.zeros_like(endpoints)  # zeros in scans too short to have a tangent
    tangent[1:-1] = endpoints[2:] - endpoints[:-2]
    last = np.cumsum(counts) - 1
    first = last - counts + 1
    ok = counts >= 3
    first, last = first[ok], last[ok]
    tangent[first] = endpoints[first + 1] - endpoints[first]
    tangent[last] = endpoints[last] - endpoints[last - 1]
    tl = np.hypot(tangent[:, 0], tangent[:, 1])
    sin_inc = np.abs(d[:, 0] * tangent[:, 1] - d[:, 1] * tangent[:, 0]) / np.maximum(tl * length, 1e-12)
    sin_inc = np.where(tl > 0.3, np.nan, sin_inc)
    if not ok.all():
        sin_inc[np.repeat(~ok, counts)] = np.nan
    return sin_inc


def _free_margin(sin_inc: np.ndarray, res: float, counts: np.ndarray) -> np.ndarray:
    """Per ray, how far before the hit free-space clearing stops: 1.5 res / sin(incidence), capped to 20 cells and at
    least one cell; where the incidence is not known (a depth jump) the hit counts as head-on; in a scan of fewer
    than three hits (`counts` per scan), one cell."""
    sin_inc = np.where(np.isnan(sin_inc), 1.0, sin_inc)
    margin = np.minimum(1.5 * res / np.maximum(sin_inc, 1e-3), 20 * res).clip(min=res)
    if (counts < 3).any():
        margin[np.repeat(counts < 3, counts)] = res
    return margin


class LikelihoodField:
    """Smooth map M(x, y) = exp(-d² / 2σ²), d = distance to the nearest occupied cell; bilinear with gradient.

    `known` (at the fine resolution, cell size cell / factor) marks observed cells. Points landing in never-observed
    cells carry no information: just past the end of a wall the map has not seen yet, the field's slope would pull
    the scan back toward the mapped end and make the estimate lag along corridors.
    """

    def __init__(self, field: np.ndarray, cell: float, origin, known: np.ndarray | None = None,
                 factor: int = 1, vectors: np.ndarray | None = None) -> None:
        # sample() reads it by flat index: its rows must be contiguous (a view into a grown grid's buffer is)
        self.field = field if field.strides[1] == field.itemsize else np.ascontiguousarray(field)
        self._flat_field = _flat(self.field)
        self.cell = cell
        self.origin = np.asarray(origin, float)
        self.known = known
        self._flat_known = None if known is None else _flat(known)
        self.known_cell = cell / factor
        # Optional: per node the offset to its nearest surface point, x + iy in cells (_stamp_surface); with them the
        # field is sampled from the interpolated offset (_surface_value), so a wall between nodes is found where it is.
        self.vectors = vectors
        self._flat_vectors = None if vectors is None else _flat(vectors)
        # zeros never stamped (a blank grid's new fields): the first refresh with vectors need not clear its nodes,
        # so the pages that no surface reaches stay unmapped (a rebuilt map's fields are mostly empty space)
        self.blank = False

    @classmethod
    def from_occupied(cls, occ: np.ndarray, cell: float, origin, factor: int = 1, known: np.ndarray | None = None):
        fine_factor = factor
        if factor > 1:
            occ = _pool(occ, factor)
        return cls(_field_of(occ, cell), cell, origin, known, fine_factor)

    def refresh(self, logodds: np.ndarray, r0: int, c0: int, r1: int, c1: int, factor: int,
                sums: list[np.ndarray] | None = None, cells: tuple[np.ndarray, ...] | None = None) -> None:
        """Recompute the field over the fine-cell box [r0:r1, c0:c1) and as far around it as the field reaches (with
        vectors, from the grid's surface sums; `cells`, _surface_cells of a box holding this refresh's context, if the
        caller has them: one pass over the occupied cells for all levels)."""
        (a0, b0, a1, b1), (e0, f0, e1, f1) = _refresh_boxes((r0, c0, r1, c1), factor, self.field.shape)
        if self.vectors is not None:  # stamped in place, its nodes cleared first
            cells = _surface_cells(logodds, sums, (e0 * factor, f0 * factor, e1 * factor, f1 * factor), cells)
            if not self.blank:
                self.field[a0:a1, b0:b1] = 0.0
                self.vectors[a0:a1, b0:b1] = 0.0
            self.blank = False
            _stamp_surface(self.field, self.vectors, *cells, factor, (a0, b0, a1, b1))
            return
        occ = logodds[e0 * factor:e1 * factor, f0 * factor:f1 * factor] > 0.0
        if factor > 1:
            occ = _pool(occ, factor)
        ctx = _field_of(occ, self.cell)
        self.field[a0:a1, b0:b1] = ctx[a0 - e0:a1 - e0, b0 - f0:b1 - f0]

    def observed(self, xy: np.ndarray) -> np.ndarray:
        """True where the point lies in an observed map cell (all True without a known mask)."""
        return self._observed(xy[:, 0] - self.origin[0], xy[:, 1] - self.origin[1])

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear value and gradient (d/dx, d/dy) at points (N, 2); 0 outside the map."""
        gx, gy = np.empty(len(xy)), np.empty(len(xy))
        return self._sample(xy[:, 0] - self.origin[0], xy[:, 1] - self.origin[1], gx, gy), gx, gy

    def sample_observed(self, x: np.ndarray, y: np.ndarray, gx: np.ndarray, gy: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """sample() and observed() of the points (x, y) at once (the matcher's inner loop): the value and the known
        mask, the gradient written into gx, gy (which may be views: the Jacobian's columns)."""
        dx, dy = x - self.origin[0], y - self.origin[1]
        return self._sample(dx, dy, gx, gy), self._observed(dx, dy)

    def _observed(self, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
        """observed() of points given by their offsets from the origin."""
        if self.known is None:
            return np.ones(len(dx), bool)
        j = np.floor(dx / self.known_cell).astype(np.int64)
        i = np.floor(dy / self.known_cell).astype(np.int64)
        rows, cols = self.known.shape
        ok = (j >= 0) & (i >= 0) & (j < cols) & (i < rows)
        known, stride = self._flat_known
        i *= stride
        i += j  # flat index
        if ok.all():
            return known[i]
        out = np.zeros(len(dx), bool)
        out[ok] = known[i[ok]]
        return out

    def _sample(self, dx: np.ndarray, dy: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """sample() of points given by their offsets from the origin: the value; the gradient into gx, gy."""
        u = dx / self.cell - 0.5
        v = dy / self.cell - 0.5
        j = np.floor(u).astype(np.int64)
        i = np.floor(v).astype(np.int64)
        fu, fv = u - j, v - i
        rows, cols = self.field.shape
        ok = (j >= 0) & (i >= 0) & (j < cols - 1) & (i < rows - 1)
        inside = bool(ok.all())
        f, stride = self._flat_field
        at = i * stride + j  # flat index of the lower-left neighbour
        if not inside:
            at[~ok] = 0
        if self.vectors is not None:
            vi = i * self._flat_vectors[1] + j
            if not inside:
                vi[~ok] = 0
        m00, m01 = f[at], f[at + 1]
        at += stride
        m10, m11 = f[at], f[at + 1]
        gu, gv = 1 - fu, 1 - fv
        val = gv * (gu * m00 + fu * m01) + fv * (gu * m10 + fu * m11)
        np.divide(gv * (m01 - m00) + fv * (m11 - m10), self.cell, out=gx)
        np.divide(gu * (m10 - m00) + fu * (m11 - m01), self.cell, out=gy)
        if self.vectors is not None:
            val = self._surface_value(vi, fu, fv, gu, gv, (m00 > 0) & (m01 > 0) & (m10 > 0) & (m11 > 0), val, gx, gy)
        if inside:
            return val
        gx[~ok] = 0.0
        gy[~ok] = 0.0
        return np.where(ok, val, 0.0)

    def _surface_value(self, at: np.ndarray, fu: np.ndarray, fv: np.ndarray, gu: np.ndarray, gv: np.ndarray,
                       near: np.ndarray, val: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Where all four nodes around a point have a surface in reach (`near`): exp(-|v|²/2) of the bilinear v of
        their offsets to it, and its gradient (into gx, gy); elsewhere (the field's fringe, under 0.14) val and the
        gradient as they are. Interpolating the offset, not the value, is exact for a straight surface: the
        offsets' bilinear blend is that from the point to its foot on the line, so M peaks on the surface itself,
        not on the node nearest it (where the bilinear value would). M(d) is the tent through exp(-k²/2) at whole
        cells k (_tent): across a surface through nodes, the bilinear field's own profile, so the scan information
        (the slopes) is what it was; exp(-d²/2) itself is flat at its peak, where the information would vanish."""
        flat, stride = self._flat_vectors
        v00, v01, v10, v11 = flat[at], flat[at + 1], flat[at + stride], flat[at + stride + 1]
        a = gv * (gu * v00 + fu * v01) + fv * (gu * v10 + fu * v11)
        d = np.abs(a)
        m, slope = _tent(d)
        slope /= np.maximum(d, 1e-9) * self.cell  # dM/dd, and d(d)/du = Re(conj(a) da/du) / d
        a = a.conj()
        np.copyto(gx, slope * (a * (gv * (v01 - v00) + fv * (v11 - v10))).real, where=near)
        np.copyto(gy, slope * (a * (gu * (v10 - v00) + fu * (v11 - v01))).real, where=near)
        return np.where(near, m, val)
