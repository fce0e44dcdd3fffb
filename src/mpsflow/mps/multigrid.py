"""Aggregation multigrid preconditioner for the pressure Poisson equation (seed eq 41).

The matrix of eq 41 (times -tau^2), A = tau^2 (2d/(lambda n0)) [sum_j w_ij (P_i - P_j)] + alpha rho0 P_i,
changes every step, so the hierarchy is rebuilt on every solve; every part of the set-up is one
O(N) compiled pass:

* aggregation by cells: the unknowns (which carry positions) are grouped by a grid of square
  cells ``cell`` l0 wide (level 1), then cells of 2^dim cells (level 2, ...), so no graph
  algorithm is needed; without positions a greedy graph aggregation is used instead;
* piecewise-constant prolongation P (P_iI = 1 where unknown i lies in aggregate I), Galerkin
  coarse matrices A_c = P^T A P, i.e. (A_c)_IJ = sum_{i in I, j in J} A_ij;
* down to at most ``coarse_size`` unknowns, solved by a dense Cholesky factor.

The preconditioner is one symmetric cycle per CG iteration (forward Gauss-Seidel before,
backward after, the coarse correction scaled by 1.9 on the finest level and 1.4 below, the
over-correction that plain aggregation needs): a V-cycle on the finest level and a W-cycle
(``gamma`` = 2 coarse corrections) below it, which keeps the iteration count flat in N (11-14
from 5 k to 1.3 M unknowns) for 10-25% more than the V-cycle's cost. It is symmetric and
positive definite, so CG stays valid. The aggregation is serial; the Galerkin products run in
SETUP_BLOCKS fixed blocks of coarse rows side by side and the rows' copies in parallel, each row
formed as the serial loop forms it. CG's products with A and the finest level's restriction,
whose rows are independent, run on all threads, each row summed in the serial order (the same
answer on any thread count).

On levels of BLOCK_SWEEPS_FROM rows or more the Gauss-Seidel sweeps run in SWEEP_BLOCKS row blocks
side by side (block Gauss-Seidel: each block sweeps its own rows, the other blocks' unknowns held
at their values before the sweep), the backward sweep being the forward one's adjoint, so the
cycle stays symmetric; there the residuals, the prolongation and CG's vector passes run on all
threads too, the dot products over CHUNKS fixed blocks summed in block order. The block count is
fixed, so the answer is the same on any thread count; smaller systems keep the serial sweeps and
their bits.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from ..jit import CHUNKS, ONE, PARALLEL, unsigned
from ..neighbors import bin_by_cell

CELL = 2.0  # level-1 cell width in l0
COARSE_SIZE = 200
OMEGA_FINE = 1.9  # over-correction factor of the coarse-grid correction on the finest level
OMEGA = 1.4  # and on the coarser levels
GAMMA = 2  # coarse corrections per level below the finest (2: W-cycle there)
MAX_LEVELS = 30
# Levels with this many rows or more sweep in SWEEP_BLOCKS blocks of rows side by side (see the module
# docstring). Measured (sixteenth session, 2-core VM, the 1.3 M-unknown eq 41 system of dam_break_2d
# at l0/16): the same 11 CG iterations; the finest level's forward sweep 29-40 -> 24-28 ms, its
# backward sweep 34-62 -> 21-33 ms
SWEEP_BLOCKS = 2
BLOCK_SWEEPS_FROM = 50_000
# The Galerkin products' coarse rows in this many fixed blocks side by side (each block its own marks)
SETUP_BLOCKS = 2


@nb.njit(cache=True)
def _aggregate_coords(coords, ratio):
    """Aggregates of points with integer cell coordinates ``coords`` (n x dim): the points whose
    ``coords // ratio`` agree. Returns (agg, coarse coords), aggregates numbered in order of
    first appearance."""
    n, dim = coords.shape
    lo = np.empty(dim, np.int64)
    hi = np.empty(dim, np.int64)
    for a in range(dim):
        lo[a] = coords[0, a] // ratio
        hi[a] = lo[a]
    for i in range(n):
        for a in range(dim):
            c = coords[i, a] // ratio
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    span = 1
    for a in range(dim):
        span *= hi[a] - lo[a] + 1
    key = np.empty(n, np.int64)
    for i in range(n):
        k = 0
        for a in range(dim):
            k = k * (hi[a] - lo[a] + 1) + coords[i, a] // ratio - lo[a]
        key[i] = k
    agg = np.empty(n, np.int32)
    nc = 0
    if span <= 8 * n + 1024:
        slot = np.full(span, -1, np.int64)
        for i in range(n):
            k = key[i]
            if slot[k] < 0:
                slot[k] = nc
                nc += 1
            agg[i] = slot[k]
    else:  # sparse occupancy: sort the keys
        order = np.argsort(key, kind="mergesort")
        first = np.empty(n, np.int64)
        prev = -1
        for q in range(n):
            i = order[q]
            if q == 0 or key[i] != prev:
                first[i] = 1
                prev = key[i]
            else:
                first[i] = 0
        # number in order of first appearance (as the dense branch): label by sorted run, then renumber
        run = np.empty(n, np.int64)
        r = -1
        for q in range(n):
            i = order[q]
            r += first[i]
            run[i] = r
        relabel = np.full(r + 1, -1, np.int64)
        for i in range(n):
            if relabel[run[i]] < 0:
                relabel[run[i]] = nc
                nc += 1
            agg[i] = relabel[run[i]]
    cc = np.empty((nc, dim), np.int32)
    for i in range(n):
        for a in range(dim):
            cc[agg[i], a] = coords[i, a] // ratio
    return agg, cc


@nb.njit(cache=True)
def _greedy_aggregate(indptr, indices, data, theta):
    """Graph aggregation without positions (standard aggregation): j is a strong neighbour of i
    when -A_ij >= theta max_k(-A_ik). Pass 1: a node whose strong neighbours are all free seeds an
    aggregate with them; pass 2: the rest join the aggregate of their strongest aggregated
    neighbour (or seed their own). Returns (agg, count)."""
    m = indptr.shape[0] - 1
    agg = np.full(m, -1, np.int32)
    thr = np.empty(m)
    for i in range(m):
        mx = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] != i:
                mx = max(mx, -data[k])
        thr[i] = theta * mx
    nc = 0
    for i in range(m):
        if agg[i] >= 0:
            continue
        free = True
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j != i and -data[k] >= thr[i] and agg[j] >= 0:
                free = False
                break
        if not free:
            continue
        agg[i] = nc
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j != i and -data[k] >= thr[i]:
                agg[j] = nc
        nc += 1
    for i in range(m):
        if agg[i] >= 0:
            continue
        best = -1
        bw = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j != i and agg[j] >= 0 and -data[k] > bw:
                bw = -data[k]
                best = agg[j]
        if best < 0:
            best = nc
            nc += 1
        agg[i] = best
    return agg, nc


@nb.njit(cache=True, parallel=PARALLEL)
def _galerkin_counts(indptr, indices, agg, members, start, cnt, low, marks):
    """Entries of each coarse row I of P^T A P (``cnt``) and how many lie left of its diagonal
    (``low``), the coarse rows in SETUP_BLOCKS fixed blocks side by side, each with its row of
    ``marks`` (SETUP_BLOCKS x nc, -1)."""
    nc = cnt.shape[0]
    for blk in nb.prange(SETUP_BLOCKS):
        mark = marks[blk]
        for c in range((nc * blk) // SETUP_BLOCKS, (nc * (blk + 1)) // SETUP_BLOCKS):
            k = 0
            nl = 0
            for q in range(start[c], start[c + 1]):
                i = members[q]
                for p in range(indptr[i], indptr[i + ONE]):
                    J = agg[indices[p]]
                    if mark[J] != c:
                        mark[J] = c
                        k += 1
                        nl += J < c
            cnt[c] = k
            low[c] = nl


@nb.njit(cache=True, parallel=PARALLEL)
def _galerkin_fill(indptr, indices, data, agg, members, start, cptr, cidx, cval, marks):
    """The coarse rows of P^T A P at ``cptr`` (from ``_galerkin_counts``), each row's columns in the
    order they are first met, each entry summed in the fine entries' order; the coarse rows in
    SETUP_BLOCKS fixed blocks side by side, each with its row of ``marks`` (-1)."""
    nc = cptr.shape[0] - 1
    for blk in nb.prange(SETUP_BLOCKS):
        mark = marks[blk]  # J's entry position in the row being filled
        for c in range((nc * blk) // SETUP_BLOCKS, (nc * (blk + 1)) // SETUP_BLOCKS):
            row0 = cptr[c]
            k = row0
            for q in range(start[c], start[c + 1]):
                i = members[q]
                for p in range(indptr[i], indptr[i + ONE]):
                    J = agg[indices[p]]
                    s = mark[J]
                    if s >= row0:  # met before in this row (a mark from an earlier row lies below row0)
                        cval[s] += data[p]
                    else:
                        mark[J] = k
                        cidx[k] = J
                        cval[k] = data[p]
                        k += 1


def _galerkin(indptr, indices, data, agg, nc):
    """A_c = P^T A P for the piecewise-constant P of ``agg``: (A_c)_IJ = sum_{i in I, j in J} A_ij.
    Returns the coarse CSR (indptr, indices (int32), data) and each row's entries left of its
    diagonal. A first pass counts each coarse row's entries, so the coarse arrays are made at
    their size (a buffer of the fine level's size was the largest transient of a 2D step: 370
    bytes a particle)."""
    members, start = bin_by_cell(agg, nc)  # members of each aggregate (the neighbour search's counting sort)
    members, start = unsigned(members), unsigned(start)
    # int32 marks and counts (the set-up's transients at 2D 1.3 M are on the peak's edge)
    marks = np.full((SETUP_BLOCKS, nc), -1, np.int32)
    low = np.empty(nc, np.int32)
    cptr = np.zeros(nc + 1, np.int64)
    _galerkin_counts(indptr, indices, agg, members, start, cptr[1:], low, marks)
    np.cumsum(cptr[1:], out=cptr[1:])
    nnz = int(cptr[-1])
    if nnz < 2**31 - 1:
        marks.fill(-1)
    else:  # the marks hold entry positions
        marks = np.full((SETUP_BLOCKS, nc), -1, np.int64)
    cidx = np.empty(nnz, np.int32)
    cval = np.empty(nnz)
    _galerkin_fill(indptr, indices, data, agg, members, start, cptr, cidx, cval, marks)
    return cptr, cidx, cval, low


@nb.njit(cache=True, parallel=PARALLEL)
def _place_rows(cptr, low, cidx, cval, e0, ptr, idx, val, mid, dinv):
    """Copy one coarse level's rows (``_galerkin``; ``low``: each row's entries left of the diagonal)
    into the hierarchy's arrays at entry offset ``e0``, each row as [j < i ..., diagonal, j > i ...]
    (a stable partition, as ``_split_rows``); ``mid`` the diagonal's position, ``dinv`` its inverse."""
    m = low.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for i in range(lo, hi):
            a0 = cptr[i]
            kl = a0
            dg = a0 + low[i]
            ku = dg + 1
            for k in range(a0, cptr[i + 1]):
                j = cidx[k]
                if j < i:
                    w = kl
                    kl += 1
                elif j > i:
                    w = ku
                    ku += 1
                else:
                    w = dg
                idx[w] = j
                val[w] = cval[k]
            ptr[i] = a0 + e0
            mid[i] = dg + e0
            dinv[i] = 1.0 / val[dg]
    ptr[m] = cptr[m] + e0


@nb.njit(cache=True, parallel=PARALLEL)
def _rows_at_diagonal(indptr, diagonal, data, ptr, mid, dinv):
    """ptr, mid and dinv of a matrix whose rows are stored [j < i ..., diagonal, j > i ...] with the
    diagonal at ``diagonal`` (eq 41's assembled rows): no pass over the entries."""
    m = diagonal.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for i in range(lo, hi):
            ptr[i] = indptr[i]
            mid[i] = diagonal[i]
            dinv[i] = 1.0 / data[diagonal[i]]
    ptr[m] = indptr[m]


@nb.njit(cache=True)
def _cell_coords(pos, h):
    """Integer coordinates of the cells (width h, from the lower corner of the points' box)."""
    n, dim = pos.shape
    lo = np.empty(dim)
    for a in range(dim):
        lo[a] = np.inf
    for i in range(n):
        for a in range(dim):
            lo[a] = min(lo[a], pos[i, a])
    c = np.empty((n, dim), np.int32)
    inv = 1.0 / h
    for i in range(n):
        for a in range(dim):
            c[i, a] = int(np.floor((pos[i, a] - lo[a]) * inv))
    return c


@nb.njit(cache=True)
def _dense_cholesky(indptr, indices, data):
    """Lower factor L of the (small) CSR matrix A = L L^T, dense, compiled (no threaded BLAS:
    on a shared machine its threads cost more than this whole factorisation)."""
    m = indptr.shape[0] - 1
    a = np.zeros((m, m))
    for i in range(m):
        for k in range(indptr[i], indptr[i + 1]):
            a[i, indices[k]] += data[k]
    for j in range(m):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        d = np.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, m):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    for i in range(m):
        for j in range(i + 1, m):
            a[i, j] = 0.0
    return a


class Hierarchy:
    """The levels of the aggregation multigrid, concatenated for the compiled cycle.

    Level l's rows are ``ro[l]:ro[l+1]`` of the row arrays and its entries ``no[l]:no[l+1]``
    of the entry arrays (column indices local to the level); ``agg[ro[l] + i]`` is row i's
    aggregate on level l+1; each row's entries are split at the diagonal (``mid``). The last
    level is solved by the dense Cholesky factor ``chol``.
    """

    def __init__(self, A, pos=None, spacing=None, cell=CELL, coarse_size=COARSE_SIZE, theta=0.25,
                 block_sweeps_from=BLOCK_SWEEPS_FROM, diagonal=None, rows=None):
        """``diagonal``: the positions of A's diagonal entries, given when each row of A is stored
        [j < i ..., diagonal, j > i ...] (``assemble_ppe``'s rows): the finest level then takes A's
        rows as they are without a pass over its entries to check them. ``rows``: ``pos`` holds
        every particle and the unknowns are pos[rows] (their copy lives only while the cells are
        taken)."""
        self.block_sweeps_from = int(block_sweeps_from)
        ptrs, idxs, vals, aggs, lows = [], [], [], [], [None]
        # A's row pointers as int64, as the coarse levels' are (scipy keeps them int32 where they fit):
        # every level's Galerkin product and the coarse factor then compile one specialisation, not two
        a_ptr = np.ascontiguousarray(A.indptr, dtype=np.int64)
        ptr, idx, val = a_ptr, A.indices, A.data
        coords = None
        if pos is not None:
            own = pos if rows is None else pos.compress(rows, axis=0)  # = pos[rows] (2D boolean indexing is slow)
            coords = _cell_coords(np.ascontiguousarray(own, dtype=np.float64),
                                  cell * (spacing or 1.0))
            del own  # the copy lives only while the cells are taken
        ratio = 1
        while True:
            ptrs.append(ptr)
            idxs.append(idx)
            vals.append(val)
            m = ptr.shape[0] - 1
            if m <= coarse_size or len(ptrs) >= MAX_LEVELS:
                break
            if coords is not None:
                agg, coords = _aggregate_coords(coords, ratio)
                nc = coords.shape[0]
                ratio = 2
            else:
                agg, nc = _greedy_aggregate(ptr, idx, val, theta)
            if nc >= m:  # no coarsening possible (e.g. one unknown per cell): stop here
                break
            aggs.append(agg)
            ptr, idx, val, low = _galerkin(unsigned(ptr), unsigned(idx), val, unsigned(agg), nc)
            lows.append(low)
        self.levels = len(ptrs)
        self.sizes = [p.shape[0] - 1 for p in ptrs]
        self.nnz = [int(p[-1]) for p in ptrs]
        self.ro = np.zeros(self.levels + 1, np.int64)
        self.ro[1:] = np.cumsum(self.sizes)
        # row arrays of all levels together; the entries of level 0 are A's own when its rows are
        # stored [j < i ..., diagonal, j > i ...] (assemble_ppe does so: no copy of the finest,
        # largest level), a partitioned copy otherwise; those of the coarser levels are
        # concatenated, row i of level l >= 1 spanning ptr[ro[l] + i] : ptr[ro[l] + i + 1]
        nr = int(self.ro[-1])
        # level l's row pointers are ptr[ro[l] + l : ro[l + 1] + l + 1] (each level its own end)
        # int32 entry positions while they fit (10 bytes a particle at 2D 1.3 M)
        pdt = np.int32 if max(self.nnz[0], sum(self.nnz[1:])) < 2**31 - 1 else np.int64
        self.ptr = np.empty(nr + self.levels, pdt)
        self.mid = np.empty(nr, pdt)
        self.dinv = np.empty(nr)
        m0 = self.sizes[0]
        a_idx = A.indices if A.indices.dtype == np.int32 else A.indices.astype(np.int32)
        if diagonal is not None and a_idx is A.indices:
            _rows_at_diagonal(unsigned(a_ptr), unsigned(np.ascontiguousarray(diagonal, dtype=np.int64)), A.data,
                              self.ptr[:m0 + 1], self.mid[:m0], self.dinv[:m0])
            self.idx0, self.val0 = a_idx, A.data
        elif a_idx is A.indices and _partitioned_rows(a_ptr, a_idx, A.data, self.ptr[:m0 + 1], self.mid[:m0],
                                                      self.dinv[:m0]):
            self.idx0, self.val0 = a_idx, A.data
        else:
            self.idx0 = np.empty(self.nnz[0], np.int32)
            self.val0 = np.empty(self.nnz[0])
            _split_rows(a_ptr, A.indices, A.data, 0, self.ptr[:m0 + 1], self.idx0, self.val0, self.mid[:m0],
                        self.dinv[:m0])
        self.no = np.zeros(self.levels, np.int64)  # entry offsets of levels 1.. in idx/val
        self.no[1:] = np.cumsum(self.nnz[1:])
        ne = int(self.no[-1]) if self.levels > 1 else 0
        self.idx = np.empty(ne, np.int32)
        self.val = np.empty(ne)
        self.chol = _dense_cholesky(ptrs[-1], idxs[-1], vals[-1])
        for l in range(1, self.levels):
            r0, r1, e0, e1 = self.ro[l], self.ro[l + 1], self.no[l - 1], self.no[l]
            _place_rows(ptrs[l], lows[l], idxs[l], vals[l], e0, self.ptr[r0 + l:r1 + l + 1],
                        self.idx[e0:e1], self.val[e0:e1], self.mid[r0:r1], self.dinv[r0:r1])
            ptrs[l] = idxs[l] = vals[l] = lows[l] = None  # copied: let the level's own arrays go (the set-up's peak)
        self.agg = np.concatenate(aggs) if aggs else np.zeros(0, np.int32)

    def _cycle_args(self, omega0, omega, gamma):
        """The levels and the cycle's parameters as ``_cycle`` takes them: the index arrays as
        unsigned views (no wraparound test in the sweeps), None for the module's defaults."""
        return (self.ro, unsigned(self.ptr), unsigned(self.mid), unsigned(self.idx0), self.val0, unsigned(self.idx),
                self.val, self.dinv, unsigned(self.agg), self.chol, OMEGA_FINE if omega0 is None else omega0,
                OMEGA if omega is None else omega, GAMMA if gamma is None else gamma, self.block_sweeps_from)

    def pcg(self, A, b, x, rtol, maxiter, omega0=None, omega=None, gamma=None):
        """CG on A x = b preconditioned by this hierarchy, x updated in place; (iterations, residual)."""
        return pcg_mg(unsigned(A.indptr), unsigned(A.indices), A.data, *self._cycle_args(omega0, omega, gamma), b, x,
                      rtol, maxiter)

    def apply(self, r, omega0=None, omega=None, gamma=None):
        """z = M^-1 r, one cycle (for tests and inspection)."""
        tot = int(self.ro[-1])
        b, x, t = np.zeros(tot), np.zeros(tot), np.zeros(self.sizes[-1])
        m = self.sizes[0]
        b[:m] = r
        _cycle(*self._cycle_args(omega0, omega, gamma), b, x, t, np.empty(m))
        return x[:m].copy()

    def prolongation(self, l):
        """P from level l + 1 to level l (scipy CSR, for tests)."""
        import scipy.sparse as sp

        n, nc = self.sizes[l], self.sizes[l + 1]
        agg = self.agg[self.ro[l]:self.ro[l + 1]]
        return sp.csr_matrix((np.ones(n), (np.arange(n), agg)), shape=(n, nc))

    def matrix(self, l):
        """Level l's matrix (scipy CSR, for tests)."""
        import scipy.sparse as sp

        r0, r1 = self.ro[l], self.ro[l + 1]
        ptr = self.ptr[r0 + l:r1 + l + 1] - self.ptr[r0 + l]
        e0, e1 = self.ptr[r0 + l], self.ptr[r1 + l]
        n = r1 - r0
        idx, val = (self.idx0, self.val0) if l == 0 else (self.idx, self.val)
        return sp.csr_matrix((val[e0:e1], idx[e0:e1], ptr), shape=(n, n))

    def operator_complexity(self):
        return sum(self.nnz) / self.nnz[0]


@nb.njit(cache=True)
def _split_rows(indptr, indices, data, e0, ptr, idx, val, mid, dinv):
    """Copy one level's CSR rows into the hierarchy's arrays (entry offset ``e0``), each row
    reordered as [j < i ..., diagonal, j > i ...] (a stable partition, branch-free); ``mid``
    gets the diagonal's position, ``dinv`` its inverse."""
    m = indptr.shape[0] - 1
    for i in range(m):
        a0 = indptr[i]
        nlo = 0
        for k in range(a0, indptr[i + 1]):
            nlo += indices[k] < i
        lo = a0
        dg = a0 + nlo
        up = dg + 1
        for k in range(a0, indptr[i + 1]):
            j = indices[k]
            is_lo = j < i
            is_up = j > i
            w = lo if is_lo else (up if is_up else dg)
            idx[w] = j
            val[w] = data[k]
            lo += is_lo
            up += is_up
        ptr[i] = a0 + e0
        mid[i] = dg + e0
        dinv[i] = 1.0 / val[dg]
    ptr[m] = indptr[m] + e0


@nb.njit(cache=True)
def _partitioned_rows(indptr, indices, data, ptr, mid, dinv):
    """Whether every row of the CSR matrix is stored [j < i ..., diagonal, j > i ...]; if so,
    fills ``ptr``, ``mid`` (the diagonal's position) and ``dinv`` for it (entries left in place)."""
    m = indptr.shape[0] - 1
    for i in range(m):
        dg = -1
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j == i:
                if dg >= 0:
                    return False
                dg = k
            elif (j < i) != (dg < 0):
                return False
        if dg < 0:
            return False
        ptr[i] = indptr[i]
        mid[i] = dg
        dinv[i] = 1.0 / data[dg]
    ptr[m] = indptr[m]
    return True


@nb.njit(cache=True)
def _coarse_solve(chol, r0, n, b, x, t):
    """x = A^-1 b on the coarsest level: L L^T x = b by two triangular solves (``t``: n long)."""
    for i in range(n):
        s = b[r0 + i]
        for j in range(i):
            s -= chol[i, j] * t[j]
        t[i] = s / chol[i, i]
    for i in range(n - 1, -1, -1):
        s = t[i]
        for j in range(i + 1, n):
            s -= chol[j, i] * x[r0 + j]
        x[r0 + i] = s / chol[i, i]


@nb.njit(cache=True, parallel=PARALLEL)
def _upper_residual_rows(ptr, mid, idx, val, x, n, u):
    """u_i = -sum_{j > i} a_ij x_j over the finest level's n rows (their parts right of the
    diagonal), in parallel, each row's sum in order (as the serial loop: the same bits)."""
    for c in nb.prange(CHUNKS):
        lo, hi = (n * c) // CHUNKS, (n * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            s = 0.0
            for k in range(mid[i] + ONE, ptr[i + ONE]):
                s -= val[k] * x[idx[k]]
            u[i] = s


@nb.njit(cache=True, parallel=PARALLEL)
def _forward_sweep_blocks(pl, ml, idx, val, bl, xl, dl):
    """A forward Gauss-Seidel sweep from x = 0 over one level's rows in SWEEP_BLOCKS fixed blocks
    side by side: each block's rows use their lower part within the block (the other blocks'
    unknowns are still 0 for it)."""
    n = bl.shape[0]
    for c in nb.prange(SWEEP_BLOCKS):
        lo, hi = np.uint64((n * c) // SWEEP_BLOCKS), np.uint64((n * (c + 1)) // SWEEP_BLOCKS)
        for i in range(lo, hi):
            s = bl[i]
            for k in range(pl[i], ml[i]):
                j = idx[k]
                if j >= lo:
                    s -= val[k] * xl[j]
            xl[i] = s * dl[i]


@nb.njit(cache=True, parallel=PARALLEL)
def _backward_sweep_blocks(pl, idx, val, bl, xl, dl, xs):
    """A backward Gauss-Seidel sweep over one level's rows in SWEEP_BLOCKS fixed blocks side by
    side, the adjoint of ``_forward_sweep_blocks``: each block's rows use the block's current
    unknowns and the other blocks' values before the sweep (``xs``, a copy of ``xl``)."""
    n = bl.shape[0]
    for c in nb.prange(SWEEP_BLOCKS):
        lo, hi = np.uint64((n * c) // SWEEP_BLOCKS), np.uint64((n * (c + 1)) // SWEEP_BLOCKS)
        span = hi - lo
        for t in range(span):
            i = hi - ONE - t
            s = bl[i]
            for k in range(pl[i], pl[i + ONE]):
                j = idx[k]
                s -= val[k] * (xl[j] if j - lo < span else xs[j])  # unsigned: j < lo wraps past span
            xl[i] += s * dl[i]


@nb.njit(cache=True, parallel=PARALLEL)
def _copy_rows(dst, src):
    """dst[:n] = src (n = src's length), in parallel."""
    n = src.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (n * c) // CHUNKS, (n * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            dst[i] = src[i]


@nb.njit(cache=True, parallel=PARALLEL)
def _prolong_rows(xl, xc, al, om):
    """x_l += om P x_{l+1} (P piecewise constant: row i's aggregate al[i]), in parallel."""
    n = xl.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (n * c) // CHUNKS, (n * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            xl[i] += om * xc[al[i]]


@nb.njit(cache=True)
def _cycle(ro, ptr, mid, idx0, val0, idxc, valc, dinv, agg, chol, omega0, omega, gamma, block_from, b, x, t, u):
    """x_0 = M^-1 b_0, one cycle. On each level l (from x_l = 0): a forward Gauss-Seidel sweep,
    coarse corrections x_l += omega P x_{l+1} (``omega0`` on the finest level; one correction
    there and above the coarsest,
    which is solved exactly; ``gamma`` elsewhere, each on the new residual), a backward sweep:
    a symmetric positive definite operator. Levels of ``block_from`` rows or more sweep in
    SWEEP_BLOCKS blocks side by side (``_forward_sweep_blocks``, ``_backward_sweep_blocks``) and
    form their residuals and prolongation in parallel.

    Rows are split at the diagonal (``mid``): the first serial sweep from zero needs only the lower
    part, and the residual after it only the upper part, -U x_l. The recursion runs as a loop
    over levels (numba's cache does not reload recursive functions reliably: it crashed). ``u``:
    workspace of the finest level's size (the finest restriction's rows, formed in parallel, and
    the block sweeps' copy of x_l). Each level works on views of its own rows (``xl``, ``bl``, its
    pointers ``pl``, ``ml``), so that with unsigned ``ptr``, ``mid``, ``idx``, ``agg`` no entry's
    index is signed (numba tests a signed index for wraparound on every access)."""
    L = ro.shape[0] - 1
    if L == 1:
        _coarse_solve(chol, np.int64(0), ro[1], b, x, t)  # not a literal 0: one specialisation
        return
    count = np.zeros(L, np.int64)
    l = 0
    down = True
    while True:
        r0 = ro[l]
        n = ro[l + 1] - r0
        if l == 0:
            idx = idx0
            val = val0
        else:
            idx = idxc
            val = valc
        if down and l == L - 1:
            _coarse_solve(chol, r0, n, b, x, t)
            down = False
            l -= 1
            continue
        blocked = n >= block_from
        xl = x[r0:r0 + n]
        bl = b[r0:r0 + n]
        pl = ptr[r0 + l:r0 + l + n + 1]  # level l's row pointers (each level has its own end)
        ml = mid[r0:r0 + n]
        dl = dinv[r0:r0 + n]
        al = agg[r0:r0 + n]
        c0 = ro[l + 1]
        nc = ro[l + 2] - c0
        xc = x[c0:c0 + nc]
        bc = b[c0:c0 + nc]
        ul = u[:n]
        if down:
            for I in range(nc):  # restriction of the residual after the sweep
                bc[I] = 0.0
            if blocked:  # the other blocks' lower parts are not in the sweep: the whole residual
                _forward_sweep_blocks(pl, ml, idx, val, bl, xl, dl)
                _residual_rows(pl, idx, val, bl, xl, ul)
                for i in range(n):
                    bc[al[i]] += ul[i]
            else:
                for i in range(n):  # forward sweep from x = 0: lower part only
                    s = bl[i]
                    for k in range(pl[i], ml[i]):
                        s -= val[k] * xl[idx[k]]
                    xl[i] = s * dl[i]
                if l == 0:  # the residual -U x: the finest level's rows in parallel into u, scattered in row order
                    _upper_residual_rows(ptr, mid, idx0, val0, x, n, u)
                    for i in range(n):
                        bc[al[i]] += u[i]
                else:
                    for i in range(n):
                        s = 0.0
                        for k in range(ml[i] + ONE, pl[i + 1]):
                            s -= val[k] * xl[idx[k]]
                        bc[al[i]] += s
            count[l] = 0
            l += 1
            continue
        # back on level l from level l + 1
        om = omega0 if l == 0 else omega
        if blocked:
            _prolong_rows(xl, xc, al, om)
        else:
            for i in range(n):
                xl[i] += om * xc[al[i]]
        count[l] += 1
        visits = 1 if (l == 0 or l + 2 == L) else gamma
        if count[l] < visits:  # the next visit corrects the new residual b_l - A_l x_l
            for I in range(nc):
                bc[I] = 0.0
            if blocked:
                _residual_rows(pl, idx, val, bl, xl, ul)
                for i in range(n):
                    bc[al[i]] += ul[i]
            else:
                for i in range(n):
                    s = bl[i]
                    for k in range(pl[i], pl[i + 1]):
                        s -= val[k] * xl[idx[k]]
                    bc[al[i]] += s
            l += 1
            down = True
            continue
        if blocked:
            _copy_rows(ul, xl)
            _backward_sweep_blocks(pl, idx, val, bl, xl, dl, ul)
        else:
            for i in range(n - 1, -1, -1):  # backward sweep
                s = bl[i]
                for k in range(pl[i], pl[i + 1]):
                    s -= val[k] * xl[idx[k]]
                xl[i] += s * dl[i]
        if l == 0:
            return
        l -= 1


@nb.njit(cache=True, parallel=PARALLEL)
def _residual_rows(indptr, indices, data, b, x, r):
    """r = b - A x (CSR), row by row in parallel, each row's sum in the serial loop's order
    (r_i = b_i - a_i0 x_0 - a_i1 x_1 ...): the same bits on any thread count."""
    m = r.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            s = b[i]
            for k in range(indptr[i], indptr[i + ONE]):
                s -= data[k] * x[indices[k]]
            r[i] = s


@nb.njit(cache=True, parallel=PARALLEL)
def _product_rows(indptr, indices, data, p, q):
    """q = A p (CSR), row by row in parallel (each row's sum in order, as ``_residual_rows``)."""
    m = q.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            s = 0.0
            for k in range(indptr[i], indptr[i + ONE]):
                s += data[k] * p[indices[k]]
            q[i] = s


@nb.njit(cache=True, inline="always")
def _sum_parts(part):
    """The CHUNKS partial sums of a blocked pass, added in block order."""
    total = 0.0
    for c in range(CHUNKS):
        total += part[c]
    return total


@nb.njit(cache=True, parallel=PARALLEL)
def _dot_blocks(a, b, part):
    """a . b summed over CHUNKS fixed blocks (``part``: CHUNKS scratch), the blocks in order: the same
    answer on any thread count."""
    m = a.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        acc = 0.0
        for i in range(np.uint64(lo), np.uint64(hi)):
            acc += a[i] * b[i]
        part[c] = acc
    return _sum_parts(part)


@nb.njit(cache=True, inline="always")
def _dot_in_order(a, b, part, blocked):
    """a . b in a fixed order: over CHUNKS fixed blocks in parallel (``_dot_blocks``) where
    ``blocked``, else serially in index order (the serial path's bits)."""
    if blocked:
        return _dot_blocks(a, b, part)
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@nb.njit(cache=True, parallel=PARALLEL)
def _step_blocks(x, r, p, q, alpha, part):
    """x += alpha p, r -= alpha q, and return r . r (summed as ``_dot_blocks``)."""
    m = x.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        acc = 0.0
        for i in range(np.uint64(lo), np.uint64(hi)):
            x[i] += alpha * p[i]
            ri = r[i] - alpha * q[i]
            r[i] = ri
            acc += ri * ri
        part[c] = acc
    return _sum_parts(part)


@nb.njit(cache=True, parallel=PARALLEL)
def _direction_blocks(p, z, beta):
    """p = z + beta p, in parallel."""
    m = p.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for i in range(np.uint64(lo), np.uint64(hi)):
            p[i] = z[i] + beta * p[i]


@nb.njit(cache=True)
def pcg_mg(indptr, indices, data, ro, ptr, mid, idx0, val0, idxc, valc, dinv, agg, chol, omega0, omega, gamma,
           block_from, b, x, rtol, maxiter):
    """CG preconditioned by one multigrid cycle (:func:`_cycle`) per iteration, for eq 41's
    matrix A (CSR, any row order), from the initial guess ``x`` (updated in place).

    Stops when the recursive residual reaches rtol ||b||, then checks the true residual
    ||b - A x|| (and goes on from x should rounding have left it above). The products with A
    run on all threads (``_residual_rows``, ``_product_rows``), row by row in the serial order;
    below ``block_from`` unknowns the sweeps and the dot products are serial, from it on the
    vector passes are parallel and the dot products summed over fixed blocks; both in a fixed
    order: the same answer on any thread count. Returns (iterations, true relative residual)."""
    m = b.shape[0]
    bb = 0.0
    for i in range(m):
        bb += b[i] * b[i]
    bnorm = np.sqrt(bb)
    if bnorm == 0.0:
        x[:] = 0.0
        return 0, 0.0
    par = m >= block_from
    part = np.empty(CHUNKS)
    tot = ro[ro.shape[0] - 1]
    wb = np.empty(tot)
    wx = np.empty(tot)
    wt = np.empty(ro[ro.shape[0] - 1] - ro[ro.shape[0] - 2])  # the coarsest level's only
    r = wb[:m]  # the finest level's right side is CG's residual
    z = wx[:m]  # and its answer CG's preconditioned residual
    p = np.empty(m)
    q = np.empty(m)  # also the cycle's workspace (free while it runs)
    it = 0
    while True:
        _residual_rows(indptr, indices, data, b, x, r)
        rr = _dot_in_order(r, r, part, par)
        res = np.sqrt(rr) / bnorm
        if res <= rtol or it >= maxiter:
            return it, res
        _cycle(ro, ptr, mid, idx0, val0, idxc, valc, dinv, agg, chol, omega0, omega, gamma, block_from, wb, wx, wt,
               q)
        _copy_rows(p, z)
        rz = _dot_in_order(r, z, part, par)
        while it < maxiter:
            _product_rows(indptr, indices, data, p, q)
            alpha = rz / _dot_in_order(p, q, part, par)
            if par:
                rr = _step_blocks(x, r, p, q, alpha, part)
            else:
                rr = 0.0
                for i in range(m):
                    x[i] += alpha * p[i]
                    ri = r[i] - alpha * q[i]
                    r[i] = ri
                    rr += ri * ri
            it += 1
            if np.sqrt(rr) <= rtol * bnorm:
                break
            _cycle(ro, ptr, mid, idx0, val0, idxc, valc, dinv, agg, chol, omega0, omega, gamma, block_from, wb, wx,
                   wt, q)
            rz_new = _dot_in_order(r, z, part, par)
            beta = rz_new / rz
            rz = rz_new
            if par:
                _direction_blocks(p, z, beta)
            else:
                for i in range(m):
                    p[i] = z[i] + beta * p[i]
