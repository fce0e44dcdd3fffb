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

from ..neighbors import min_image
from .operators import weight


@nb.njit(cache=True, parallel=True)
def _row_counts(pos, ptr, idx, re, unknown, period):
    n, dim = pos.shape
    cnt = np.zeros(n, np.int64)
    for i in nb.prange(n):
        if unknown[i] < 0:
            continue
        c = 1
        for q in range(ptr[i], ptr[i + 1]):
            j = idx[q]
            if unknown[j] < 0:
                continue
            r2 = 0.0
            for a in range(dim):
                d = min_image(pos[j, a] - pos[i, a], period[a])
                r2 += d * d
            if r2 < re * re:
                c += 1
        cnt[i] = c
    return cnt


@nb.njit(cache=True, parallel=True)
def _fill(pos, ptr, idx, re, unknown, dirichlet, period, coef, diag_add, row_start, indices, data, diag_pos, anchored):
    n, dim = pos.shape
    for i in nb.prange(n):
        u = unknown[i]
        if u < 0:
            continue
        w0 = row_start[u]
        diag_pos[u] = w0
        indices[w0] = u
        k = w0 + 1
        s = 0.0
        anch = False
        for q in range(ptr[i], ptr[i + 1]):
            j = idx[q]
            uj = unknown[j]
            if uj < 0 and not dirichlet[j]:
                continue
            r2 = 0.0
            for a in range(dim):
                d = min_image(pos[j, a] - pos[i, a], period[a])
                r2 += d * d
            w = weight(np.sqrt(r2), re)
            if w == 0.0:
                continue
            c = coef * w
            s += c
            if uj >= 0:
                indices[k] = uj
                data[k] = -c
                k += 1
            else:
                anch = True
        data[w0] = s + diag_add
        anchored[u] = anch


def assemble_ppe(pos, ptr, idx, re, unknown, dirichlet, period, coef, diag_add, n_unknown):
    """CSR matrix of eq 41's left side over the unknowns (in the order of ``unknown``).

    ``coef`` = tau^2 * 2d/(lambda n0); ``diag_add`` = alpha rho0 (compressibility).
    Returns (matrix, diag_pos, anchored): ``anchored[u]`` tells whether row u has a
    Dirichlet (free-surface) neighbour.
    """
    cnt = _row_counts(pos, ptr, idx, re, unknown, period)
    # unknowns are numbered in particle order, so row u's count is cnt at the u-th unknown particle
    sel = np.flatnonzero(unknown >= 0)
    indptr = np.zeros(n_unknown + 1, np.int64)
    np.cumsum(cnt[sel], out=indptr[1:])
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int64)
    data = np.empty(nnz)
    diag_pos = np.empty(n_unknown, np.int64)
    anchored = np.zeros(n_unknown, np.bool_)
    _fill(pos, ptr, idx, re, unknown, dirichlet, period, coef, diag_add, indptr, indices, data, diag_pos, anchored)
    A = sp.csr_matrix((data, indices, indptr), shape=(n_unknown, n_unknown))
    return A, diag_pos, anchored


@nb.njit(cache=True)
def _reach_from_anchors(indptr, indices, anchored):
    """Rows connected (through the matrix graph) to a row with a Dirichlet neighbour."""
    m = anchored.shape[0]
    seen = anchored.copy()
    stack = np.empty(m, np.int64)
    top = 0
    for u in range(m):
        if anchored[u]:
            stack[top] = u
            top += 1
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
    reached = _reach_from_anchors(A.indptr, A.indices, anchored)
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


@nb.njit(cache=True, parallel=True)
def _matvec(indptr, indices, data, x, out):
    m = out.shape[0]
    for i in nb.prange(m):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            s += data[k] * x[indices[k]]
        out[i] = s


@nb.njit(cache=True)
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@nb.njit(cache=True)
def pcg_jacobi(indptr, indices, data, diag_pos, b, x, rtol, maxiter):
    """Conjugate gradients with a Jacobi preconditioner, from the initial guess ``x``.

    Stops when ||b - A x|| <= rtol ||b||. Returns (iterations, final relative residual).
    Sums run in a fixed order, so the result is the same on any thread count.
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
    _matvec(indptr, indices, data, x, r)
    for i in range(m):
        r[i] = b[i] - r[i]
    z = r * inv_d
    p = z.copy()
    rz = _dot(r, z)
    q = np.empty(m)
    res = np.sqrt(_dot(r, r)) / bnorm
    it = 0
    while res > rtol and it < maxiter:
        _matvec(indptr, indices, data, p, q)
        alpha = rz / _dot(p, q)
        for i in range(m):
            x[i] += alpha * p[i]
            r[i] -= alpha * q[i]
        res = np.sqrt(_dot(r, r)) / bnorm
        it += 1
        if res <= rtol:
            break
        for i in range(m):
            z[i] = r[i] * inv_d[i]
        rz_new = _dot(r, z)
        beta = rz_new / rz
        rz = rz_new
        for i in range(m):
            p[i] = z[i] + beta * p[i]
    return it, res


def solve_spd(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi"):
    """Solve the SPD system A x = b to relative residual ``rtol``; returns (x, iterations, residual)."""
    x = np.array(x0, dtype=np.float64, copy=True)
    if preconditioner == "jacobi":
        it, res = pcg_jacobi(A.indptr, A.indices, A.data, diag_pos, b, x, rtol, maxiter)
        return x, int(it), float(res)
    import scipy.sparse.linalg as spla

    if preconditioner == "amg":
        import pyamg

        ml = pyamg.smoothed_aggregation_solver(A, symmetry="hermitian")
        M = ml.aspreconditioner(cycle="V")
    else:  # ic0 stand-in: scipy's incomplete LU on the SPD matrix
        ilu = spla.spilu(A.tocsc(), drop_tol=0.0, fill_factor=1.0)
        M = spla.LinearOperator(A.shape, ilu.solve)
    count = [0]

    def cb(_):
        count[0] += 1

    x, info = spla.cg(A, b, x0=x, rtol=rtol, maxiter=maxiter, M=M, callback=cb)
    res = float(np.linalg.norm(b - A @ x) / max(np.linalg.norm(b), 1e-300))
    return x, count[0], res
