"""Aggregation multigrid preconditioner for the filtered resolvent system (seed eq 7).

The CG of :mod:`mpsflow.shell.integrator` solves ``A dv = b`` on the free
subspace of the Baraff-Witkin filter S, i.e. the SPD system

    A_f = S A S + (I - S),         A = M + tau dL/dv + tau^2 dK/du.

Block-Jacobi needs ~sqrt(tau^2 k / m) more iterations as the membrane gets
stiffer (cloth: ~90 at 2 000 vertices, ~270 at 10 000). This module builds a
multigrid V-cycle for A_f:

* **setup, once per mesh** (the sparsity never changes): vertices are grouped
  into aggregates (pyamg ``standard_aggregation`` on the vertex graph of the
  block pattern, repeated for more levels); the prolongation is piecewise
  constant per aggregate and component, P = Agg (x) I3 (unsmoothed aggregation,
  the three translations as near-null space). Each fine block's slot in the
  coarse block pattern is precomputed.
* **every step** (exact, nothing stale): the Galerkin operators
  ``A_c = P^T A_f P`` are block sums into the fixed coarse pattern (one pass over
  the fine blocks), the smoothers' 3x3 diagonal-block inverses are recomputed and
  the coarsest level (a few hundred unknowns) is factorised by a numba sparse
  Cholesky whose ordering and symbolic factorisation are also done once.
* **apply**: symmetric V(1,1) cycle, damped block-Jacobi smoothing with
  omega = (4/3) / rho(D^-1 A) per level (rho by power iteration, warm-started
  from the previous step's vector, one iteration per step after ten at the
  first); symmetric and positive definite while omega rho < 2, so it is a valid
  CG preconditioner, and the filter stays exact because level 0 uses A_f itself.
  (A fixed omega = 0.7 is not enough: rho = 2.1 at 2 000 cloth vertices but 3.2
  at 10 000, where omega = 0.7 makes the preconditioner indefinite.)
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

from .assemble import block_base, block_pattern

OMEGA = 4.0 / 3.0  # smoother damping omega = OMEGA / rho(D^-1 A) on every level


# ----------------------------------------------------------- numba kernels
@njit(cache=True)
def _project(kind, normal, i, B, left):
    """B <- S_i B (left) or B S_i (right) for the 3x3 block B of a constrained vertex i."""
    if kind[i] == 1:
        B[:, :] = 0.0
        return
    n0, n1, n2 = normal[i, 0], normal[i, 1], normal[i, 2]
    for t in range(3):
        if left:
            d = n0 * B[0, t] + n1 * B[1, t] + n2 * B[2, t]
            B[0, t] -= d * n0
            B[1, t] -= d * n1
            B[2, t] -= d * n2
        else:
            d = B[t, 0] * n0 + B[t, 1] * n1 + B[t, 2] * n2
            B[t, 0] -= d * n0
            B[t, 1] -= d * n1
            B[t, 2] -= d * n2


@njit(cache=True)
def galerkin_blocks(vptr, vcols, rowlen, data, kind, normal, agg, cmap, crowlen, cdiag, cdata):
    """Coarse operator A_c = P^T A_f P for P = Agg (x) I3 and the filtered fine
    matrix A_f = S A S + (I - S): every fine block (a, b), projected S_a A_ab S_b
    where a or b is constrained, is added to coarse block (agg[a], agg[b]) (its
    offset ``cmap``), and (I - S_a) to the coarse diagonal block of agg[a]."""
    cdata[:] = 0.0
    B = np.empty((3, 3))
    for a in range(vptr.shape[0] - 1):
        ia = agg[a]
        ra = rowlen[a]
        rc = crowlen[ia]
        for k in range(vptr[a], vptr[a + 1]):
            b = vcols[k]
            base = 9 * vptr[a] + 3 * (k - vptr[a])
            for r in range(3):
                for c in range(3):
                    B[r, c] = data[base + r * ra + c]
            if kind[a] != 0:
                _project(kind, normal, a, B, True)
            if kind[b] != 0:
                _project(kind, normal, b, B, False)
            cb = cmap[k]
            for r in range(3):
                for c in range(3):
                    cdata[cb + r * rc + c] += B[r, c]
        if kind[a] != 0:  # (I - S_a): I for fixed vertices, n n^T for contact
            d0 = cdiag[ia]
            for r in range(3):
                for c in range(3):
                    if kind[a] == 1:
                        v = 1.0 if r == c else 0.0
                    else:
                        v = normal[a, r] * normal[a, c]
                    cdata[d0 + r * rc + c] += v


@njit(cache=True)
def filtered_diag_inverse(data, diag_base, rowlen, kind, normal):
    """Inverses (N,3,3) of the diagonal blocks S_i A_ii S_i + (I - S_i) of A_f."""
    n = diag_base.shape[0]
    P = np.empty((n, 3, 3))
    B = np.empty((3, 3))
    for i in range(n):
        ra = rowlen[i]
        for r in range(3):
            for c in range(3):
                B[r, c] = data[diag_base[i] + r * ra + c]
        if kind[i] != 0:
            _project(kind, normal, i, B, True)
            _project(kind, normal, i, B, False)
            for r in range(3):
                for c in range(3):
                    if kind[i] == 1:
                        B[r, c] += 1.0 if r == c else 0.0
                    else:
                        B[r, c] += normal[i, r] * normal[i, c]
        a, b, c_, d, e, f, g, h, k = B[0, 0], B[0, 1], B[0, 2], B[1, 0], B[1, 1], B[1, 2], B[2, 0], B[2, 1], B[2, 2]
        det = a * (e * k - f * h) - b * (d * k - f * g) + c_ * (d * h - e * g)
        if det <= 0.0 or not np.isfinite(det):
            for r in range(3):
                for c in range(3):
                    P[i, r, c] = 0.0
                P[i, r, r] = 1.0 / B[r, r] if B[r, r] > 0 else 1.0
            continue
        inv = 1.0 / det
        P[i, 0, 0] = (e * k - f * h) * inv
        P[i, 0, 1] = (c_ * h - b * k) * inv
        P[i, 0, 2] = (b * f - c_ * e) * inv
        P[i, 1, 0] = (f * g - d * k) * inv
        P[i, 1, 1] = (a * k - c_ * g) * inv
        P[i, 1, 2] = (c_ * d - a * f) * inv
        P[i, 2, 0] = (d * h - e * g) * inv
        P[i, 2, 1] = (b * g - a * h) * inv
        P[i, 2, 2] = (a * e - b * d) * inv
    return P


@njit(cache=True, inline="always")
def _filtered_row(vptr, vcols, data, kind, normal, x, a, out3):
    """Row block a of A_f x = S (A (S x)) + (I - S) x, into out3 (3,)."""
    base = 9 * vptr[a]
    rl = 3 * (vptr[a + 1] - vptr[a])
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for k in range(vptr[a + 1] - vptr[a]):
        b = vcols[vptr[a] + k]
        x0 = x[3 * b]
        x1 = x[3 * b + 1]
        x2 = x[3 * b + 2]
        kb = kind[b]
        if kb == 1:
            continue
        if kb == 2:
            dd = x0 * normal[b, 0] + x1 * normal[b, 1] + x2 * normal[b, 2]
            x0 -= dd * normal[b, 0]
            x1 -= dd * normal[b, 1]
            x2 -= dd * normal[b, 2]
        p = base + 3 * k
        s0 += data[p] * x0 + data[p + 1] * x1 + data[p + 2] * x2
        p += rl
        s1 += data[p] * x0 + data[p + 1] * x1 + data[p + 2] * x2
        p += rl
        s2 += data[p] * x0 + data[p + 1] * x1 + data[p + 2] * x2
    ka = kind[a]
    if ka == 1:
        out3[0] = x[3 * a]
        out3[1] = x[3 * a + 1]
        out3[2] = x[3 * a + 2]
    elif ka == 2:
        n0, n1, n2 = normal[a, 0], normal[a, 1], normal[a, 2]
        ds = s0 * n0 + s1 * n1 + s2 * n2
        dx = x[3 * a] * n0 + x[3 * a + 1] * n1 + x[3 * a + 2] * n2
        out3[0] = s0 + (dx - ds) * n0
        out3[1] = s1 + (dx - ds) * n1
        out3[2] = s2 + (dx - ds) * n2
    else:
        out3[0] = s0
        out3[1] = s1
        out3[2] = s2


@njit(cache=True)
def smooth_down(vptr, vcols, data, kind, normal, Dinv, omega, r, x, agg, rc):
    """Pre-smoothing from x = 0 and restriction: x = omega D^-1 r,
    rc = P^T (r - A_f x)."""
    n = Dinv.shape[0]
    for i in range(n):
        for a in range(3):
            x[3 * i + a] = omega * (Dinv[i, a, 0] * r[3 * i] + Dinv[i, a, 1] * r[3 * i + 1]
                                    + Dinv[i, a, 2] * r[3 * i + 2])
    rc[:] = 0.0
    o = np.empty(3)
    for i in range(n):
        _filtered_row(vptr, vcols, data, kind, normal, x, i, o)
        ia = agg[i]
        for a in range(3):
            rc[3 * ia + a] += r[3 * i + a] - o[a]


@njit(cache=True)
def smooth_up(vptr, vcols, data, kind, normal, Dinv, omega, r, x, agg, xc, work):
    """Prolongation and post-smoothing: x += P xc, then x += omega D^-1 (r - A_f x)."""
    n = Dinv.shape[0]
    for i in range(n):
        ia = agg[i]
        for a in range(3):
            x[3 * i + a] += xc[3 * ia + a]
    o = np.empty(3)
    for i in range(n):
        _filtered_row(vptr, vcols, data, kind, normal, x, i, o)
        for a in range(3):
            work[3 * i + a] = r[3 * i + a] - o[a]
    for i in range(n):
        for a in range(3):
            x[3 * i + a] += omega * (Dinv[i, a, 0] * work[3 * i] + Dinv[i, a, 1] * work[3 * i + 1]
                                     + Dinv[i, a, 2] * work[3 * i + 2])


@njit(cache=True)
def cholesky_numeric(lp, li, rp, rcol, rpos, amap, adata, Lx, w):
    """Left-looking sparse Cholesky L L^T = A_p into the precomputed pattern
    (lp, li) of L (CSC, diagonal first, rows ascending). Row j of L has the
    entries L_jk (k = rcol[e] < j) at positions rpos[e], e in rp[j]..rp[j+1];
    ``amap`` scatters the lower triangle of the matrix data into Lx (-1: skip).
    Returns False if a pivot is not positive."""
    Lx[:] = 0.0
    for t in range(amap.shape[0]):
        if amap[t] >= 0:
            Lx[amap[t]] += adata[t]
    ok = True
    for j in range(lp.shape[0] - 1):
        for p in range(lp[j], lp[j + 1]):
            w[li[p]] = Lx[p]
        for e in range(rp[j], rp[j + 1]):
            pos = rpos[e]
            ljk = Lx[pos]
            for q in range(pos, lp[rcol[e] + 1]):  # rows >= j of column k
                w[li[q]] -= Lx[q] * ljk
        d = w[j]
        if not d > 0.0:
            ok = False
            d = 1e-300
        d = np.sqrt(d)
        Lx[lp[j]] = d
        for p in range(lp[j] + 1, lp[j + 1]):
            Lx[p] = w[li[p]] / d
    return ok


@njit(cache=True)
def cholesky_solve(lp, li, Lx, perm, b, x, y):
    """x = A^-1 b from L L^T = A_p, A_p = A[perm][:, perm]."""
    n = lp.shape[0] - 1
    for j in range(n):
        y[j] = b[perm[j]]
    for j in range(n):
        yj = y[j] / Lx[lp[j]]
        y[j] = yj
        for p in range(lp[j] + 1, lp[j + 1]):
            y[li[p]] -= Lx[p] * yj
    for j in range(n - 1, -1, -1):
        s = y[j]
        for p in range(lp[j] + 1, lp[j + 1]):
            s -= Lx[p] * y[li[p]]
        y[j] = s / Lx[lp[j]]
    for j in range(n):
        x[perm[j]] = y[j]


class SparseCholesky:
    """Cholesky factorisation of an SPD matrix with a fixed CSR pattern (indptr,
    indices): ordering (SuperLU's minimum degree on A^T + A) and symbolic
    factorisation once, numeric factorisation and solves in numba."""

    def __init__(self, indptr, indices, n):
        m = sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n))
        m = m + sp.identity(n) * (np.diff(indptr).max() + 1.0)
        perm_c = spla.splu(m.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True)).perm_c
        perm = np.argsort(perm_c)  # new index k <- old index perm[k]
        pinv = np.empty(n, np.int64)
        pinv[perm] = np.arange(n)
        rows = np.repeat(np.arange(n), np.diff(indptr))
        ni, nj = pinv[rows], pinv[np.asarray(indices, np.int64)]
        # symbolic factorisation by the elimination tree (column j: its lower
        # entries in A_p plus the structures of its children)
        low = ni > nj
        colA = [[] for _ in range(n)]
        for i_, j_ in zip(ni[low].tolist(), nj[low].tolist()):
            colA[j_].append(i_)
        children = [[] for _ in range(n)]
        struct = []
        for j in range(n):
            st = set(colA[j])
            for c in children[j]:
                st.update(struct[c])
            st.discard(j)
            srt = sorted(st)
            struct.append(srt)
            if srt:
                children[srt[0]].append(j)
        counts = np.array([1 + len(t) for t in struct], np.int64)
        lp = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        li = np.empty(lp[-1], np.int64)
        for j in range(n):
            li[lp[j]] = j
            li[lp[j] + 1: lp[j + 1]] = struct[j]
        # row lists of the strictly lower entries
        colof = np.repeat(np.arange(n), counts)
        off = np.ones(lp[-1], bool)
        off[lp[:-1]] = False
        pos = np.nonzero(off)[0]
        order = np.lexsort((colof[pos], li[pos]))
        pos = pos[order]
        self.rpos = pos.astype(np.int64)
        self.rcol = colof[pos].astype(np.int64)
        self.rp = np.concatenate([[0], np.cumsum(np.bincount(li[pos], minlength=n))]).astype(np.int64)
        # scatter map of the lower triangle of A_p (row ni >= column nj)
        amap = np.full(len(indices), -1, np.int64)
        keep = ni >= nj
        key_L = colof * n + li  # column-major keys of L entries, ascending within columns
        k = np.searchsorted(key_L, nj[keep] * n + ni[keep])
        amap[np.nonzero(keep)[0]] = k
        self.lp, self.li, self.amap, self.perm = lp, li, amap, perm.astype(np.int64)
        self.Lx = np.zeros(lp[-1])
        self.w = np.zeros(n)
        self.y = np.zeros(n)
        self.n = n

    def factor(self, data) -> bool:
        return cholesky_numeric(self.lp, self.li, self.rp, self.rcol, self.rpos, self.amap, data, self.Lx, self.w)

    def solve(self, b, x) -> np.ndarray:
        cholesky_solve(self.lp, self.li, self.Lx, self.perm, b, x, self.y)
        return x


@njit(cache=True)
def power_step(vptr, vcols, data, kind, normal, Dinv, v, y):
    """One power iteration for rho(D^-1 A_f): y = D^-1 A_f v, v <- y / |y|;
    returns |y| / |v| (v on entry)."""
    n = Dinv.shape[0]
    o = np.empty(3)
    nv = 0.0
    ny = 0.0
    for i in range(n):
        _filtered_row(vptr, vcols, data, kind, normal, v, i, o)
        for a in range(3):
            y[3 * i + a] = Dinv[i, a, 0] * o[0] + Dinv[i, a, 1] * o[1] + Dinv[i, a, 2] * o[2]
    for i in range(v.shape[0]):
        nv += v[i] * v[i]
        ny += y[i] * y[i]
    if ny == 0.0 or nv == 0.0:
        return 0.0
    sc = 1.0 / np.sqrt(ny)
    for i in range(v.shape[0]):
        v[i] = y[i] * sc
    return np.sqrt(ny / nv)


# ----------------------------------------------------------- hierarchy
class _Level:
    """One coarse level: aggregation of the finer level's vertices and the
    vertex-block CSR pattern of its Galerkin operator."""

    def __init__(self, vptr, vcols, n_fine):
        from pyamg.aggregation import standard_aggregation

        G = sp.csr_matrix((np.ones(len(vcols)), vcols, vptr), shape=(n_fine, n_fine))
        Agg = standard_aggregation(G)[0].tocsr()
        agg = np.full(n_fine, -1, np.int64)
        rows = np.repeat(np.arange(n_fine), np.diff(Agg.indptr))
        agg[rows] = Agg.indices
        lone = agg < 0  # isolated vertices: own aggregate
        nc = Agg.shape[1]
        agg[lone] = nc + np.arange(lone.sum())
        nc += int(lone.sum())
        arow = np.repeat(np.arange(n_fine), np.diff(vptr))
        ca, cb = agg[arow], agg[vcols]
        keys, self.vptr, self.vcols, self.indptr, self.indices, self.rowlen = block_pattern(nc, ca, cb)
        self.cmap = block_base(keys, self.vptr, nc, ca, cb)
        self.diag = block_base(keys, self.vptr, nc, np.arange(nc), np.arange(nc))
        self.agg = agg
        self.n = nc
        self.data = np.zeros(9 * len(self.vcols))
        self.kind = np.zeros(nc, np.int8)
        self.normal = np.zeros((nc, 3))
        self.r = np.zeros(3 * nc)
        self.x = np.zeros(3 * nc)
        self.work = np.zeros(3 * nc)


class Multigrid:
    """Aggregation V-cycle for A_f on a fixed vertex-block pattern; see the module docstring.

    ``coarse_max``: coarsen until the coarsest level has at most this many
    vertices (it is solved by sparse Cholesky)."""

    def __init__(self, pattern, coarse_max: int = 400, max_levels: int = 6):
        self.pattern = pattern
        self.levels: list[_Level] = []
        vptr, vcols, n = pattern.vptr, pattern.vcols, pattern.n
        while n > coarse_max and len(self.levels) < max_levels - 1:
            lv = _Level(vptr, vcols, n)
            if lv.n >= n:  # no coarsening possible
                break
            self.levels.append(lv)
            vptr, vcols, n = lv.vptr, lv.vcols, lv.n
        self.fine_work = np.zeros(3 * pattern.n)
        self._lu = None
        self._ops = []
        self._rho = None
        self.omega = []
        if self.levels:
            c = self.levels[-1]
            self._chol = SparseCholesky(c.indptr, c.indices, 3 * c.n)

    @property
    def sizes(self) -> list[int]:
        return [self.pattern.n] + [lv.n for lv in self.levels]

    def update(self, data, kind, normal) -> None:
        """Numerical setup for the current matrix and constraints (every step):
        Galerkin operators, smoother inverses and damping, coarsest Cholesky."""
        p = self.pattern
        ops = [[p.vptr, p.vcols, data, kind, normal,
                filtered_diag_inverse(data, p.diag_base, p.rowlen, kind, normal)]]
        rowlen = p.rowlen
        for lv in self.levels:
            vp, vc, d, kd, nm, _ = ops[-1]
            galerkin_blocks(vp, vc, rowlen, d, kd, nm, lv.agg, lv.cmap, lv.rowlen, lv.diag, lv.data)
            ops.append([lv.vptr, lv.vcols, lv.data, lv.kind, lv.normal,
                        filtered_diag_inverse(lv.data, lv.diag, lv.rowlen, lv.kind, lv.normal)])
            rowlen = lv.rowlen
        self._ops = ops
        first = self._rho is None
        if first:
            rng = np.random.default_rng(0)
            self._eigv = [rng.standard_normal(3 * (len(ops[l][0]) - 1)) for l in range(len(self.levels))]  # noqa: E741
            self._rho = [0.0] * len(self._eigv)
        self.estimate_rho(10 if first else 1)
        if self.levels:
            c = self.levels[-1]
            self._lu = None
            if not self._chol.factor(c.data):  # not SPD (exact Hessian under compression): sparse LU
                Ac = sp.csr_matrix((c.data, c.indices, c.indptr), shape=(3 * c.n, 3 * c.n)).tocsc()
                self._lu = spla.splu(Ac)

    def estimate_rho(self, iterations: int) -> None:
        """Power iterations for rho(D^-1 A) on the smoothed levels; sets the
        damping omega_l = OMEGA / rho_l."""
        for l, v in enumerate(self._eigv):  # noqa: E741
            y = np.empty_like(v)
            for _ in range(iterations):
                self._rho[l] = power_step(*self._ops[l], v, y)
        self.omega = [OMEGA / max(r, 1e-12) for r in self._rho]

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out = V(1,1)-cycle applied to r (approximately A_f^-1 r)."""
        ops = self._ops
        if not self.levels:
            out[:] = np.einsum("iab,ib->ia", ops[0][5], r.reshape(-1, 3)).ravel()  # block Jacobi
            return out
        vecs = [(r, out, self.fine_work)] + [(lv.r, lv.x, lv.work) for lv in self.levels]
        L = len(self.levels)
        for l in range(L):  # noqa: E741
            rr, xx, _ = vecs[l]
            smooth_down(*ops[l], self.omega[l], rr, xx, self.levels[l].agg, vecs[l + 1][0])
        c = self.levels[-1]
        if self._lu is None:
            self._chol.solve(c.r, c.x)
        else:
            c.x[:] = self._lu.solve(c.r)
        for l in range(L - 1, -1, -1):  # noqa: E741
            rr, xx, ww = vecs[l]
            smooth_up(*ops[l], self.omega[l], rr, xx, self.levels[l].agg, vecs[l + 1][1], ww)
        return out
