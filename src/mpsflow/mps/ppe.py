"""Pressure Poisson equation (seed eq 41) on particles, assembled in compiled code, and its solver.

Seed eq 41 with the Laplacian model (eq 18), multiplied by -tau^2 so that the
matrix is symmetric positive definite, and with the compressibility term
(Ikeda et al. 2001) on the diagonal:

    tau^2 (2d/(lambda n0)) sum_j w_ij (P_i - P_j) + alpha rho0 P_i = rho0 - Rho*_i     (eq 41)

Rho* is the temporary density (source of eq 41); with the number-density
estimate Rho* = rho0 n*/n0 relaxed by gamma the right side is gamma rho0 (n* - n0)/n0.
Unknowns are the non-surface fluid and wall particles; free-surface particles
hold P = 0 (Dirichlet) and dummy particles take no part.
"""
from __future__ import annotations

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..jit import CHUNKS, FASTMATH, ONE, PARALLEL, chunk_count, chunk_range, unsigned
from ..neighbors import distance2, min_image
from .operators import (blocks_apply, blocks_apply_transpose, blocks_column_norms2, blocks_normal_apply,
                        blocks_normal_apply_into, scatter_buffer, weight_r2)


@nb.njit(cache=True, parallel=PARALLEL)
def _row_counts(pos, ptr, end, idx, re, unknown, period):
    """Entries of each unknown's row (its neighbours within re that are unknowns, and the
    diagonal) and how many of them lie left of the diagonal (smaller unknown number). Branch-free
    over the candidates (every distance taken, the tests added as 0 or 1): whether a candidate is
    an unknown within re is a coin toss the branch predictor lost, 3D 100 k 94 -> 60 ms."""
    n, dim = pos.shape
    cnt = np.zeros(n, np.int64)
    low = np.zeros(n, np.int64)
    re2 = re * re
    nc = chunk_count(n)
    for b in nb.prange(nc):  # blocks spread over the particles: the unknowns are not (see chunk_range)
        first, last = chunk_range(b, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            u = unknown[i]
            if u < 0:
                continue
            c = 1
            lo = 0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                uj = unknown[j]
                r2 = distance2(pos, i, j, period)
                keep = (uj >= 0) & (r2 > 0.0) & (r2 < re2)  # as _fill: w(0) = 0, a coincident pair has no entry
                c += keep
                lo += keep & (uj < u)
            cnt[i] = c
            low[i] = lo
    return cnt, low


@nb.njit(cache=True, parallel=PARALLEL)
def _fill(pos, ptr, end, idx, re, unknown, dirichlet, period, coef, diag_add, row_start, low, indices, data, diag_pos,
          anchored):
    """Rows of eq 41's matrix, each as [entries left of the diagonal, diagonal, entries right of
    it] (neighbour order within each part): the multigrid uses them so, without a copy. ``row_start``
    and ``low`` unsigned (the entry positions then need no wraparound test)."""
    n, dim = pos.shape
    nc = chunk_count(n)
    for b in nb.prange(nc):  # spread blocks, as _row_counts
        first, last = chunk_range(b, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            u = unknown[i]
            if u < 0:
                continue
            kl = row_start[u]
            w0 = kl + low[u]
            diag_pos[u] = w0
            indices[w0] = u
            ku = w0 + ONE
            s = 0.0
            anch = False
            for q in range(ptr[i], end[i]):
                j = idx[q]
                uj = unknown[j]
                if uj < 0 and not dirichlet[j]:
                    continue
                r2 = distance2(pos, i, j, period)
                if not r2 < re * re:  # skip the weight's square root beyond re
                    continue
                w = weight_r2(r2, re)
                if w == 0.0:
                    continue
                c = coef * w
                s += c
                if uj >= 0:
                    if uj < u:
                        indices[kl] = uj
                        data[kl] = -c
                        kl += ONE
                    else:
                        indices[ku] = uj
                        data[ku] = -c
                        ku += ONE
                else:
                    anch = True
            data[w0] = s + diag_add
            anchored[u] = anch


@nb.njit(cache=True, parallel=PARALLEL)
def neumann_wall_source(pos, ptr, end, idx, re, unknown, dirichlet, rows, period, coef, rho0_g):
    """Right side of a wall row that makes it the discrete Neumann condition dP/dn = rho0 g.n:
    coef sum_j w_ij rho0 g.(r_i - r_j) over the same neighbours as the row of eq 41's matrix
    (unknowns and free-surface particles), so that the row reads
    coef sum_j w_ij (P_i - P_j - rho0 g.(r_i - r_j)) = 0: P_i is the weighted mean of its
    neighbours' pressures, each carried hydrostatically to r_i. Zero for particles not in ``rows``."""
    n, dim = pos.shape
    out = np.zeros(n)
    for i in nb.prange(n):
        if not rows[i] or unknown[i] < 0:
            continue
        s = 0.0
        for q in range(ptr[i], end[i]):
            j = idx[q]
            if unknown[j] < 0 and not dirichlet[j]:
                continue
            r2 = 0.0
            gd = 0.0
            for a in range(dim):
                d = min_image(pos[j, a] - pos[i, a], period[a])
                r2 += d * d
                gd -= rho0_g[a] * d  # rho0 g.(r_i - r_j)
            if not r2 < re * re:  # skip the weight's square root beyond re
                continue
            w = weight_r2(r2, re)
            if w == 0.0:
                continue
            s += coef * w * gd
        out[i] = s
    return out


def assemble_ppe(pos, ptr, end, idx, re, unknown, dirichlet, period, coef, diag_add, n_unknown):
    """CSR matrix of eq 41's left side over the unknowns (in the order of ``unknown``).

    ``coef`` = tau^2 * 2d/(lambda n0); ``diag_add`` = alpha rho0 (compressibility).
    Returns (matrix, diag_pos, anchored): ``anchored[u]`` tells whether row u has a
    Dirichlet (free-surface) neighbour. Each row is stored as [columns < u, u, columns > u].
    """
    cnt, low = _row_counts(pos, ptr, end, idx, re, unknown, period)
    # unknowns are numbered in particle order, so row u's count is cnt at the u-th unknown particle
    sel = np.flatnonzero(unknown >= 0)
    low = low[sel]
    indptr = np.zeros(n_unknown + 1, np.int64)
    np.cumsum(cnt[sel], out=indptr[1:])
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int32)  # what scipy would convert them to
    data = np.empty(nnz)
    diag_pos = np.empty(n_unknown, np.int64)
    anchored = np.zeros(n_unknown, np.bool_)
    _fill(pos, ptr, end, idx, re, unknown, dirichlet, period, coef, diag_add, unsigned(indptr), unsigned(low), indices,
          data, diag_pos, anchored)
    A = sp.csr_matrix((data, indices, indptr), shape=(n_unknown, n_unknown))
    return A, diag_pos, anchored


@nb.njit(cache=True)
def _reach_from_anchors(indptr, indices, anchored):
    """Rows connected (through the matrix graph) to a row with a Dirichlet neighbour.

    A backward sweep over the rows, each scanned from its last entry, then a forward sweep, each
    row scanned from its first, mark each row at its first marked neighbour (a row stops scanning
    there). The particles are numbered in cell order, so the free surface's anchored rows lie at
    the high numbers and at each row's high columns: at 5 k particles the backward sweep scanned
    4.7 k of 150 k entries, the forward sweep first 114 k. A depth-first search from the rows
    still unmarked that have a marked neighbour, through the unmarked rows, then makes the set
    exact (what the sweeps missed; a floating cluster's rows stay unmarked)."""
    m = anchored.shape[0]
    seen = anchored.copy()
    if not anchored.any():
        return seen
    mu = np.uint64(m)
    for t in range(mu):  # backward, each row from its last entry
        u = mu - ONE - t
        if seen[u]:
            continue
        lo, hi = indptr[u], indptr[u + ONE]
        for j in range(hi - lo):
            if seen[indices[hi - ONE - j]]:
                seen[u] = True
                break
    for u in range(mu):  # forward, each row from its first entry
        if seen[u]:
            continue
        for k in range(indptr[u], indptr[u + ONE]):
            if seen[indices[k]]:
                seen[u] = True
                break
    stack = np.empty(m, np.int64)
    top = 0
    for u in range(m):
        if not seen[u]:
            for k in range(indptr[u], indptr[u + 1]):
                if seen[indices[k]]:
                    stack[top] = u
                    top += 1
                    break
    for q in range(top):
        seen[stack[q]] = True
    while top > 0:
        top -= 1
        u = stack[top]
        for k in range(indptr[u], indptr[u + 1]):
            v = indices[k]
            if not seen[v]:
                seen[v] = True
                stack[top] = v
                top += 1
    return seen


def anchor_floating_clusters(A, diag_pos, anchored, key, anchor_value) -> int:
    """Make the PPE non-singular where a cluster of particles has no free-surface particle.

    Such a cluster's pressure is fixed only up to a constant (the compressibility
    term aside). Each floating cluster is anchored through its particle of lowest
    ``key`` (the least dense one, nearest to a surface) as if that particle had one
    free-surface neighbour: ``anchor_value`` is added to its diagonal. Returns the
    number of clusters anchored.
    """
    reached = _reach_from_anchors(unsigned(A.indptr), unsigned(A.indices), anchored)
    if reached.all():
        return 0
    rest = np.flatnonzero(~reached)
    sub = A[rest][:, rest]
    ncomp, labels = connected_components(sub, directed=False)
    for c in range(ncomp):
        members = rest[labels == c]
        u = members[np.argmin(key[members])]
        A.data[diag_pos[u]] += anchor_value
    return ncomp


@nb.njit(cache=True)
def _matvec_dot(indptr, indices, data, p, q):
    """q = A p (CSR) and return p . q, fused in one pass (fixed summation order)."""
    pq = 0.0
    for i in range(q.shape[0]):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            s += data[k] * p[indices[k]]
        q[i] = s
        pq += p[i] * s
    return pq


@nb.njit(cache=True)
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


# CHUNKS row blocks in RUNS runs of consecutive blocks: see _spread_run
RUNS = 16


@nb.njit(cache=True, inline="always")
def _spread_run(c):
    """The row block that the c-th iteration of a parallel loop over CHUNKS blocks takes: run
    c // (CHUNKS / RUNS), permuted as g -> 5 g mod RUNS, and its (c mod CHUNKS / RUNS)-th block. Eq 41's rows
    are the fluid's long ones first and the walls' short ones last (3D: 95 and ~40 entries), so
    in block order the second thread had a third less to read (3D 100 k product 0.82-0.84x); runs
    of 16 blocks keep the prefetchers' streams long at 5 k (single blocks spread as
    ``chunk_range`` does: 1.16x slower there)."""
    per = CHUNKS // RUNS
    return ((c // per) * 5 % RUNS) * per + c % per


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _matvec_dot_blocks(indptr, indices, data, p, q, part):
    """q = A p (CSR) and part[b] = the sum of p_i q_i over the b-th of CHUNKS fixed row blocks, the
    blocks taken in ``_spread_run`` order (the sums, and their order, the same)."""
    m = q.shape[0]
    for c in nb.prange(CHUNKS):
        b = _spread_run(c)
        lo, hi = (m * b) // CHUNKS, (m * (b + 1)) // CHUNKS
        acc = 0.0
        for i in range(np.uint64(lo), np.uint64(hi)):
            s = 0.0
            for k in range(indptr[i], indptr[i + ONE]):
                s += data[k] * p[indices[k]]
            q[i] = s
            acc += p[i] * s
        part[b] = acc


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _cg_update(y, r, p, q, dinv, a, part):
    """One update of Jacobi-preconditioned CG (eq 41's ``pcg_jacobi``, the real pressure's
    ``_damped_normal_cg``): y += a p, r -= a q, and over each of CHUNKS fixed blocks
    part[c] = (r . z, r . r), z = dinv r (the caller sums the blocks in order: the same answer on
    any thread count)."""
    m = y.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        rz = 0.0
        rr = 0.0
        for j in range(np.uint64(lo), np.uint64(hi)):
            y[j] += a * p[j]
            rj = r[j] - a * q[j]
            r[j] = rj
            rz += rj * (dinv[j] * rj)
            rr += rj * rj
        part[c, 0] = rz
        part[c, 1] = rr


@nb.njit(cache=True, fastmath=FASTMATH)
def _residual_dots(r, dinv):
    """(r . z, r . r) with z = dinv r, summed over the CHUNKS fixed blocks of ``_cg_update`` in
    block order (a CG's start)."""
    m = r.shape[0]
    rz = 0.0
    rr = 0.0
    for c in range(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        a = 0.0
        b = 0.0
        for j in range(np.uint64(lo), np.uint64(hi)):
            a += r[j] * (dinv[j] * r[j])
            b += r[j] * r[j]
        rz += a
        rr += b
    return rz, rr


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _cg_direction(p, r, dinv, beta):
    """p = z + beta p with z = dinv r (Jacobi's preconditioned residual)."""
    m = p.shape[0]
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for j in range(np.uint64(lo), np.uint64(hi)):
            p[j] = dinv[j] * r[j] + beta * p[j]


@nb.njit(cache=True)
def pcg_jacobi(indptr, indices, data, diag_pos, b, x, rtol, maxiter):
    """Conjugate gradients with a Jacobi preconditioner, from the initial guess ``x``.

    Stops when ||b - A x|| <= rtol ||b|| (recursive residual). Returns (iterations,
    final relative residual). The product and the vector updates are parallel loops over
    CHUNKS fixed row blocks whose partial sums are added in block order: the same result on
    any thread count. Three parallel passes an iteration and no set-up, so where eq 41's
    matrix is well conditioned (the state form's compressibility term on its diagonal) it
    is the fastest solve on two cores (``MPSSimulation.preconditioner_for``).
    """
    m = b.shape[0]
    bnorm = np.sqrt(_dot(b, b))
    if bnorm == 0.0:
        x[:] = 0.0
        return 0, 0.0
    inv_d = np.empty(m)
    for i in range(m):
        inv_d[i] = 1.0 / data[diag_pos[i]]
    r = np.empty(m)
    p = np.zeros(m)
    q = np.empty(m)
    part = np.zeros((CHUNKS, 2))
    pq_part = np.zeros(CHUNKS)  # contiguous (a column of part would compile a second product)
    _matvec_dot_blocks(indptr, indices, data, x, q, pq_part)
    for i in range(m):
        r[i] = b[i] - q[i]
    rz, rr = _residual_dots(r, inv_d)
    res = np.sqrt(rr) / bnorm
    beta = 0.0
    it = 0
    while res > rtol and it < maxiter:
        _cg_direction(p, r, inv_d, beta)
        _matvec_dot_blocks(indptr, indices, data, p, q, pq_part)
        pq = 0.0
        for c in range(CHUNKS):
            pq += pq_part[c]
        alpha = rz / pq
        _cg_update(x, r, p, q, inv_d, alpha, part)
        rr = 0.0
        rz_new = 0.0
        for c in range(CHUNKS):
            rz_new += part[c, 0]
            rr += part[c, 1]
        res = np.sqrt(rr) / bnorm
        it += 1
        beta = rz_new / rz
        rz = rz_new
    return it, res


# ---------------------------------------------------------------- Eisenstat-type preconditioners
#
# SSOR (symmetric Gauss-Seidel for omega = 1), DIC and MIC all have the form
#     M = (E + L) E^-1 (E + L^T),   A = L + D + L^T  (L strictly lower, D diagonal),
# and differ only in the diagonal E. With S = E^1/2, K' = I + S^-1 L S^-1 and
# C = D/E - 2, the preconditioned operator is
#     K'^-1 A' K'^-T v = t + K'^-1 (v + C t),   t = K'^-T v,   A' = S^-1 A S^-1,
# (Eisenstat 1981): one backward and one forward sweep, i.e. one pass over the
# matrix per iteration, instead of a product plus two sweeps. CG runs on that
# operator; x is updated in the original space through t, and the true residual
# r = S K' r_hat is checked (half a pass) only when the cheap estimate says done.
# All of it works in the ordering ``perm`` (new row i = old row perm[i]); the true
# residual at the start and the end is computed with A itself, in its own order.


@nb.njit(cache=True)
def _split_row(indptr, indices, data, o, i, iperm, li, lv, ui, uv):
    """Row o of A as row i of P A P^T: its strict lower part to li/lv, its strict upper part to
    ui/uv (scratch rows one entry longer than A's row: the branch-free split writes one entry
    past each part). Returns the upper part's sum (L's i-th column sum)."""
    su = 0.0
    a = 0
    c = 0
    for k in range(indptr[o], indptr[o + 1]):
        # branch-free: lower and upper are a coin toss per entry, a branch mispredicts
        j = iperm[indices[k]]
        v = data[k]
        li[a] = j
        lv[a] = v
        ui[c] = j
        uv[c] = v
        lo = j < i
        up = j > i
        a += lo
        c += up
        su += v * up
    return su


@nb.njit(cache=True)
def _modified_diagonal(i, d, e, lptr, lidx, lval, cs, omega, tau, sigma):
    """E_i of the Eisenstat-type preconditioner (see _eisenstat_setup)."""
    di = d[i]
    if omega > 0.0:
        return di / omega
    ei = di
    for k in range(lptr[i], lptr[i + 1]):
        j = lidx[k]
        l = lval[k]
        ei -= l / e[j] * (l + tau * (cs[j] - l))
    if ei < sigma * di:
        ei = di
    return ei


@nb.njit(cache=True, parallel=PARALLEL)
def _split_fill(indptr, indices, data, diag_pos, perm, iperm, lptr, lidx, lval, uptr, uidx, uval, d, cs):
    """The strict lower and upper rows of P A P^T, the diagonal d and L's column sums cs."""
    m = perm.shape[0]
    longest = 0
    for o in range(m):
        longest = max(longest, indptr[o + 1] - indptr[o])
    nc = min(m, 64)
    for blk in nb.prange(nc):
        li = np.empty(longest + 1, np.int32)
        lv = np.empty(longest + 1)
        ui = np.empty(longest + 1, np.int32)
        uv = np.empty(longest + 1)
        for i in range(blk * m // nc, (blk + 1) * m // nc):
            o = perm[i]
            cs[i] = _split_row(indptr, indices, data, o, i, iperm, li, lv, ui, uv)
            a = lptr[i]
            for q in range(lptr[i + 1] - a):
                lidx[a + q] = li[q]
                lval[a + q] = lv[q]
            c = uptr[i]
            for q in range(uptr[i + 1] - c):
                uidx[c + q] = ui[q]
                uval[c + q] = uv[q]
            d[i] = data[diag_pos[o]]


@nb.njit(cache=True, parallel=PARALLEL)
def _diagonal_domains(bounds, d, e, lptr, lidx, lval, cs, omega, tau, sigma):
    """E over the two domains [bounds[0], bounds[1]) and [bounds[1], bounds[2]), side by side."""
    for blk in nb.prange(2):
        for i in range(bounds[blk], bounds[blk + 1]):
            e[i] = _modified_diagonal(i, d, e, lptr, lidx, lval, cs, omega, tau, sigma)


@nb.njit(cache=True, parallel=PARALLEL)
def _scale_parts(lptr, lidx, lval, uptr, uidx, uval, sinv):
    """Both parts scaled by S^-1 = E^-1/2 on either side."""
    m = sinv.shape[0]
    for i in nb.prange(m):
        si = sinv[i]
        for k in range(lptr[i], lptr[i + 1]):
            lval[k] *= si * sinv[lidx[k]]
        for k in range(uptr[i], uptr[i + 1]):
            uval[k] *= si * sinv[uidx[k]]


@nb.njit(cache=True)
def _eisenstat_setup(indptr, indices, data, diag_pos, perm, bounds, omega, tau, sigma):
    """Everything pcg_eisenstat needs: P A P^T split into strict lower and upper rows (int32
    indices), the diagonal E, and both parts scaled by S^-1 = E^-1/2 on either side.
    ``omega`` > 0: SSOR, E = D/omega; otherwise (M)DIC with relaxation ``tau`` (0: DIC,
    1: MIC), E_i = D_i - sum_j<i (L_ij/E_j) (L_ij + tau (c_j - L_ij)), c_j the j-th column
    sum of L, so that diag(M) = diag(A) (tau = 0) or M 1 = A 1 (tau = 1); where E_i would fall
    below sigma D_i, E_i = D_i. ``bounds`` = (0, b1, b2, m): rows [0, b1) and [b1, b2) are two
    uncoupled domains, done in parallel, rows [b2, m) their separator (see domain_split);
    (0, 0, m, m) is the plain serial recursion. Returns (lptr, lidx, lval, uptr, uidx, uval,
    d, e, sinv).
    """
    m = indptr.shape[0] - 1
    iperm = np.empty(m, np.int64)
    for i in range(m):
        iperm[perm[i]] = i
    lptr = np.empty(m + 1, np.int64)
    uptr = np.empty(m + 1, np.int64)
    lptr[0] = 0
    uptr[0] = 0
    for i in range(m):  # the parts' lengths (a light pass: comparisons only)
        o = perm[i]
        ql = 0
        qu = 0
        for k in range(indptr[o], indptr[o + 1]):
            j = iperm[indices[k]]
            ql += j < i
            qu += j > i
        lptr[i + 1] = lptr[i] + ql
        uptr[i + 1] = uptr[i] + qu
    lidx = np.empty(lptr[m], np.int32)
    lval = np.empty(lptr[m])
    uidx = np.empty(uptr[m], np.int32)
    uval = np.empty(uptr[m])
    d = np.empty(m)
    e = np.empty(m)
    sinv = np.empty(m)
    cs = np.empty(m)
    _split_fill(indptr, indices, data, diag_pos, perm, iperm, lptr, lidx, lval, uptr, uidx, uval, d, cs)
    # the diagonal's recursion: the two domains side by side, then their separator
    _diagonal_domains(bounds, d, e, lptr, lidx, lval, cs, omega, tau, sigma)
    for i in range(bounds[2], m):
        e[i] = _modified_diagonal(i, d, e, lptr, lidx, lval, cs, omega, tau, sigma)
    for i in range(m):
        sinv[i] = 1.0 / np.sqrt(e[i])
    _scale_parts(lptr, lidx, lval, uptr, uidx, uval, sinv)
    return lptr, lidx, lval, uptr, uidx, uval, d, e, sinv


@nb.njit(cache=True)
def _true_residual(indptr, indices, data, b, x, r):
    """r = b - A x; returns ||r||."""
    s2 = 0.0
    for i in range(b.shape[0]):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            s += data[k] * x[indices[k]]
        ri = b[i] - s
        r[i] = ri
        s2 += ri * ri
    return np.sqrt(s2)


@nb.njit(cache=True)
def _backward_row(i, r, p, beta, t, u, c, uptr, uidx, uval):
    """Row i of the backward sweep t = K'^-T p, with p = r + beta p fused in and u = p + C t."""
    pi = r[i] + beta * p[i]
    p[i] = pi
    s = pi
    for k in range(uptr[i], uptr[i + 1]):
        s -= uval[k] * t[uidx[k]]
    t[i] = s
    u[i] = pi + c[i] * s


@nb.njit(cache=True)
def _forward_row(i, u, t, q, p, lptr, lidx, lval):
    """Row i of the forward sweep w = K'^-1 u (in place in u), q = t + w; returns p_i q_i."""
    s = u[i]
    for k in range(lptr[i], lptr[i + 1]):
        s -= lval[k] * u[lidx[k]]
    u[i] = s
    qi = t[i] + s
    q[i] = qi
    return p[i] * qi


@nb.njit(cache=True, parallel=PARALLEL)
def _backward_domains(bounds, r, p, beta, t, u, c, uptr, uidx, uval):
    """The backward sweep over the two domains, side by side (each in reverse order)."""
    for blk in nb.prange(2):
        for i in range(bounds[blk + 1] - 1, bounds[blk] - 1, -1):
            _backward_row(i, r, p, beta, t, u, c, uptr, uidx, uval)


@nb.njit(cache=True, parallel=PARALLEL)
def _forward_domains(bounds, u, t, q, p, lptr, lidx, lval, part):
    """The forward sweep over the two domains, side by side; part[k] = domain k's sum of p q."""
    for blk in nb.prange(2):
        acc = 0.0
        for i in range(bounds[blk], bounds[blk + 1]):
            acc += _forward_row(i, u, t, q, p, lptr, lidx, lval)
        part[blk] = acc


@nb.njit(cache=True)
def pcg_eisenstat(indptr, indices, data, perm, bounds, lptr, lidx, lval, uptr, uidx, uval, d, e, sinv, b, x,
                  rtol, maxiter):
    """CG on K'^-1 A' K'^-T (see above) from the initial guess ``x`` (in A's order, updated in place).

    ``lval``/``uval``/``d``/``e``/``sinv`` are in the order ``perm`` and already scaled.
    ``bounds`` = (0, b1, b2, m) as in _eisenstat_setup: each sweep runs the two uncoupled
    domains [0, b1) and [b1, b2) side by side (two threads) and their separator [b2, m) alone,
    after them (forward) or before them (backward); (0, 0, m, m) is one serial sweep. The sums
    are taken per domain and added in a fixed order: the same answer on any thread count.
    Stops when the true relative residual ||b - A x|| / ||b|| <= rtol, checked with a
    product by A at the end. Returns (iterations, final relative residual).
    """
    m = b.shape[0]
    bnorm = np.sqrt(_dot(b, b))
    if bnorm == 0.0:
        x[:] = 0.0
        return 0, 0.0
    b2 = bounds[2]
    c = np.empty(m)
    for i in range(m):
        c[i] = d[i] / e[i] - 2.0
    r0 = np.empty(m)  # true residual, A's order
    r = np.empty(m)  # preconditioned residual r_hat
    p = np.zeros(m)
    t = np.empty(m)
    u = np.empty(m)
    q = np.empty(m)
    xs = np.empty(m)  # x' = S x
    part = np.zeros(2)
    it = 0
    while True:  # one pass unless the final check fails (rounding drift): then restart from x
        rnorm = _true_residual(indptr, indices, data, b, x, r0)
        res = rnorm / bnorm
        if res <= rtol or it >= maxiter:
            return it, res
        # r_hat = K'^-1 S^-1 P r,  x' = S P x
        rr = 0.0
        for i in range(m):
            o = perm[i]
            s = r0[o] * sinv[i]
            for k in range(lptr[i], lptr[i + 1]):
                s -= lval[k] * r[lidx[k]]
            r[i] = s
            rr += s * s
            xs[i] = x[o] / sinv[i]
        ratio = rnorm / np.sqrt(rr)
        beta = 0.0
        p[:] = 0.0
        converged = False
        while it < maxiter:
            # backward sweep t = K'^-T p (p = r + beta p fused in), u = p + C t: separator first
            for i in range(m - 1, b2 - 1, -1):
                _backward_row(i, r, p, beta, t, u, c, uptr, uidx, uval)
            _backward_domains(bounds, r, p, beta, t, u, c, uptr, uidx, uval)
            # forward sweep w = K'^-1 u (in place in u), q = t + w, p.q: separator last
            _forward_domains(bounds, u, t, q, p, lptr, lidx, lval, part)
            pq = part[0] + part[1]
            for i in range(b2, m):
                pq += _forward_row(i, u, t, q, p, lptr, lidx, lval)
            alpha = rr / pq
            rr_new = 0.0
            for i in range(m):
                xs[i] += alpha * t[i]
                ri = r[i] - alpha * q[i]
                r[i] = ri
                rr_new += ri * ri
            it += 1
            if ratio * np.sqrt(rr_new) <= rtol * bnorm:
                # true residual S K' r_hat (half a pass); refresh the estimate's ratio
                s2 = 0.0
                for i in range(m):
                    s = r[i]
                    for k in range(lptr[i], lptr[i + 1]):
                        s += lval[k] * r[lidx[k]]
                    s /= sinv[i]
                    s2 += s * s
                ratio = np.sqrt(s2 / rr_new)
                converged = np.sqrt(s2) <= rtol * bnorm
            if converged:
                break
            beta = rr_new / rr
            rr = rr_new
        for i in range(m):
            x[perm[i]] = xs[i] * sinv[i]
        if not converged:
            return it, _true_residual(indptr, indices, data, b, x, r0) / bnorm


# ---------------------------------------------------------------- IC(0)


@nb.njit(cache=True)
def _ic0(indptr, indices, data, diag_pos):
    """Incomplete Cholesky A ~ L L^T on A's lower pattern (rows column-sorted).

    Returns (lptr, lidx, lval, inv_diag, uptr, uidx, uval): the strict lower part of L
    by rows, 1/L_ii, and the strict upper part of L^T by rows (= L by columns).
    A non-positive pivot (impossible for the M-matrices of eq 41) falls back to A_ii.
    """
    m = indptr.shape[0] - 1
    lptr = np.zeros(m + 1, np.int64)
    for i in range(m):
        n = 0
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] < i:
                n += 1
        lptr[i + 1] = lptr[i] + n
    nl = lptr[m]
    lidx = np.empty(nl, np.int32)
    lval = np.empty(nl)
    for i in range(m):
        a = lptr[i]
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j < i:
                # insertion sort by column as we go
                q = a
                while q > lptr[i] and lidx[q - 1] > j:
                    lidx[q] = lidx[q - 1]
                    lval[q] = lval[q - 1]
                    q -= 1
                lidx[q] = j
                lval[q] = data[k]
                a += 1
    diag = np.empty(m)
    inv_diag = np.empty(m)
    where = np.full(m, -1, np.int64)
    for i in range(m):
        for q in range(lptr[i], lptr[i + 1]):
            where[lidx[q]] = q
        dsum = data[diag_pos[i]]
        for q in range(lptr[i], lptr[i + 1]):
            k = lidx[q]
            s = lval[q]
            for qq in range(lptr[k], lptr[k + 1]):
                w = where[lidx[qq]]
                if w >= 0 and w < q:
                    s -= lval[w] * lval[qq]
            s *= inv_diag[k]
            lval[q] = s
            dsum -= s * s
        if dsum <= 0.0:
            dsum = data[diag_pos[i]]
        diag[i] = np.sqrt(dsum)
        inv_diag[i] = 1.0 / diag[i]
        for q in range(lptr[i], lptr[i + 1]):
            where[lidx[q]] = -1
    # transpose: upper rows of L^T
    uptr = np.zeros(m + 1, np.int64)
    for q in range(nl):
        uptr[lidx[q] + 1] += 1
    for j in range(m):
        uptr[j + 1] += uptr[j]
    fill = uptr[:-1].copy()
    uidx = np.empty(nl, np.int32)
    uval = np.empty(nl)
    for i in range(m):
        for q in range(lptr[i], lptr[i + 1]):
            j = lidx[q]
            uidx[fill[j]] = i
            uval[fill[j]] = lval[q]
            fill[j] += 1
    return lptr, lidx, lval, inv_diag, uptr, uidx, uval


@nb.njit(cache=True)
def pcg_ic(indptr, indices, data, lptr, lidx, lval, inv_diag, uptr, uidx, uval, b, x, rtol, maxiter):
    """PCG with M = L L^T (from :func:`_ic0`), from the initial guess ``x``.

    Stops when ||b - A x|| <= rtol ||b|| (recursive residual). Serial. Returns
    (iterations, final relative residual).
    """
    m = b.shape[0]
    bnorm = np.sqrt(_dot(b, b))
    if bnorm == 0.0:
        x[:] = 0.0
        return 0, 0.0
    r = np.empty(m)
    z = np.empty(m)
    p = np.empty(m)
    q = np.empty(m)
    res = _true_residual(indptr, indices, data, b, x, r) / bnorm
    if res <= rtol:
        return 0, res
    rz = _ic_apply(lptr, lidx, lval, inv_diag, uptr, uidx, uval, r, z)
    for i in range(m):
        p[i] = z[i]
    it = 0
    while it < maxiter:
        pq = _matvec_dot(indptr, indices, data, p, q)
        alpha = rz / pq
        rr = 0.0
        for i in range(m):
            x[i] += alpha * p[i]
            ri = r[i] - alpha * q[i]
            r[i] = ri
            rr += ri * ri
        res = np.sqrt(rr) / bnorm
        it += 1
        if res <= rtol:
            break
        rz_new = _ic_apply(lptr, lidx, lval, inv_diag, uptr, uidx, uval, r, z)
        beta = rz_new / rz
        rz = rz_new
        for i in range(m):
            p[i] = z[i] + beta * p[i]
    return it, res


@nb.njit(cache=True)
def _ic_apply(lptr, lidx, lval, inv_diag, uptr, uidx, uval, r, z):
    """z = (L L^T)^-1 r; returns r.z."""
    m = r.shape[0]
    for i in range(m):
        s = r[i]
        for k in range(lptr[i], lptr[i + 1]):
            s -= lval[k] * z[lidx[k]]
        z[i] = s * inv_diag[i]
    rz = 0.0
    for i in range(m - 1, -1, -1):
        s = z[i]
        for k in range(uptr[i], uptr[i + 1]):
            s -= uval[k] * z[uidx[k]]
        zi = s * inv_diag[i]
        z[i] = zi
        rz += r[i] * zi
    return rz


# ---------------------------------------------------------------- ordering


@nb.njit(cache=True)
def _permute_csr(indptr, indices, data, perm):
    """P A P^T for the ordering ``perm`` (new row i = old row perm[i]), int32 indices.

    Each row keeps its entries in their stored order, so every row sum (and hence a
    matrix-vector product) is bitwise that of the original row. Returns
    (indptr, indices, data, diag_pos).
    """
    m = indptr.shape[0] - 1
    iperm = np.empty(m, np.int64)
    for i in range(m):
        iperm[perm[i]] = i
    nptr = np.zeros(m + 1, np.int64)
    for i in range(m):
        o = perm[i]
        nptr[i + 1] = nptr[i] + indptr[o + 1] - indptr[o]
    nidx = np.empty(nptr[m], np.int32)
    nval = np.empty(nptr[m])
    dpos = np.full(m, -1, np.int64)
    for i in range(m):
        o = perm[i]
        a = nptr[i]
        for k in range(indptr[o], indptr[o + 1]):
            j = iperm[indices[k]]
            nidx[a] = j
            nval[a] = data[k]
            if j == i:
                dpos[i] = a
            a += 1
    return nptr, nidx, nval, dpos


def rcm_order(A):
    """Reverse Cuthill-McKee ordering of A's graph (deterministic, ~1 ms for 5 k rows).

    Triangular preconditioners (SSOR, DIC/MIC, IC(0)) converge markedly faster in this
    order than in particle order, where the wall particles come after all fluid ones.
    """
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    return reverse_cuthill_mckee(A, symmetric_mode=True).astype(np.int64)


@nb.njit(cache=True)
def lattice_order(pos, spacing):
    """The unknowns in lattice order: a counting sort by cells ``spacing`` wide, x fastest,
    then y (then z): the natural ordering of a grid. MIC-PCG takes about as many iterations
    in it as in reverse Cuthill-McKee order (dam_break_2d: 30.8 against 30.2 a step over 300
    steps), at a fraction of RCM's cost (O(m) without a graph traversal)."""
    m, dim = pos.shape
    lo = np.empty(dim)
    ncell = np.empty(dim, np.int64)
    for a in range(dim):
        lo[a] = pos[:, a].min() if m else 0.0
        ncell[a] = int((pos[:, a].max() - lo[a]) / spacing) + 1 if m else 1
    key = np.empty(m, np.int64)
    total = 1
    for a in range(dim):
        total *= ncell[a]
    for i in range(m):
        k = 0
        for a in range(dim - 1, -1, -1):
            k = k * ncell[a] + min(int((pos[i, a] - lo[a]) / spacing), ncell[a] - 1)
        key[i] = k
    start = np.zeros(total + 1, np.int64)
    for i in range(m):
        start[key[i] + 1] += 1
    for c in range(total):
        start[c + 1] += start[c]
    perm = np.empty(m, np.int64)
    for i in range(m):
        perm[start[key[i]]] = i
        start[key[i]] += 1
    # within each row (the same cell key but for x) by x itself: an insertion sort, the rows
    # being sorted by x cells already (MIC: 36/31/26 iterations against 38/32/27 by cells alone)
    nx = ncell[0]
    r0 = 0
    while r0 < m:
        row = key[perm[r0]] // nx
        r1 = r0 + 1
        while r1 < m and key[perm[r1]] // nx == row:
            r1 += 1
        for q in range(r0 + 1, r1):
            v = perm[q]
            x = pos[v, 0]
            w = q - 1
            while w >= r0 and pos[perm[w], 0] > x:
                perm[w + 1] = perm[w]
                w -= 1
            perm[w + 1] = v
        r0 = r1
    return perm


@nb.njit(cache=True)
def _separator(indptr, indices, coord, cut):
    """Labels for a cut at ``coord`` = ``cut``: 1 beyond it, 0 before it, 2 (the separator) for
    the rows before it coupled to a row beyond it, in either direction of A's pattern."""
    m = coord.shape[0]
    lab = np.zeros(m, np.int8)
    for i in range(m):
        if coord[i] >= cut:
            lab[i] = 1
    for i in range(m):
        side = lab[i]
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if side == 0 and lab[j] == 1:
                lab[i] = 2
            elif side == 1 and lab[j] == 0:
                lab[j] = 2
    return lab


def domain_split(A, pos, spacing):
    """Two uncoupled domains and their separator for the parallel Eisenstat sweeps: a cut
    across the axis whose median cut has the fewest unknowns within 3 ``spacing`` before it
    (the separator's size, estimated from the positions alone), moved so that the two domains
    hold about equally many; each part in lattice order, its rows along the cut axis. Returns
    (perm, bounds) with bounds = (0, b1, b2, m): domains [0, b1) and [b1, b2), separator
    [b2, m) (dam_break_2d: 60-190 separator rows of 5.5 k; MIC takes 39/34/27 iterations
    against 37/32/26 unsplit, and 43/40 with the rows across the cut)."""
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    m, dim = pos.shape
    best = None
    for a in range(dim):
        coord = pos[:, a]
        cut = np.median(coord)
        ns = int(np.count_nonzero((coord < cut) & (coord >= cut - 3.0 * spacing)))
        if best is None or ns < best[0]:
            best = (ns, a)
    ns, a = best
    coord = np.ascontiguousarray(pos[:, a])
    lab = _separator(A.indptr, A.indices, coord, np.quantile(coord, min(0.5 + ns / (2 * m), 0.9)))
    parts = [np.flatnonzero(lab == k) for k in (0, 1, 2)]
    axes = np.roll(np.arange(dim), -a)  # x fastest for a cut across x, y fastest for one across y
    perm = np.concatenate([q[lattice_order(np.ascontiguousarray(pos[q][:, axes]), float(spacing))]
                           for q in parts]).astype(np.int64)
    b1 = len(parts[0])
    return perm, np.array([0, b1, b1 + len(parts[1]), m], np.int64)


# ---------------------------------------------------------------- entry point

PRECONDITIONERS = ("jacobi", "ssor", "dic", "mic", "ic0", "amg", "multigrid", "auto")
SSOR_OMEGA = 1.5
MIC_TAU = 0.97
MIC_SIGMA = 0.25
REORDER = True
# "auto": multigrid from this many unknowns on, mic below, by dimension. 2D: the measured
# cross-over on dam_break_2d systems lies near 5.5 k unknowns, where the two are even; 3D: even
# at dam_break_3d's 75 k particles (mic 14.2, multigrid 14.9 CPU us per particle-step, one
# thread, fifth session), mic faster at 6 k unknowns (docs/performance.md)
AUTO_MULTIGRID_FROM = {2: 8_000, 3: 100_000}
# With two or more numba threads, systems from this many unknowns on (with positions) are split
# in two domains and a separator (domain_split), so that the Eisenstat sweeps run on two
# threads: the same answer on any thread count from two on. One thread keeps the unsplit order
# (lattice in 2D, RCM in 3D), 17-25% faster there. Two threads, split against unsplit:
# dam_break_2d systems (5.5 k unknowns) 22-25% faster; dam_break_3d at 52 k unknowns 16-21%
# faster (28-30 iterations against RCM's 22-23: memory bandwidth, not the sweeps, bounds it)
SPLIT_FROM = 2_000


def solve_spd(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi", pos=None, spacing=None,
              partitioned=False, rows=None):
    """Solve the SPD system A x = b to relative residual ``rtol``; returns (x, iterations, residual).

    ``x0`` is the initial guess; the residual returned is the true ||b - A x|| / ||b||
    (for "jacobi" and "ic0", CG's recursive residual, which agrees to rounding).
    ``preconditioner``:

    - "jacobi": diagonal;
    - "ssor" (omega = SSOR_OMEGA), "dic" (diagonal incomplete Cholesky), "mic"
      (modified DIC, relaxation MIC_TAU): M = (E + L) E^-1 (E + L^T), applied with the
      Eisenstat trick, i.e. one pass over A per iteration;
    - "ic0": incomplete Cholesky without fill (a product and two sweeps per iteration);
    - "amg": pyamg smoothed aggregation, set up on every call;
    - "multigrid": aggregation multigrid (:mod:`.multigrid`), set up on every call in
      compiled O(N) passes: with ``pos`` (the unknowns' positions, m x dim) and ``spacing``
      (l0) the unknowns are aggregated by cells 2 l0 wide, without them by a greedy graph
      aggregation; one cycle per CG iteration. Its iterations do not grow with N (seed eq 41's
      matrix: 11-14 from 5 k to 1.3 M unknowns);
    - "auto": "multigrid" from AUTO_MULTIGRID_FROM[dim] unknowns on, "mic" below (dim from
      ``pos``, 2 without it).

    ``rows``: x0 and ``pos`` are given for every particle, and the unknowns are the particles
    ``rows`` (a mask): their start and positions are taken here, the positions only while the
    preconditioner is set up, so that no masked copy lives through the solve (at 2D 1.3 M the
    copies were 30 MB of eq 41's peak).

    ``partitioned``: each row of A is stored [j < i ..., diagonal, j > i ...] with its diagonal at
    ``diag_pos`` (``assemble_ppe``'s matrices): multigrid then uses the rows as they are without
    checking them.

    ``pos`` and ``spacing`` also give "ssor", "dic" and "mic" their ordering: on two or more
    threads from SPLIT_FROM unknowns on, two domains and a separator (:func:`domain_split`)
    whose sweeps run side by side; otherwise in 2D lattice order (:func:`lattice_order`).
    Without them, in 3D on one thread (where MIC took 12% more iterations in lattice order:
    17.2 against 15.3 a step) and for "ic0", the triangular ones work in reverse
    Cuthill-McKee order (``REORDER``). All but "amg" are compiled loops with sums in a fixed
    order: the same answer on every run, and on any thread count but for the one-thread
    ordering of the split ones.
    """
    x = np.array(x0, dtype=np.float64, copy=True) if rows is None else np.ascontiguousarray(x0[rows], dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    if preconditioner == "auto":
        dim = 2 if pos is None else int(np.shape(pos)[1])
        preconditioner = "multigrid" if A.shape[0] >= AUTO_MULTIGRID_FROM.get(dim, 8_000) else "mic"
    if preconditioner == "jacobi":
        it, res = pcg_jacobi(unsigned(A.indptr), unsigned(A.indices), A.data, diag_pos, b, x, rtol, maxiter)
        return x, int(it), float(res)
    if preconditioner in ("ssor", "dic", "mic"):
        if rows is not None and pos is not None:
            pos = pos.compress(rows, axis=0)  # = pos[rows], faster (2D boolean indexing)
        m = A.shape[0]
        bounds = np.array([0, 0, m, m], np.int64)
        if not REORDER or m < 2:
            perm = np.arange(m, dtype=np.int64)
        elif pos is not None and spacing is not None and m >= SPLIT_FROM and nb.get_num_threads() >= 2:
            perm, bounds = domain_split(A, pos, spacing)
        elif pos is not None and spacing is not None and np.shape(pos)[1] == 2:
            perm = lattice_order(np.ascontiguousarray(pos, dtype=np.float64), float(spacing))
        else:
            perm = rcm_order(A)
        omega = SSOR_OMEGA if preconditioner == "ssor" else 0.0
        tau = MIC_TAU if preconditioner == "mic" else 0.0
        lptr, lidx, lval, uptr, uidx, uval, d, e, sinv = _eisenstat_setup(A.indptr, A.indices, A.data, diag_pos,
                                                                          perm, bounds, omega, tau, MIC_SIGMA)
        it, res = pcg_eisenstat(unsigned(A.indptr), unsigned(A.indices), A.data, unsigned(perm), bounds, unsigned(lptr),
                                unsigned(lidx), lval, unsigned(uptr), unsigned(uidx), uval, d, e, sinv, b, x, rtol, maxiter)
        return x, int(it), float(res)
    if preconditioner == "ic0":
        if REORDER and A.shape[0] > 1:
            perm = rcm_order(A)
            ip, ix, dv, dp = _permute_csr(A.indptr, A.indices, A.data, perm)
            bp, xp = b[perm], x[perm]
        else:
            perm = None
            ip, ix, dv, dp, bp, xp = A.indptr, A.indices, A.data, diag_pos, b, x
        f = _ic0(ip, ix, dv, dp)
        it, res = pcg_ic(ip, ix, dv, *f, bp, xp, rtol, maxiter)
        if perm is not None:
            x[perm] = xp
        return x, int(it), float(res)
    if preconditioner == "multigrid":
        from .multigrid import Hierarchy

        H = Hierarchy(A, pos, spacing, diagonal=diag_pos if partitioned else None, rows=rows)
        it, res = H.pcg(A, b, x, rtol, maxiter)
        return x, int(it), float(res)
    if preconditioner == "amg":
        import pyamg
        import scipy.sparse.linalg as spla

        # on a copy: pyamg sorts the column indices of its argument in place, which
        # would leave the caller's diag_pos pointing at the wrong entries
        ml = pyamg.smoothed_aggregation_solver(A.copy(), symmetry="hermitian")
        M = ml.aspreconditioner(cycle="V")
        count = [0]

        def cb(_):
            count[0] += 1

        x, info = spla.cg(A, b, x0=x, rtol=rtol, maxiter=maxiter, M=M, callback=cb)
        res = float(np.linalg.norm(b - A @ x) / max(np.linalg.norm(b), 1e-300))
        return x, count[0], res
    raise ValueError(f"unknown preconditioner {preconditioner!r}; expected one of {PRECONDITIONERS}")


# ---------------------------------------------------------------- least squares over block rows


class BlockRows:
    """A sparse matrix of ``dim``-vector rows (the gradient model of ``operators.gradient_matrix_blocks``:
    one row of dim entries per fluid particle) over m columns, applied without being assembled.
    Columns int32 and entries float32 (12 B an entry in 2D, against 24 B in int64 / float64: the
    real pressure's matrix was ~0.5 GB of the 1.3 M-particle step's peak); the products sum in
    float64. The stored entries change P[n+1] by ~4e-6 of its range over 100 steps of
    dam_break_2d, against 7e-4 for the CG tolerance 1e-6 -> 1e-7."""

    def __init__(self, col, val, start, stop, m):
        # unsigned views of the indices: the compiled products skip numba's negative-index test
        self.col, self.val, self.start, self.stop, self.m = unsigned(col), val, unsigned(start), unsigned(stop), m
        self._buf = None  # the transposed products' workspace, made on first use, kept with G
        self._norms2 = None

    def _workspace(self):
        if self._buf is None:
            self._buf = scatter_buffer(self.m)
        return self._buf

    def __matmul__(self, x):
        return blocks_apply(self.col, self.val, self.start, self.stop, x)

    def rmatvec(self, y):
        return blocks_apply_transpose(self.col, self.val, self.start, self.stop, y, self._workspace())

    def normal_apply(self, x, damp2=0.0):
        """G^T G x + damp2 x (one pass over the entries)."""
        return blocks_normal_apply(self.col, self.val, self.start, self.stop, x, damp2, self._workspace())

    def column_norms2(self):
        """The diagonal of G^T G (computed once, kept with G)."""
        if self._norms2 is None:
            self._norms2 = blocks_column_norms2(self.col, self.val, self.start, self.stop, self._workspace())
        return self._norms2

    def tocsr(self):
        """The same matrix as scipy CSR, (dim * rows) x m (for tests and inspection)."""
        nr, dim = self.stop.shape[0], self.val.shape[1]
        start, stop = self.start.astype(np.int64), self.stop.astype(np.int64)
        lens = stop - start[:-1]
        keep = np.concatenate([np.arange(a, b) for a, b in zip(start[:-1], stop)]) if nr else \
            np.zeros(0, np.int64)
        r = np.repeat(np.arange(nr), lens)
        rows = (dim * r[:, None] + np.arange(dim)).ravel()
        cols = np.repeat(self.col[keep], dim)
        # float64: the same matrix as the stored float32 entries, with products in double precision
        return sp.csr_matrix((self.val[keep].astype(np.float64).ravel(), (rows, cols)), shape=(dim * nr, self.m))


@nb.njit(cache=True)
def _damped_normal_cg(col, val, start, stop, rhs, dinv, damp2, y, from_zero, atol, maxiter, buf, r, p, q):
    """Jacobi-preconditioned CG on (G^T G + damp2 I) y = rhs, G the block rows (col, val, start,
    stop), from ``y`` (updated in place; ``from_zero``: y is 0, so the first residual is rhs),
    until |r| <= atol; r, p, q are workspace vectors of G's m columns. The whole loop in one
    compiled call: at 5 k particles the Python loop's numpy operations (about ten a CG
    iteration) cost as much as the product itself. Returns (iterations, |r|); iterations = -1
    on a breakdown (p . A p = 0)."""
    m = rhs.shape[0]
    part = np.zeros((CHUNKS, 2))
    if from_zero:
        for j in range(m):  # a loop, not r[:] = rhs: an array assignment compiles numba's shape-mismatch message (3 s)
            r[j] = rhs[j]
    else:
        blocks_normal_apply_into(col, val, start, stop, y, damp2, buf, q)
        for j in range(m):
            r[j] = rhs[j] - q[j]
    p[:] = 0.0
    rz, rr = _residual_dots(r, dinv)
    res = np.sqrt(rr)
    beta = 0.0
    it = 0
    while res > atol and it < maxiter:
        _cg_direction(p, r, dinv, beta)
        pq = blocks_normal_apply_into(col, val, start, stop, p, damp2, buf, q)
        if pq == 0.0:
            return -1, res
        _cg_update(y, r, p, q, dinv, rz / pq, part)
        rz_new = 0.0
        rr = 0.0
        for c in range(CHUNKS):
            rz_new += part[c, 0]
            rr += part[c, 1]
        res = np.sqrt(rr)
        beta = rz_new / rz
        rz = rz_new
        it += 1
    return it, res


def solve_damped_least_squares(G: BlockRows, b, x_ref, damp2, atol, maxiter, y0=None, g_ref=None, norms2=None):
    """min |G x - b|^2 + damp2 |x - x_ref|^2 by Jacobi-preconditioned CG on the normal equations
    (G^T G + damp2 I) y = G^T (b - G x_ref), x = x_ref + y, matrix-free (two block products an
    iteration, fused in ``operators.blocks_normal_apply_into``; the loop compiled,
    ``_damped_normal_cg``), from y0 (default 0), stopping at |residual| <= atol. Returns
    (x, iterations, |residual|); a breakdown (p.Ap = 0) raises ZeroDivisionError as ``solve_spd``
    does. ``g_ref``: G x_ref, and ``norms2``: G's squared column norms (``G.column_norms2()``), if the
    caller has them (each is a pass over G)."""
    rhs = G.rmatvec(b - (G @ x_ref if g_ref is None else g_ref))
    dinv = 1.0 / ((G.column_norms2() if norms2 is None else norms2) + damp2)
    y = np.zeros(G.m) if y0 is None else np.array(y0, dtype=np.float64, copy=True)
    r, p, q = np.empty(G.m), np.empty(G.m), np.empty(G.m)
    it, res = _damped_normal_cg(G.col, G.val, G.start, G.stop, rhs, dinv, float(damp2), y, y0 is None, float(atol),
                                int(maxiter), G._workspace(), r, p, q)
    if it < 0:
        raise ZeroDivisionError("p.Ap = 0 in the damped least-squares CG")
    return x_ref + y, int(it), float(res)
