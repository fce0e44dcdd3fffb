"""Cell-linked-list neighbour search, O(N), shared by every particle method.

The list holds, for each particle, every other particle closer than
``cutoff + skin`` (a Verlet skin): it stays a superset of the true
neighbourhood until some particle has moved ``skin / 2``, so one build serves
several stages and steps. Kernels always test the real distance, so results are
the same as with an exact list. Periodic axes use the minimum image.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def min_image(d, period):
    """Minimum-image displacement along one axis (period 0: not periodic)."""
    if period > 0.0:
        d -= period * np.floor(d / period + 0.5)
    return d


@nb.njit(cache=True, parallel=True)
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
    n = cid.shape[0]
    start = np.zeros(ncells + 1, np.int64)
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(ncells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = cid[i]
        order[fill[c]] = i
        fill[c] += 1
    return order, start


@nb.njit(cache=True, parallel=True)
def _search(pos, cid, order, start, ncell, periodic, period, r2max, count_only, ptr, idx, active, reach):
    n, dim = pos.shape
    stride = np.ones(dim, np.int64)
    for a in range(dim - 2, -1, -1):
        stride[a] = stride[a + 1] * ncell[a + 1]
    width = 2 * reach + 1
    nstencil = width ** dim
    for i in nb.prange(n):
        if not active[i]:
            if count_only:
                ptr[i + 1] = 0
            continue
        # cell coordinates of i
        c = cid[i]
        ci = np.empty(dim, np.int64)
        for a in range(dim - 1, -1, -1):
            ci[a] = c % ncell[a]
            c //= ncell[a]
        cnt = 0
        w = ptr[i] if not count_only else 0
        for s in range(nstencil):
            t = s
            cc = 0
            ok = True
            for a in range(dim - 1, -1, -1):
                off = t % width - reach
                t //= width
                k = ci[a] + off
                if periodic[a]:
                    k %= ncell[a]
                elif k < 0 or k >= ncell[a]:
                    ok = False
                    break
                cc += k * stride[a]
            if not ok:
                continue
            for q in range(start[cc], start[cc + 1]):
                j = order[q]
                if j == i:
                    continue
                r2 = 0.0
                for a in range(dim):
                    d = min_image(pos[j, a] - pos[i, a], period[a])
                    r2 += d * d
                if r2 < r2max:
                    if count_only:
                        cnt += 1
                    else:
                        idx[w] = j
                        w += 1
        if count_only:
            ptr[i + 1] = cnt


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
    """

    def __init__(self, lo, hi, cutoff: float, skin: float = 0.0, period=None):
        self.lo = np.asarray(lo, np.float64)
        self.hi = np.asarray(hi, np.float64)
        dim = self.lo.shape[0]
        self.period = np.zeros(dim) if period is None else np.asarray(period, np.float64)
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.reach = 2
        rc = (self.cutoff + self.skin) / self.reach
        span = self.hi - self.lo
        self.ncell = np.maximum((span // rc).astype(np.int64), 1)
        self.periodic = (self.period > 0) & (self.ncell >= 2 * self.reach + 1)
        if np.any((self.period > 0) & ~self.periodic):
            raise ValueError("periodic axis shorter than 2.5 cut-off radii")
        self.inv_cell = self.ncell / span
        self.ptr = np.zeros(1, np.int64)
        self.idx = np.zeros(0, np.int64)
        self._ref = None
        self.builds = 0

    def build(self, pos: np.ndarray, active: np.ndarray | None = None) -> None:
        n = pos.shape[0]
        if active is not None:
            self.active = active
        elif getattr(self, "active", None) is None or self.active.shape[0] != n:
            self.active = np.ones(n, np.bool_)
        cid = _cell_index(pos, self.lo, self.inv_cell, self.ncell, self.periodic)
        order, start = _bin(cid, int(np.prod(self.ncell)))
        r2 = (self.cutoff + self.skin) ** 2
        ptr = np.zeros(n + 1, np.int64)
        _search(pos, cid, order, start, self.ncell, self.periodic, self.period, r2, True, ptr, self.idx,
                self.active, self.reach)
        np.cumsum(ptr, out=ptr)
        idx = np.empty(ptr[-1], np.int64)
        _search(pos, cid, order, start, self.ncell, self.periodic, self.period, r2, False, ptr, idx,
                self.active, self.reach)
        self.ptr, self.idx = ptr, idx
        self._ref = pos.copy()
        self.builds += 1

    def update(self, pos: np.ndarray) -> bool:
        """Rebuild if some particle moved more than skin/2 since the last build; True if rebuilt."""
        if self._ref is None or self._ref.shape != pos.shape or _max_disp2(pos, self._ref, self.period) > (0.5 * self.skin) ** 2:
            self.build(pos)
            return True
        return False


@nb.njit(cache=True, parallel=True)
def _max_disp2(pos, ref, period):
    n, dim = pos.shape
    m = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        for a in range(dim):
            d = min_image(pos[i, a] - ref[i, a], period[a])
            s += d * d
        m[i] = s
    return m.max() if n else 0.0
