"""Aggregation multigrid preconditioner for the filtered resolvent system (seed eq 7).

The CG of :mod:`mpsflow.shell.integrator` solves ``A dv = b`` on the free
subspace of the Baraff-Witkin filter S, i.e. the SPD system

    A_f = S A S + (I - S),         A = M + tau dL/dv + tau^2 dK/du.

Block-Jacobi needs ~sqrt(tau^2 k / m) more iterations as the membrane gets
stiffer (cloth: ~90 at 2 000 vertices, ~270 at 10 000). This module builds a
multigrid V-cycle for A_f:

* **setup, once per mesh** (the sparsity never changes): vertices are grouped
  into aggregates (pyamg ``standard_aggregation`` on the triangle-edge graph of
  the fine level, on the coarse block pattern below it); the prolongation is
  piecewise constant per aggregate and component, P = Agg (x) I3 (unsmoothed
  aggregation, the three translations as near-null space). The block patterns of
  A_f P (fine rows, aggregate columns) and of A_c = P^T A_f P, and each block's
  slot in them, are precomputed.
* **every step** (exact, nothing stale), all 3x3-block (BSR) arrays: one
  row-parallel pass over the fine blocks writes the filtered matrix A_f
  explicitly, the inverses of its diagonal blocks and A_f P; the Galerkin operator
  is then a gather of the A_f P rows over each aggregate's members; the coarsest
  level (a few hundred vertices) is factorised by a numba sparse Cholesky with
  dense 3x3 blocks whose ordering and symbolic factorisation are done once.
* **apply** (:func:`vcycle`, one numba call; the whole PCG loop is one numba call
  too): symmetric V(1,1) cycle, damped block-Jacobi smoothing with
  omega = (4/3) / rho(D^-1 A) per level (rho by power iteration, warm-started
  from the previous step's vector, one iteration per step after ten at the
  first); symmetric and positive definite while omega rho < 2, so it is a valid
  CG preconditioner, and the filter stays exact because level 0 uses A_f itself.
  The post-smoother's residual r - A_f (x + P x_c) is the pre-smoother's minus
  (A_f P) x_c, so a cycle costs one fine product plus one with A_f P (about a
  third of the blocks).
  (A fixed omega = 0.7 is not enough: rho = 2.1 at 2 000 cloth vertices but 3.2
  at 10 000, where omega = 0.7 makes the preconditioner indefinite.)
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit, prange

from .assemble import block_index, block_pattern

OMEGA = 4.0 / 3.0  # smoother damping omega = OMEGA / rho(D^-1 A) on every level


# ----------------------------------------------------------- numba kernels
@njit(cache=True, inline="always")
def _project_block(kind, normal, a, b, data, k, out):
    """out[9k:9k+9] = S_a A_ab S_b (+ (I - S_a) if a == b): block k = (a, b) of the
    filtered matrix A_f = S A S + (I - S) (S_i = I free, 0 fixed, I - n n^T contact)."""
    for t in range(9):
        out[9 * k + t] = data[9 * k + t]
    ka = kind[a]
    kb = kind[b]
    if ka == 1 or kb == 1:
        for t in range(9):
            out[9 * k + t] = 0.0
    else:
        if ka == 2:  # left: B <- (I - n n^T) B
            n0, n1, n2 = normal[a, 0], normal[a, 1], normal[a, 2]
            for c in range(3):
                d = n0 * out[9 * k + c] + n1 * out[9 * k + 3 + c] + n2 * out[9 * k + 6 + c]
                out[9 * k + c] -= d * n0
                out[9 * k + 3 + c] -= d * n1
                out[9 * k + 6 + c] -= d * n2
        if kb == 2:  # right: B <- B (I - n n^T)
            n0, n1, n2 = normal[b, 0], normal[b, 1], normal[b, 2]
            for r in range(3):
                d = out[9 * k + 3 * r] * n0 + out[9 * k + 3 * r + 1] * n1 + out[9 * k + 3 * r + 2] * n2
                out[9 * k + 3 * r] -= d * n0
                out[9 * k + 3 * r + 1] -= d * n1
                out[9 * k + 3 * r + 2] -= d * n2
    if a == b and ka != 0:  # + (I - S_a): I for fixed vertices, n n^T for contact
        for r in range(3):
            for c in range(3):
                if ka == 1:
                    out[9 * k + 3 * r + c] += 1.0 if r == c else 0.0
                else:
                    out[9 * k + 3 * r + c] += normal[a, r] * normal[a, c]


@njit(cache=True, inline="always")
def _inv3_spd(B, o, Dinv, i):
    """Dinv[i] = the inverse of the 3x3 block stored row-major at B[o:o+9] (by cofactors); a
    diagonal fallback if det <= 0 (the block-Jacobi inverse of the smoother and of the PCG)."""
    a, b, c_, d, e, f, g, h, kk = B[o], B[o + 1], B[o + 2], B[o + 3], B[o + 4], B[o + 5], B[o + 6], B[o + 7], \
        B[o + 8]
    det = a * (e * kk - f * h) - b * (d * kk - f * g) + c_ * (d * h - e * g)
    if det <= 0.0 or not np.isfinite(det):
        for r in range(3):
            for c in range(3):
                Dinv[i, r, c] = 0.0
            br = B[o + 4 * r]
            Dinv[i, r, r] = 1.0 / br if br > 0 else 1.0
        return
    inv = 1.0 / det
    Dinv[i, 0, 0] = (e * kk - f * h) * inv
    Dinv[i, 0, 1] = (c_ * h - b * kk) * inv
    Dinv[i, 0, 2] = (b * f - c_ * e) * inv
    Dinv[i, 1, 0] = (f * g - d * kk) * inv
    Dinv[i, 1, 1] = (a * kk - c_ * g) * inv
    Dinv[i, 1, 2] = (c_ * d - a * f) * inv
    Dinv[i, 2, 0] = (d * h - e * g) * inv
    Dinv[i, 2, 1] = (b * g - a * h) * inv
    Dinv[i, 2, 2] = (a * e - b * d) * inv


@njit(cache=True, parallel=True)
def filtered_operator(vptr, vcols, data, kind, normal, filtered, diag, Af, Dinv, ap_ptr, ap_src_ptr, ap_src, ap_data):
    """Row by row: the filtered matrix A_f = S A S + (I - S) into ``Af`` (only if
    ``filtered``; otherwise A_f = A = ``data``), the inverses ``Dinv`` of its 3x3
    diagonal blocks, and A_f P for the piecewise-constant prolongation P = Agg (x) I3:
    block m = (a, J) of A_f P is the sum of the blocks A_f(a, b), b in aggregate J
    (their indices ap_src[ap_src_ptr[m]:ap_src_ptr[m+1]])."""
    for a in prange(vptr.shape[0] - 1):
        for m in range(ap_ptr[a], ap_ptr[a + 1]):
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0  # block sum in registers
            for q in range(ap_src_ptr[m], ap_src_ptr[m + 1]):
                k = ap_src[q]
                if filtered:
                    if kind[a] != 0 or kind[vcols[k]] != 0:
                        _project_block(kind, normal, a, vcols[k], data, k, Af)
                    else:
                        for t in range(9):
                            Af[9 * k + t] = data[9 * k + t]
                b = 9 * k
                s0 += Af[b]
                s1 += Af[b + 1]
                s2 += Af[b + 2]
                s3 += Af[b + 3]
                s4 += Af[b + 4]
                s5 += Af[b + 5]
                s6 += Af[b + 6]
                s7 += Af[b + 7]
                s8 += Af[b + 8]
            b = 9 * m
            ap_data[b] = s0
            ap_data[b + 1] = s1
            ap_data[b + 2] = s2
            ap_data[b + 3] = s3
            ap_data[b + 4] = s4
            ap_data[b + 5] = s5
            ap_data[b + 6] = s6
            ap_data[b + 7] = s7
            ap_data[b + 8] = s8
        _inv3_spd(Af, 9 * diag[a], Dinv, a)


@njit(cache=True, parallel=True)
def galerkin_gather(cvptr, agg_ptr, agg_members, ap_ptr, ap_data, ap_cmap, cdata):
    """Coarse operator A_c = P^T (A_f P): coarse row I is the sum of the rows a of
    A_f P over the aggregate's members (``ap_cmap[m]``: coarse block of A_f P block m)."""
    for I in prange(agg_ptr.shape[0] - 1):
        for k in range(cvptr[I], cvptr[I + 1]):
            for t in range(9):
                cdata[9 * k + t] = 0.0
        for q in range(agg_ptr[I], agg_ptr[I + 1]):
            a = agg_members[q]
            for m in range(ap_ptr[a], ap_ptr[a + 1]):
                cb = ap_cmap[m]
                for t in range(9):
                    cdata[9 * cb + t] += ap_data[9 * m + t]


@njit(cache=True, inline="always")
def block_row(vptr, vcols, data, x, a):
    """Row block a of the BSR product data x: (s0, s1, s2)."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for k in range(vptr[a], vptr[a + 1]):
        b = 3 * vcols[k]
        x0 = x[b]
        x1 = x[b + 1]
        x2 = x[b + 2]
        q = 9 * k
        s0 += data[q] * x0 + data[q + 1] * x1 + data[q + 2] * x2
        s1 += data[q + 3] * x0 + data[q + 4] * x1 + data[q + 5] * x2
        s2 += data[q + 6] * x0 + data[q + 7] * x1 + data[q + 8] * x2
    return s0, s1, s2


@njit(cache=True, parallel=True)
def bsr_matvec(vptr, vcols, data, x, out):
    """out = A x for the 3x3-block BSR matrix (vptr, vcols, data)."""
    for a in prange(vptr.shape[0] - 1):
        s0, s1, s2 = block_row(vptr, vcols, data, x, a)
        out[3 * a] = s0
        out[3 * a + 1] = s1
        out[3 * a + 2] = s2


@njit(cache=True)
def presmooth(Dinv, omega, r, x):
    """Pre-smoothing from x = 0: x = omega D^-1 r."""
    for i in range(Dinv.shape[0]):
        r0, r1, r2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
        for a in range(3):
            x[3 * i + a] = omega * (Dinv[i, a, 0] * r0 + Dinv[i, a, 1] * r1 + Dinv[i, a, 2] * r2)


@njit(cache=True, parallel=True)
def residual_restrict(vptr, vcols, Af, r, x, w, agg_ptr, agg_members, rc):
    """w = r - A_f x (kept for the post-smoother) and its restriction rc = P^T w,
    aggregate by aggregate."""
    for I in prange(agg_ptr.shape[0] - 1):
        c0 = 0.0
        c1 = 0.0
        c2 = 0.0
        for q in range(agg_ptr[I], agg_ptr[I + 1]):
            a = agg_members[q]
            s0, s1, s2 = block_row(vptr, vcols, Af, x, a)
            w0 = r[3 * a] - s0
            w1 = r[3 * a + 1] - s1
            w2 = r[3 * a + 2] - s2
            w[3 * a] = w0
            w[3 * a + 1] = w1
            w[3 * a + 2] = w2
            c0 += w0
            c1 += w1
            c2 += w2
        rc[3 * I] = c0
        rc[3 * I + 1] = c1
        rc[3 * I + 2] = c2


@njit(cache=True, parallel=True)
def prolong_postsmooth(ap_ptr, ap_cols, ap_data, agg, Dinv, omega, xc, x, w):
    """Coarse correction and post-smoothing, row by row: x += P xc, the residual
    w <- w - (A_f P) xc (= r - A_f x, without another fine product), x += omega D^-1 w."""
    for a in prange(Dinv.shape[0]):
        s0, s1, s2 = block_row(ap_ptr, ap_cols, ap_data, xc, a)
        w0 = w[3 * a] - s0
        w1 = w[3 * a + 1] - s1
        w2 = w[3 * a + 2] - s2
        ia = 3 * agg[a]
        for t in range(3):
            x[3 * a + t] += xc[ia + t] + omega * (Dinv[a, t, 0] * w0 + Dinv[a, t, 1] * w1 + Dinv[a, t, 2] * w2)


@njit(cache=True)
def block_cholesky_numeric(lp, li, rp, rcol, rpos, amap, adata, Lx, W):
    """Left-looking sparse Cholesky L L^T = A_p with 3x3 blocks into the precomputed
    block pattern (lp, li) of L (block columns, diagonal first, rows ascending).
    Row j of L has the blocks L_jk (k = rcol[e] < j) at positions rpos[e],
    e in rp[j]..rp[j+1]; ``amap`` places the blocks of the lower triangle of the
    BSR data (-1: skip). The diagonal slot of column j keeps L_jj^-1 (lower
    triangular). Returns False if a pivot is not positive."""
    Lx[:, :, :] = 0.0
    for t in range(amap.shape[0]):
        m = amap[t]
        if m >= 0:
            for r in range(3):
                for c in range(3):
                    Lx[m, r, c] += adata[9 * t + 3 * r + c]
    ok = True
    for j in range(lp.shape[0] - 1):
        for p in range(lp[j], lp[j + 1]):
            W[li[p]] = Lx[p]
        for e in range(rp[j], rp[j + 1]):
            pos = rpos[e]
            L = Lx[pos]  # L_jk
            m00, m01, m02 = L[0, 0], L[0, 1], L[0, 2]
            m10, m11, m12 = L[1, 0], L[1, 1], L[1, 2]
            m20, m21, m22 = L[2, 0], L[2, 1], L[2, 2]
            for q in range(pos, lp[rcol[e] + 1]):  # block rows >= j of column k: W_i -= L_ik L_jk^T
                Wi = W[li[q]]
                Lq = Lx[q]
                for r in range(3):
                    a0, a1, a2 = Lq[r, 0], Lq[r, 1], Lq[r, 2]
                    Wi[r, 0] -= a0 * m00 + a1 * m01 + a2 * m02
                    Wi[r, 1] -= a0 * m10 + a1 * m11 + a2 * m12
                    Wi[r, 2] -= a0 * m20 + a1 * m21 + a2 * m22
        # L_jj = chol(W_j) (lower), stored as its inverse
        D = W[j]
        l00 = D[0, 0]
        if not l00 > 0.0:
            ok = False
            l00 = 1e-300
        l00 = np.sqrt(l00)
        l10 = D[1, 0] / l00
        l20 = D[2, 0] / l00
        l11 = D[1, 1] - l10 * l10
        if not l11 > 0.0:
            ok = False
            l11 = 1e-300
        l11 = np.sqrt(l11)
        l21 = (D[2, 1] - l20 * l10) / l11
        l22 = D[2, 2] - l20 * l20 - l21 * l21
        if not l22 > 0.0:
            ok = False
            l22 = 1e-300
        l22 = np.sqrt(l22)
        i00 = 1.0 / l00
        i11 = 1.0 / l11
        i22 = 1.0 / l22
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = -(l20 * i00 + l21 * i10) * i22
        Li = Lx[lp[j]]
        Li[0, 0] = i00
        Li[0, 1] = 0.0
        Li[0, 2] = 0.0
        Li[1, 0] = i10
        Li[1, 1] = i11
        Li[1, 2] = 0.0
        Li[2, 0] = i20
        Li[2, 1] = i21
        Li[2, 2] = i22
        for p in range(lp[j] + 1, lp[j + 1]):  # L_ij = W_i L_jj^-T
            Wi = W[li[p]]
            for r in range(3):
                w0, w1, w2 = Wi[r, 0], Wi[r, 1], Wi[r, 2]
                Lx[p, r, 0] = w0 * i00
                Lx[p, r, 1] = w0 * i10 + w1 * i11
                Lx[p, r, 2] = w0 * i20 + w1 * i21 + w2 * i22
    return ok


@njit(cache=True)
def block_cholesky_solve(lp, li, Lx, perm, b, x, y):
    """x = A^-1 b from L L^T = A_p (3x3 blocks), A_p = A[perm][:, perm] by vertices."""
    n = lp.shape[0] - 1
    for j in range(n):
        for r in range(3):
            y[3 * j + r] = b[3 * perm[j] + r]
    for j in range(n):  # L y = b
        Li = Lx[lp[j]]
        y0, y1, y2 = y[3 * j], y[3 * j + 1], y[3 * j + 2]
        z0 = Li[0, 0] * y0
        z1 = Li[1, 0] * y0 + Li[1, 1] * y1
        z2 = Li[2, 0] * y0 + Li[2, 1] * y1 + Li[2, 2] * y2
        y[3 * j] = z0
        y[3 * j + 1] = z1
        y[3 * j + 2] = z2
        for p in range(lp[j] + 1, lp[j + 1]):
            i = 3 * li[p]
            for r in range(3):
                y[i + r] -= Lx[p, r, 0] * z0 + Lx[p, r, 1] * z1 + Lx[p, r, 2] * z2
    for j in range(n - 1, -1, -1):  # L^T x = y
        s0, s1, s2 = y[3 * j], y[3 * j + 1], y[3 * j + 2]
        for p in range(lp[j] + 1, lp[j + 1]):
            i = 3 * li[p]
            y0, y1, y2 = y[i], y[i + 1], y[i + 2]
            s0 -= Lx[p, 0, 0] * y0 + Lx[p, 1, 0] * y1 + Lx[p, 2, 0] * y2
            s1 -= Lx[p, 0, 1] * y0 + Lx[p, 1, 1] * y1 + Lx[p, 2, 1] * y2
            s2 -= Lx[p, 0, 2] * y0 + Lx[p, 1, 2] * y1 + Lx[p, 2, 2] * y2
        Li = Lx[lp[j]]
        y[3 * j] = Li[0, 0] * s0 + Li[1, 0] * s1 + Li[2, 0] * s2
        y[3 * j + 1] = Li[1, 1] * s1 + Li[2, 1] * s2
        y[3 * j + 2] = Li[2, 2] * s2
    for j in range(n):
        for r in range(3):
            x[3 * perm[j] + r] = y[3 * j + r]


class SparseCholesky:
    """Cholesky factorisation of an SPD matrix with a fixed 3x3-block BSR pattern
    (vptr, vcols; n block rows): vertex ordering (SuperLU's minimum degree on the
    block graph) and block symbolic factorisation once, numeric factorisation
    (dense 3x3 block operations) and solves in numba."""

    def __init__(self, vptr, vcols, n):
        vptr = np.asarray(vptr, np.int64)
        vcols = np.asarray(vcols, np.int64)
        rows = np.repeat(np.arange(n), np.diff(vptr))
        m = sp.csr_matrix((np.ones(len(vcols)), vcols, vptr), shape=(n, n))
        m = m + sp.identity(n) * (np.diff(vptr).max() + 1.0)
        perm_c = spla.splu(m.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True)).perm_c
        perm = np.argsort(perm_c)  # new index k <- old index perm[k]
        pinv = np.empty(n, np.int64)
        pinv[perm] = np.arange(n)
        ni, nj = pinv[rows], pinv[vcols]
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
        # row lists of the strictly lower blocks
        colof = np.repeat(np.arange(n), counts)
        off = np.ones(lp[-1], bool)
        off[lp[:-1]] = False
        pos = np.nonzero(off)[0]
        order = np.lexsort((colof[pos], li[pos]))
        pos = pos[order]
        self.rpos = pos.astype(np.int64)
        self.rcol = colof[pos].astype(np.int64)
        self.rp = np.concatenate([[0], np.cumsum(np.bincount(li[pos], minlength=n))]).astype(np.int64)
        # placement of the lower-triangle blocks of A_p (block row ni >= column nj)
        amap = np.full(len(vcols), -1, np.int64)
        keep = ni >= nj
        key_L = colof * n + li  # column-major keys of L blocks, ascending within columns
        amap[np.nonzero(keep)[0]] = np.searchsorted(key_L, nj[keep] * n + ni[keep])
        self.lp, self.li, self.amap, self.perm = lp, li, amap, perm.astype(np.int64)
        self.Lx = np.zeros((lp[-1], 3, 3))
        self.W = np.zeros((n, 3, 3))
        self.y = np.zeros(3 * n)
        self.n = n

    def factor(self, data) -> bool:
        return block_cholesky_numeric(self.lp, self.li, self.rp, self.rcol, self.rpos, self.amap, data, self.Lx,
                                      self.W)

    def solve(self, b, x) -> np.ndarray:
        block_cholesky_solve(self.lp, self.li, self.Lx, self.perm, b, x, self.y)
        return x


@njit(cache=True)
def power_step(vptr, vcols, Af, Dinv, v, y):
    """One power iteration for rho(D^-1 A_f): y = D^-1 A_f v, v <- y / |y|;
    returns |y| / |v| (v on entry)."""
    bsr_matvec(vptr, vcols, Af, v, y)
    nv = 0.0
    ny = 0.0
    for i in range(Dinv.shape[0]):
        o0, o1, o2 = y[3 * i], y[3 * i + 1], y[3 * i + 2]
        for a in range(3):
            y[3 * i + a] = Dinv[i, a, 0] * o0 + Dinv[i, a, 1] * o1 + Dinv[i, a, 2] * o2
    for i in range(v.shape[0]):
        nv += v[i] * v[i]
        ny += y[i] * y[i]
    if ny == 0.0 or nv == 0.0:
        return 0.0
    sc = 1.0 / np.sqrt(ny)
    for i in range(v.shape[0]):
        v[i] = y[i] * sc
    return np.sqrt(ny / nv)


@njit(cache=True)
def vcycle(r, out, vp, vc, A, Dinv, omega, agg_ptr, agg_mem, agg, ap_ptr, ap_cols, ap_data, rs, xs, ws,
           lp, li, Lx, perm, y, dense, Ainv):
    """out = symmetric V(1,1) cycle applied to r. Per smoothed level l (tuples):
    pattern (vp, vc), operator A (A_f on level 0), Dinv, omega; aggregation
    (agg_ptr, agg_mem, agg) and A_f P (ap_ptr, ap_cols, ap_data) to level l+1, whose
    residual / correction vectors are rs[l] / xs[l]; ws[l] the level's residual.
    Coarsest level: block Cholesky (lp, li, Lx, perm, y), or the dense inverse
    ``Ainv`` if ``dense`` (its Cholesky failed)."""
    L = len(vp)
    for l in range(L):  # noqa: E741
        rr = r if l == 0 else rs[l - 1]
        xx = out if l == 0 else xs[l - 1]
        presmooth(Dinv[l], omega[l], rr, xx)
        residual_restrict(vp[l], vc[l], A[l], rr, xx, ws[l], agg_ptr[l], agg_mem[l], rs[l])
    rc = rs[L - 1]
    xc = xs[L - 1]
    if dense:
        for i in range(xc.shape[0]):
            t = 0.0
            for j in range(xc.shape[0]):
                t += Ainv[i, j] * rc[j]
            xc[i] = t
    else:
        block_cholesky_solve(lp, li, Lx, perm, rc, xc, y)
    for l in range(L - 1, -1, -1):  # noqa: E741
        xx = out if l == 0 else xs[l - 1]
        prolong_postsmooth(ap_ptr[l], ap_cols[l], ap_data[l], agg[l], Dinv[l], omega[l], xs[l], xx, ws[l])


# ----------------------------------------------------------- hierarchy
class _Level:
    """One coarse level: aggregation of the finer level's vertices, the block
    pattern of A_f P (fine rows, coarse columns) and that of the Galerkin operator
    A_c = P^T A_f P, with the slot maps between them."""

    def __init__(self, vptr, vcols, n_fine, graph=None):
        from pyamg.aggregation import standard_aggregation

        G = graph if graph is not None else sp.csr_matrix((np.ones(len(vcols)), vcols, vptr), shape=(n_fine, n_fine))
        Agg = standard_aggregation(G)[0].tocsr()
        agg = np.full(n_fine, -1, np.int64)
        rows = np.repeat(np.arange(n_fine), np.diff(Agg.indptr))
        agg[rows] = Agg.indices
        lone = agg < 0  # isolated vertices: own aggregate
        nc = Agg.shape[1]
        agg[lone] = nc + np.arange(lone.sum())
        nc += int(lone.sum())
        arow = np.repeat(np.arange(n_fine), np.diff(vptr))
        ca = agg[vcols]
        # A_f P: block (a, agg[b]) per fine block (a, b)
        apkeys, self.ap_ptr, self.ap_cols = block_pattern(n_fine, arow, ca)  # (diagonal (a, a) unused)
        keep = np.isin(apkeys, arow * n_fine + ca)
        apkeys = apkeys[keep]
        self.ap_ptr = np.concatenate([[0], np.cumsum(np.bincount(apkeys // n_fine, minlength=n_fine))]).astype(np.int64)
        self.ap_cols = (apkeys % n_fine).astype(np.int64)
        ap_slot = block_index(apkeys, n_fine, arow, ca)  # A_f P block of each fine block
        self.ap_src = np.argsort(ap_slot, kind="stable").astype(np.int64)
        self.ap_src_ptr = np.concatenate([[0], np.cumsum(np.bincount(ap_slot, minlength=len(apkeys)))]).astype(np.int64)
        # A_c: block (agg[a], J) per A_f P block (a, J)
        aprow = np.repeat(np.arange(n_fine), np.diff(self.ap_ptr))
        keys, self.vptr, self.vcols = block_pattern(nc, agg[aprow], self.ap_cols)
        self.ap_cmap = block_index(keys, nc, agg[aprow], self.ap_cols)
        self.diag = block_index(keys, nc, np.arange(nc), np.arange(nc))
        order = np.argsort(agg, kind="stable")
        self.agg_members = order.astype(np.int64)
        self.agg_ptr = np.concatenate([[0], np.cumsum(np.bincount(agg, minlength=nc))]).astype(np.int64)
        self.agg = agg
        self.n = nc
        self.ap_data = np.zeros(9 * len(self.ap_cols))
        self.data = np.zeros(9 * len(self.vcols))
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
            lv = _Level(vptr, vcols, n, self._graph(pattern) if not self.levels else None)
            if lv.n >= n:  # no coarsening possible
                break
            self.levels.append(lv)
            vptr, vcols, n = lv.vptr, lv.vcols, lv.n
        self.Af = np.zeros(pattern.nnz)  # filtered fine matrix S A S + (I - S)
        self.Dinv = [np.zeros((pattern.n, 3, 3))] + [np.zeros((lv.n, 3, 3)) for lv in self.levels[:-1]]
        self.fine_work = np.zeros(3 * pattern.n)
        self._rho = None
        self.omega = np.ones(len(self.levels))
        self._dense = False
        self._Ainv = np.zeros((0, 0))
        if self.levels:
            c = self.levels[-1]
            self._chol = SparseCholesky(c.vptr, c.vcols, c.n)
            self._pack()

    def _pack(self) -> None:
        """Per-level tuples of the arrays for :func:`vcycle` (all updated in place)."""
        pats = self._patterns()
        lv = self.levels
        works = [self.fine_work] + [v.work for v in lv[:-1]]
        self._h = tuple(tuple(a) for a in (
            [pt[0] for pt in pats], [pt[1] for pt in pats], [pt[2] for pt in pats], self.Dinv)) + (self.omega,) + \
            tuple(tuple(a) for a in ([v.agg_ptr for v in lv], [v.agg_members for v in lv], [v.agg for v in lv],
                                     [v.ap_ptr for v in lv], [v.ap_cols for v in lv], [v.ap_data for v in lv],
                                     [v.r for v in lv], [v.x for v in lv], works))

    def hierarchy(self) -> tuple:
        """The arguments of :func:`vcycle` after r, out."""
        ch = self._chol
        return self._h + (ch.lp, ch.li, ch.Lx, ch.perm, ch.y, self._dense, self._Ainv)

    @staticmethod
    def _graph(pattern):
        """Vertex graph aggregated on the fine level: the triangle edges (the matrix
        pattern also links the hinges' opposite vertices, which makes larger, poorer
        aggregates: cloth_hanging 180 aggregates and 9.8 CG iterations at 2 025
        vertices, 234 and 8.4 on the edges)."""
        if pattern.tris is None:
            return None
        t = pattern.tris
        a = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
        b = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
        G = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(pattern.n, pattern.n))
        G.data[:] = 1.0
        return G

    @property
    def sizes(self) -> list[int]:
        return [self.pattern.n] + [lv.n for lv in self.levels]

    def _patterns(self):
        """(vptr, vcols, A_f data, diagonal block indices) of the smoothed levels."""
        if getattr(self, "_pats", None) is None:
            p = self.pattern
            self._pats = [(p.vptr, p.vcols, self.Af, p.diag_base // 9)]
            for lv in self.levels[:-1]:
                self._pats.append((lv.vptr, lv.vcols, lv.data, lv.diag))
        return self._pats

    def update(self, data, kind, normal) -> None:
        """Numerical setup for the current matrix and constraints (every step):
        filtered fine matrix, Galerkin operators, smoother inverses and damping,
        coarsest Cholesky."""
        pats = self._patterns()
        for l, lv in enumerate(self.levels):  # noqa: E741
            vp, vc, Af, dg = pats[l]
            if l == 0:
                filtered_operator(vp, vc, data, kind, normal, True, dg, Af, self.Dinv[0], lv.ap_ptr, lv.ap_src_ptr,
                                  lv.ap_src, lv.ap_data)
            else:
                filtered_operator(vp, vc, Af, kind[:0], normal[:0], False, dg, Af, self.Dinv[l], lv.ap_ptr,
                                  lv.ap_src_ptr, lv.ap_src, lv.ap_data)
            galerkin_gather(lv.vptr, lv.agg_ptr, lv.agg_members, lv.ap_ptr, lv.ap_data, lv.ap_cmap, lv.data)
        first = self._rho is None
        if first:
            rng = np.random.default_rng(0)
            self._eigv = [rng.standard_normal(3 * (len(pt[0]) - 1)) for pt in pats]
            self._rho = [0.0] * len(self._eigv)
        self.estimate_rho(10 if first else 1)
        if self.levels:
            c = self.levels[-1]
            self._dense = not self._chol.factor(c.data)
            if self._dense:  # not SPD (exact Hessian under compression): dense inverse of the coarse matrix
                Ac = sp.bsr_matrix((c.data.reshape(-1, 3, 3), c.vcols, c.vptr), shape=(3 * c.n, 3 * c.n))
                self._Ainv = np.linalg.inv(Ac.toarray())

    def estimate_rho(self, iterations: int) -> None:
        """Power iterations for rho(D^-1 A) on the smoothed levels; sets the
        damping omega_l = OMEGA / rho_l."""
        pats = self._patterns()
        for l, v in enumerate(self._eigv):  # noqa: E741
            vp, vc, Af, _ = pats[l]
            y = np.empty_like(v)
            for _ in range(iterations):
                self._rho[l] = power_step(vp, vc, Af, self.Dinv[l], v, y)
        self.omega[:] = [OMEGA / max(r, 1e-12) for r in self._rho]

    def apply(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out = V(1,1)-cycle applied to r (approximately A_f^-1 r)."""
        if not self.levels:
            raise ValueError("no coarse level (mesh below coarse_max): use block-Jacobi PCG")
        vcycle(r, out, *self.hierarchy())
        return out
