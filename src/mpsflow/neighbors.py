"""Cell-linked-list neighbour search, O(N), shared by every particle method.

The list holds, for each particle, every other particle closer than
``cutoff + skin`` (a Verlet skin): it stays a superset of the true
neighbourhood until some pair's separation has changed by ``skin`` (bounded from the
particles' displacements, ``displacement_spread2``), so one build serves
several stages and steps. Kernels always test the real distance, so results are
the same as with an exact list. Periodic axes use the minimum image.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .jit import ONE, PARALLEL, chunk_count, chunk_range, unsigned


@nb.njit(cache=True, inline="always")
def min_image(d, period):
    """Minimum-image displacement along one axis (period 0: not periodic)."""
    if period > 0.0:
        d -= period * np.floor(d / period + 0.5)
    return d


@nb.njit(cache=True, inline="always")
def offset_and_distance2(pos, i, j, period):
    """(dx, dy, dz, |r_ij|^2) with r_ij = r_j - r_i (minimum image; dz = 0 in 2D), summed over the
    axes in order; written out (a loop over the axes kept the kernels that use it 10-30% slower,
    and a loop kept as the other dimensions' fallback cost about 1 s of compile in each kernel
    that inlines it)."""
    dx = min_image(pos[j, 0] - pos[i, 0], period[0])
    dy = min_image(pos[j, 1] - pos[i, 1], period[1])
    if pos.shape[1] == 2:
        return dx, dy, 0.0, dx * dx + dy * dy
    dz = min_image(pos[j, 2] - pos[i, 2], period[2])
    return dx, dy, dz, dx * dx + dy * dy + dz * dz


@nb.njit(cache=True, inline="always")
def distance2(pos, i, j, period):
    """|r_j - r_i|^2 (minimum image) in 2D or 3D: ``offset_and_distance2``'s last value."""
    return offset_and_distance2(pos, i, j, period)[3]


@nb.njit(cache=True, parallel=PARALLEL)
def _cell_index(pos, lo, inv_cell, ncell, periodic):
    n, dim = pos.shape
    cid = np.empty(n, np.int64)
    for i in nb.prange(n):
        c = 0
        for a in range(dim):
            k = int(np.floor((pos[i, a] - lo[a]) * inv_cell[a]))
            if periodic[a]:
                k %= ncell[a]
            elif k < 0:
                k = 0
            elif k >= ncell[a]:
                k = ncell[a] - 1
            c = c * ncell[a] + k
        cid[i] = c
    return cid


@nb.njit(cache=True)
def _bin(cid, ncells):
    """Counting sort of particles by cell: (order, cell_start)."""
    start = np.empty(ncells + 1, np.int64)
    order = np.empty(cid.shape[0], np.int64)
    _bin_into(cid, start, order)
    return order, start


def bin_by_cell(cid, ncells):
    """``_bin`` with its arrays made by numpy (huge pages: the cell starts are 44 MB at 1.3 M
    particles in 2D, a fresh mmap of 4 KB pages at every build as numba arrays)."""
    start = np.empty(ncells + 1, np.int64)
    order = np.empty(cid.shape[0], np.int64)
    _bin_into(cid, start, order)
    return order, start


@nb.njit(cache=True)
def _bin_into(cid, start, order):
    """The counting sort of ``_bin`` into ``start`` (ncells + 1) and ``order`` (n): each cell's
    particles in index order; ``start`` serves as the fill pointer, then is shifted back."""
    n = cid.shape[0]
    ncells = start.shape[0] - 1
    start[:] = 0
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(ncells):
        start[c + 1] += start[c]
    for i in range(n):  # start[c] runs to cell c's end, i.e. start[c + 1] before
        c = cid[i]
        order[start[c]] = i
        start[c] += 1
    for c in range(ncells, 0, -1):
        start[c] = start[c - 1]
    start[0] = 0


def cell_order(pos, lo, hi, width, periodic):
    """The particles ordered by the cells of a grid ``width`` wide over the box lo..hi (the last
    axis fastest, ``periodic`` axes wrapped; a stable sort, so a cell's particles keep their order).
    With ``width`` = l0 a lattice comes back in lattice order. Particles numbered so have their
    neighbours close in memory, which the kernels' gathers need: a dam break's fluid, numbered as
    it was generated, mixes as it splashes (2D 20 k after 1 s: the median index gap between
    neighbours 611 against 100 in cell order; a shuffled fluid made the 3D 100 k step 1.9x slower)."""
    span = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    ncell = np.maximum((span // width).astype(np.int64), 1)
    cid = _cell_index(pos, np.asarray(lo, np.float64), ncell / span, ncell, np.asarray(periodic, np.bool_))
    return np.argsort(cid, kind="stable")


def _pack_rows(rows, slot, cnt, short):
    """CSR list (ptr, idx, send) of the fixed-capacity rows ``rows[slot[i], :cnt[i]]``, int32 indices (a
    particle the search gave no row, slot[i] < 0, has cnt 0). With ``short`` each row holds first the
    entries marked -1 - j by the search (the short list), then the others, each part in the
    search's order, and ``send[i]`` ends row i's short part; without it ``send`` is ptr[1:].
    The list is made by numpy (huge pages: as a numba array it was a fresh mmap of 4 KB pages at
    every build, 37 k page faults at 1.3 M particles) and filled by ``_fill_packed``."""
    n = cnt.shape[0]
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(cnt, out=ptr[1:])
    idx = np.empty(int(ptr[n]), np.int32)
    send = np.empty(n, np.int64) if short else ptr[1:]
    _fill_packed(rows, slot, ptr, idx, short, send)
    return ptr, idx, send


@nb.njit(cache=True, parallel=PARALLEL)
def _fill_packed(rows, slot, ptr, idx, short, send):
    """idx[ptr[i]:ptr[i+1]] = particle i's row of ``rows`` (rows[slot[i]]; an empty row where
    slot[i] < 0); with ``short`` the short part first and ``send[i]`` its end (see ``_pack_rows``;
    ``send`` is not touched without it)."""
    n = ptr.shape[0] - 1
    nc = chunk_count(n)  # spread blocks: the particles without a row (dummies) are numbered last
    if not short:
        for c in nb.prange(nc):
            first, last = chunk_range(c, n, nc)
            for i in range(np.uint64(first), np.uint64(last)):
                p0 = ptr[i]
                r = max(slot[i], 0)
                for q in range(ptr[i + ONE] - p0):
                    idx[p0 + q] = rows[r, q]
        return
    for c in nb.prange(nc):
        first, last = chunk_range(c, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            p0 = ptr[i]
            m = ptr[i + ONE] - p0
            r = max(slot[i], 0)
            s = 0
            for q in range(m):
                s += rows[r, q] < 0
            a = p0
            b = p0 + s
            for q in range(m):
                j = rows[r, q]
                if j < 0:
                    idx[a] = -1 - j
                    a += 1
                else:
                    idx[b] = j
                    b += 1
            send[i] = p0 + s


class NeighborList:
    """CSR neighbour list: neighbours of i are ``idx[ptr[i]:ptr[i+1]]`` (sorted by cell).

    Parameters: domain box ``lo``, ``hi`` (particles outside are clamped into the
    edge cells, which keeps the search exact), ``cutoff`` (largest kernel radius),
    ``skin``; ``period[a] > 0`` makes axis a periodic with that length (``lo[a]``
    is then the start of the period).
    Cells are (cutoff + skin)/2 wide and the stencil 5^dim cells, which tests ~40%
    fewer candidates than 3^dim cells of the full width. With at least 5 cells per
    periodic axis the stencil cells are distinct. ``build(pos, active)`` makes lists
    only for the ``active`` particles (others still appear as neighbours).
    ``full`` = (ptr, end, idx) with ``end = ptr[1:]``: the kernels' form (neighbours of i are
    ``idx[ptr[i]:end[i]]``). With ``short_cutoff`` (< cutoff) each row lists first the
    neighbours closer than ``short_cutoff + skin`` and ``short`` = (ptr, send, idx) is that
    prefix: kernels of a shorter radius (MPS: number density and gradient at 2.1 l0 against the
    Laplacian's 3.1 l0) scan it and test 55% of the candidates, and it costs 8 bytes a particle
    instead of a second list (75 bytes a particle in 2D). Otherwise ``short`` is ``full``.
    """

    def __init__(self, lo, hi, cutoff: float, skin: float = 0.0, period=None, short_cutoff: float | None = None):
        self.lo = np.asarray(lo, np.float64)
        self.hi = np.asarray(hi, np.float64)
        dim = self.lo.shape[0]
        self.period = np.zeros(dim) if period is None else np.asarray(period, np.float64)
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.short_cutoff = None if short_cutoff is None or short_cutoff >= cutoff else float(short_cutoff)
        self.reach = 2
        rc = (self.cutoff + self.skin) / self.reach
        span = self.hi - self.lo
        self.ncell = np.maximum((span // rc).astype(np.int64), 1)
        self.periodic = (self.period > 0) & (self.ncell >= 2 * self.reach + 1)
        if np.any((self.period > 0) & ~self.periodic):
            raise ValueError("periodic axis shorter than 2.5 cut-off radii")
        self.inv_cell = self.ncell / span
        self.ptr = np.zeros(1, np.int64)
        self.idx = np.zeros(0, np.int32)
        self.send = self.ptr[1:]
        self._ref = None
        self.builds = 0
        self._full = np.zeros(0, np.bool_)
        self._cnt = np.zeros(0, np.int32)
        self._cap = 32  # the search buffer's row capacity, grown to the longest row seen

    def build(self, pos: np.ndarray, active: np.ndarray | None = None) -> None:
        n = pos.shape[0]
        if active is not None:
            self.active = np.ascontiguousarray(active, np.bool_)
        elif getattr(self, "active", None) is None or self.active.shape[0] != n:
            self.active = np.ones(n, np.bool_)
        # the search of FixedNeighborList (cell-sorted positions, one contiguous run of cells
        # per stencil row) into fixed-capacity rows, then packed into CSR; every particle is
        # "full" (lists every neighbour), inactive ones get no row (not scanned)
        cid = _cell_index(pos, self.lo, self.inv_cell, self.ncell, self.periodic)
        order, start = bin_by_cell(2 * cid, 2 * int(np.prod(self.ncell)))
        r2 = (self.cutoff + self.skin) ** 2
        if self._full.shape[0] != n:
            self._full = np.ones(n, np.bool_)
            self._cnt = np.empty(n, np.int32)
        r2s = -1.0 if self.short_cutoff is None else (self.short_cutoff + self.skin) ** 2
        # memory: the old lists are let go before the search's buffer is made, and the buffer lives
        # only for the build (kept between builds it held 200 (2D) to 1 100 (3D) bytes a particle
        # through the pressure solve, the step's peak; docs/performance.md, sixth session)
        self.ptr = np.zeros(1, np.int64)
        self.idx = np.zeros(0, np.int32)
        self.send = self.ptr[1:]
        # the search's rows only for the active particles (MPS's dummies are a third of the 3D case's):
        # particle i's row is rows[slot[i]]; at 3D 100 k the build is the step's peak. The slots (4 bytes
        # a particle) live only for the build
        slot = np.cumsum(self.active, dtype=np.int32)
        listed = int(slot[-1]) if n else 0
        slot -= 1
        slot[~self.active] = -1
        rows = np.empty((listed, self._cap), np.int32)
        ps = np.take(pos, order, axis=0)  # = pos[order]: numpy's fancy indexing of rows is ~10x slower
        while True:
            _fill_rows(pos, ps, cid, unsigned(order), unsigned(start), self.ncell, self.periodic, self.period, r2,
                       self._full, slot, rows, self._cnt, self.reach, r2s)
            most = int(self._cnt.max()) if n else 0
            if most <= self._cap:
                break
            self._cap = most + most // 8 + 4  # grow and fill again
            rows = None  # the old buffer let go before the larger one is made
            rows = np.empty((listed, self._cap), np.int32)
        self.ptr, self.idx, self.send = _pack_rows(rows, slot, self._cnt, r2s >= 0.0)
        if self._ref is not None and self._ref.shape == pos.shape:
            np.copyto(self._ref, pos)
        else:
            self._ref = pos.copy()
        self.builds += 1

    def cell_order(self, pos, width):
        """``cell_order`` over this list's box and periodic axes."""
        return cell_order(pos, self.lo, self.hi, width, self.period > 0)

    @property
    def full(self):
        """(ptr, end, idx): every neighbour within cutoff + skin, as unsigned views (uint64, uint32):
        the kernels then skip numba's negative-index test on every neighbour access."""
        return unsigned(self.ptr), unsigned(self.ptr[1:]), unsigned(self.idx)

    @property
    def short(self):
        """(ptr, send, idx): the neighbours within short_cutoff + skin (``full`` without one), unsigned
        as ``full``."""
        return unsigned(self.ptr), unsigned(self.send), unsigned(self.idx)

    def update(self, pos: np.ndarray) -> bool:
        """Rebuild unless every pair's separation has changed by less than the skin since the last
        build (``displacement_spread2``); True if rebuilt."""
        if self._ref is None or self._ref.shape != pos.shape or \
                displacement_spread2(pos, self._ref, self.period) > (0.5 * self.skin) ** 2:
            self.build(pos)
            return True
        return False


@nb.njit(cache=True)
def displacement_spread2(pos, ref, period):
    """R^2, R a radius such that every particle's displacement d_i since the last build lies
    within R of one common vector c: R = min(max_i |d_i|, half the diagonal of the displacements'
    bounding box) (c = 0, or c the box's centre). Then every pair's separation has changed by
    |d_j - d_i| <= 2 R, so while R <= skin/2 a pair not listed (farther than cutoff + skin apart
    at the build) is still farther than the cutoff and the list holds every neighbour. With c = 0
    this is the usual rule (no particle moved skin/2); a common drift costs nothing (2D dam
    break at Courant 0.2: each step moves the fastest particle 0.2 l0 = skin/2, but the
    displacements lie within about 0.1 l0 of one vector: a build every second step instead of 0.9
    a step in the first 0.27 s, docs/performance.md, 24th session). One serial O(N) pass (a
    parallel form cost 2 s of compile)."""
    n, dim = pos.shape
    if n == 0:
        return 0.0
    anyper = period.max() > 0.0  # the minimum image only where an axis is periodic
    lo0 = hi0 = lo1 = hi1 = lo2 = hi2 = 0.0  # the box holds d_0 (every d_i, after the loop)
    m0 = 0.0
    for i in range(n):
        d0 = pos[i, 0] - ref[i, 0]
        d1 = pos[i, 1] - ref[i, 1]
        d2 = pos[i, 2] - ref[i, 2] if dim == 3 else 0.0
        if anyper:
            d0 = min_image(d0, period[0])
            d1 = min_image(d1, period[1])
            if dim == 3:
                d2 = min_image(d2, period[2])
        if i == 0:
            lo0 = hi0 = d0
            lo1 = hi1 = d1
            lo2 = hi2 = d2
        lo0 = min(lo0, d0)
        hi0 = max(hi0, d0)
        lo1 = min(lo1, d1)
        hi1 = max(hi1, d1)
        lo2 = min(lo2, d2)
        hi2 = max(hi2, d2)
        m0 = max(m0, d0 * d0 + d1 * d1 + d2 * d2)
    diag2 = (hi0 - lo0) ** 2 + (hi1 - lo1) ** 2 + (hi2 - lo2) ** 2
    return min(m0, 0.25 * diag2)


# ----------------------------------------------------------------------------- fixed-row lists
@nb.njit(cache=True)
def _scan_run(ps, order, i, row, x0, x1, x2, q0, q1, dim, anyper, period, r2max, r2short, nbr, cap, w):
    """Append to particle i's row (nbr[row]) the candidates ps[q0:q1] (cell-sorted positions) within
    r2max of (x0, x1, x2) = pos[i] (unused axes 0); returns the new count. The candidate's index is read
    only for the ones inside the radius; those within r2short are stored as -1 - j (marked for
    the short list)."""
    for q in range(q0, q1):
        d = ps[q, 0] - x0
        if anyper:
            d = min_image(d, period[0])
        r2 = d * d
        if dim > 1:
            d = ps[q, 1] - x1
            if anyper:
                d = min_image(d, period[1])
            r2 += d * d
        if dim > 2:
            d = ps[q, 2] - x2
            if anyper:
                d = min_image(d, period[2])
            r2 += d * d
        if r2 < r2max:
            j = np.int64(order[q])  # signed for the short mark -1 - j (``order`` is an unsigned view)
            if j != i:
                if w < cap:
                    nbr[row, w] = -1 - j if r2 < r2short else j
                w += 1
    return w


@nb.njit(cache=True, parallel=PARALLEL)
def _fill_rows(pos, ps, cid, order, start, ncell, periodic, period, r2max, full, slot, nbr, cnt, reach, r2short):
    """Fixed-capacity neighbour rows: nbr[slot[i], :cnt[i]] (cnt may exceed the capacity: then the
    caller grows it and fills again). A particle with slot[i] < 0 gets no row (cnt 0) and costs no
    scan (MPS: the dummy particles, a third of the 3D dam break's; they still appear as neighbours).
    Particles are visited in cell order; ``order``/``start``
    sort them by (cell, not full): cell c holds order[start[2c]:start[2c+2]], its ``full``
    particles first, up to start[2c+1]. Neighbours within r2short are stored as -1 - j (none
    with r2short = -1: every entry is a plain index; no default, so that every caller compiles the same
    specialisation). A row i with ``full[i]`` lists every particle within
    r2max, scanning each stencil row as one contiguous run of the cell-sorted positions; one
    without lists only the ``full`` ones and scans only the full part of each cell (a wall
    particle far from the fluid tests no candidate at all). ``ps`` = pos[order], the positions in
    cell order (numpy's ``take``: a parallel copy loop here cost 1.3 s of compile)."""
    n, dim = pos.shape
    cap = nbr.shape[1]
    # axes padded to 3: (a0, a1, last); cell id = (c0 n1 + c1) n_last + c_last
    n0 = ncell[0] if dim == 3 else 1
    n1 = ncell[dim - 2] if dim >= 2 else 1
    nl = ncell[dim - 1]
    p0 = periodic[0] if dim == 3 else False
    p1 = periodic[dim - 2] if dim >= 2 else False
    pl = periodic[dim - 1]
    r0 = reach if dim == 3 else 0
    r1 = reach if dim >= 2 else 0
    # neither a literal False reassigned nor a literal 0 count: each compiled _scan_run once more
    anyper = period.max() > 0.0
    nc = chunk_count(n)
    # blocks of the cell order spread over it: along the slowest axis the dense fluid column and the
    # empty tank's walls and dummies lie in different halves (3D 100 k: 1.6 of 2 cores busy without)
    for b in nb.prange(nc):
        first, last = chunk_range(b, n, nc)
        for k in range(np.uint64(first), np.uint64(last)):
            i = np.int64(order[k])
            if slot[i] < 0:
                cnt[i] = 0
                continue
            row = np.uint64(slot[i])
            c = cid[i]
            cl = c % nl
            c //= nl
            c1 = c % n1
            c0 = c // n1
            fi = full[i]
            x0 = pos[i, 0]
            x1 = pos[i, 1] if dim > 1 else 0.0
            x2 = pos[i, 2] if dim > 2 else 0.0
            w = np.int64(0)
            for o0 in range(-r0, r0 + 1):
                k0 = c0 + o0
                if p0:
                    k0 %= n0
                elif k0 < 0 or k0 >= n0:
                    continue
                for o1 in range(-r1, r1 + 1):
                    k1 = c1 + o1
                    if p1:
                        k1 %= n1
                    elif k1 < 0 or k1 >= n1:
                        continue
                    base = (k0 * n1 + k1) * nl
                    lo = cl - reach
                    hi = cl + reach
                    # the last axis: one contiguous run of cells, two where a periodic axis wraps
                    a0 = max(lo, 0)
                    a1 = min(hi, nl - 1)
                    b0 = 1
                    b1 = 0
                    if pl:
                        if lo < 0:
                            b0 = lo + nl
                            b1 = nl - 1
                        elif hi >= nl:
                            b0 = 0
                            b1 = hi - nl
                    if fi:
                        w = _scan_run(ps, order, i, row, x0, x1, x2, start[2 * (base + a0)],
                                      start[2 * (base + a1 + 1)], dim, anyper, period, r2max, r2short, nbr, cap, w)
                        if b1 >= b0:
                            w = _scan_run(ps, order, i, row, x0, x1, x2, start[2 * (base + b0)],
                                          start[2 * (base + b1 + 1)], dim, anyper, period, r2max, r2short, nbr, cap, w)
                    else:
                        for cc in range(a0, a1 + 1):
                            q = 2 * (base + cc)
                            if start[q + 1] > start[q]:
                                w = _scan_run(ps, order, i, row, x0, x1, x2, start[q], start[q + 1], dim, anyper,
                                              period, r2max, r2short, nbr, cap, w)
                        for cc in range(b0, b1 + 1):
                            q = 2 * (base + cc)
                            if start[q + 1] > start[q]:
                                w = _scan_run(ps, order, i, row, x0, x1, x2, start[q], start[q + 1], dim, anyper,
                                              period, r2max, r2short, nbr, cap, w)
            cnt[i] = w


class FixedNeighborList:
    """Neighbour list in fixed-capacity rows: the neighbours of i are ``nbr[i, :cnt[i]]``.

    The same cells, stencil, Verlet skin and rebuild rule (``displacement_spread2``) as
    :class:`NeighborList`, but one search pass instead of a
    count and a fill pass (the rows have a fixed capacity, grown when a row overflows), int32
    indices, candidates scanned from cell-sorted positions (one contiguous run of cells per
    stencil row) and rows filtered by kind: a particle with ``full[i]`` gets every neighbour,
    the others only the ``full`` ones (WCSPH: the fluid sees fluid and walls, a wall particle
    only the fluid it extrapolates from).
    """

    def __init__(self, lo, hi, cutoff: float, skin: float = 0.0, period=None, capacity: int = 32):
        inner = NeighborList(lo, hi, cutoff, skin, period)  # the cell geometry
        self.lo, self.hi, self.period = inner.lo, inner.hi, inner.period
        self.cutoff, self.skin, self.reach = inner.cutoff, inner.skin, inner.reach
        self.ncell, self.periodic, self.inv_cell = inner.ncell, inner.periodic, inner.inv_cell
        self.nbr = np.zeros((0, max(int(capacity), 1)), np.int32)
        self.cnt = np.zeros(0, np.int32)
        self.full = np.zeros(0, np.bool_)
        self._slot = np.zeros(0, np.int32)
        self._ref = None
        self.builds = 0

    def build(self, pos: np.ndarray, full: np.ndarray | None = None) -> None:
        n = pos.shape[0]
        if full is not None:
            self.full = np.ascontiguousarray(full, np.bool_)
        elif self.full.shape[0] != n:
            self.full = np.ones(n, np.bool_)
        if self._slot.shape[0] != n:
            self._slot = np.arange(n, dtype=np.int32)  # every particle gets its row, nbr[i]
        cid = _cell_index(pos, self.lo, self.inv_cell, self.ncell, self.periodic)
        # sorted by (cell, not full): a stable sort, so with the fluid numbered first (geometry does)
        # the order is the plain cell order and the rows are the same as before this split
        order, start = bin_by_cell(2 * cid + (~self.full), 2 * int(np.prod(self.ncell)))
        r2 = (self.cutoff + self.skin) ** 2
        cap = self.nbr.shape[1]
        if self.nbr.shape[0] != n:
            self.nbr = np.empty((n, cap), np.int32)
            self.cnt = np.empty(n, np.int32)
        ps = np.take(pos, order, axis=0)  # = pos[order]: numpy's fancy indexing of rows is ~10x slower
        while True:
            _fill_rows(pos, ps, cid, unsigned(order), unsigned(start), self.ncell, self.periodic, self.period, r2,
                       self.full, self._slot, self.nbr, self.cnt, self.reach, -1.0)
            most = int(self.cnt.max()) if n else 0
            if most <= self.nbr.shape[1]:
                break
            self.nbr = np.empty((n, most + most // 4 + 4), np.int32)  # grow and fill again
        self._ref = pos.copy()
        self.builds += 1

    cell_order = NeighborList.cell_order  # the same cells
    update = NeighborList.update  # the same rebuild rule
