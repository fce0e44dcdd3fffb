"""Sparse assembly of K(u), L(v), dK/du, dL/dv and the resolvent matrix (seed eqs 3-7).

The sparsity pattern (3x3 vertex blocks of every vertex pair sharing a
triangle or a hinge) is built once, vectorised; each element stores the CSR
data offset of each of its vertex blocks, so the numba element loops scatter
straight into ``csr.data`` (no Python loop over elements or vertices).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit

from .forces import dihedral_angle, hinge_element, stvk_element


@dataclass
class Pattern:
    n: int
    indptr: np.ndarray
    indices: np.ndarray
    tri_base: np.ndarray  # (M,3,3)
    hinge_base: np.ndarray  # (H,4,4)
    rowlen: np.ndarray  # (N,) = 3 * degree
    diag_base: np.ndarray  # (N,)
    vptr: np.ndarray  # (N+1,) vertex-block row pointer
    vcols: np.ndarray  # block column (vertex) indices

    @property
    def nnz(self) -> int:
        return int(self.indices.shape[0])


def block_pattern(n: int, a: np.ndarray, b: np.ndarray):
    """Vertex-block CSR pattern of an n x n block matrix with 3x3 blocks at the
    (a, b) pairs (duplicates allowed; the diagonal is always included).

    Layout: block k = (row vertex a, k-th block of the row) stores its entry
    (r, c) at data index 9 vptr[a] + r rowlen[a] + 3 (k - vptr[a]) + c, i.e. the
    scalar CSR of the 3n x 3n matrix. Returns (keys, vptr, vcols, indptr,
    indices, rowlen) with keys = a n + b of the stored blocks, sorted."""
    ar = np.arange(n)
    keys = np.unique(np.concatenate([np.asarray(a, np.int64).ravel() * n + np.asarray(b, np.int64).ravel(),
                                     ar * n + ar]))
    pa = keys // n
    pb = keys % n
    deg = np.bincount(pa, minlength=n)
    vptr = np.concatenate([[0], np.cumsum(deg)])
    kpos = np.arange(len(keys)) - vptr[pa]
    rowlen = 3 * deg
    rows = np.arange(3 * n)
    rv = rows // 3
    rr = rows % 3
    indptr = np.concatenate([[0], 9 * vptr[rv] + (rr + 1) * rowlen[rv]]).astype(np.int64)
    r_, c_ = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    pos = (9 * vptr[pa])[:, None] + r_.ravel()[None, :] * rowlen[pa][:, None] + 3 * kpos[:, None] + c_.ravel()[None, :]
    indices = np.empty(9 * len(keys), np.int64)
    indices[pos.ravel()] = (3 * pb[:, None] + c_.ravel()[None, :]).ravel()
    return keys, vptr.astype(np.int64), pb.astype(np.int64), indptr, indices.astype(np.int32), rowlen.astype(np.int64)


def block_base(keys: np.ndarray, vptr: np.ndarray, n: int, a, b) -> np.ndarray:
    """Data offset 9 vptr[a] + 3 k of the stored block (a, b) (see :func:`block_pattern`)."""
    k = np.searchsorted(keys, np.asarray(a, np.int64) * n + b) - vptr[a]
    return (9 * vptr[a] + 3 * k).astype(np.int64)


def build_pattern(n: int, tris: np.ndarray, hinges: np.ndarray) -> Pattern:
    """CSR pattern of the 3N x 3N matrices and per-element block offsets."""
    ii, jj = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    hi, hj = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    a = np.concatenate([tris[:, ii.ravel()].ravel(), hinges[:, hi.ravel()].ravel()])
    b = np.concatenate([tris[:, jj.ravel()].ravel(), hinges[:, hj.ravel()].ravel()])
    keys, vptr, vcols, indptr, indices, rowlen = block_pattern(n, a, b)
    ar = np.arange(n)
    tri_base = block_base(keys, vptr, n, tris[:, :, None], tris[:, None, :])
    hinge_base = (block_base(keys, vptr, n, hinges[:, :, None], hinges[:, None, :]) if len(hinges)
                  else np.zeros((0, 4, 4), np.int64))
    diag_base = block_base(keys, vptr, n, ar, ar)
    return Pattern(n, indptr, indices, tri_base, hinge_base.reshape(-1, 4, 4), rowlen, diag_base, vptr, vcols)


@njit(cache=True)
def assemble_kernel(x, v, tris, g, area, mu, lam, beta_m,
                    hinges, kh, theta0, beta_b, mass, alpha,
                    c_mass, c_damp, c_stiff, project, want_matrix,
                    tri_base, hinge_base, rowlen, diag_base,
                    data, fK, fL, Kv):
    """One pass over all elements.

    Accumulates K(u) = dW/du into fK, L(v) into fL, (dK/du) v into Kv and, when
    ``want_matrix``, the matrix  c_mass M + c_damp dL/dv + c_stiff dK/du  into
    ``data`` (the resolvent matrix of seed eq 7 for c = (1, tau, tau^2)).
    Returns the elastic energy W."""
    fK[:] = 0.0
    fL[:] = 0.0
    Kv[:] = 0.0
    if want_matrix:
        data[:] = 0.0
    W = 0.0
    xs = np.empty((3, 3))
    vl = np.empty(9)
    grad = np.empty(9)
    Hmat = np.empty((9, 9))
    Hgeo = np.empty((9, 9))
    Fs = np.empty((3, 2))
    Bs = np.empty((3, 3, 3))
    CBs = np.empty((3, 3, 3))
    for e in range(tris.shape[0]):
        for i in range(3):
            for a in range(3):
                xs[i, a] = x[tris[e, i], a]
                vl[3 * i + a] = v[tris[e, i], a]
        W += stvk_element(xs, g[e], area[e], mu, lam, project, grad, Hmat, Hgeo, Fs, Bs, CBs)
        for p in range(9):
            sm = 0.0
            sk = 0.0
            for q in range(9):
                sm += Hmat[p, q] * vl[q]
                sk += Hgeo[p, q] * vl[q]
            vi = tris[e, p // 3]
            fK[vi, p % 3] += grad[p]
            fL[vi, p % 3] += beta_m * sm
            Kv[vi, p % 3] += sm + sk
        if want_matrix:
            cm = c_stiff + c_damp * beta_m
            for i in range(3):
                ra = rowlen[tris[e, i]]
                for j in range(3):
                    b0 = tri_base[e, i, j]
                    for r in range(3):
                        for c in range(3):
                            data[b0 + r * ra + c] += cm * Hmat[3 * i + r, 3 * j + c] + c_stiff * Hgeo[3 * i + r, 3 * j + c]
    xh = np.empty((4, 3))
    vh = np.empty(12)
    gradh = np.empty(12)
    hess = np.empty((12, 12))
    gth = np.empty(12)
    Hth = np.zeros((12, 12))
    work = np.empty((4, 9, 9))
    for e in range(hinges.shape[0]):
        if kh[e] == 0.0:
            continue
        for i in range(4):
            for a in range(3):
                xh[i, a] = x[hinges[e, i], a]
                vh[3 * i + a] = v[hinges[e, i], a]
        cd = 2.0 * kh[e] * beta_b
        if project:
            # Gauss-Newton hinge: dK/du = 2k g g^T (rank one), no 12x12 Hessian needed
            theta = dihedral_angle(xh[0], xh[1], xh[2], xh[3], False, gth, Hth, work)
            dth = theta - theta0[e]
            if dth > np.pi:
                dth -= 2.0 * np.pi
            elif dth < -np.pi:
                dth += 2.0 * np.pi
            W += kh[e] * dth * dth
            thdot = 0.0
            for p in range(12):
                thdot += gth[p] * vh[p]
            for p in range(12):
                vi = hinges[e, p // 3]
                fK[vi, p % 3] += 2.0 * kh[e] * dth * gth[p]
                fL[vi, p % 3] += cd * thdot * gth[p]
                Kv[vi, p % 3] += 2.0 * kh[e] * thdot * gth[p]
            if want_matrix:
                cc = c_stiff * 2.0 * kh[e] + c_damp * cd
                for i in range(4):
                    ra = rowlen[hinges[e, i]]
                    for j in range(4):
                        b0 = hinge_base[e, i, j]
                        for r in range(3):
                            gr = cc * gth[3 * i + r]
                            for c in range(3):
                                data[b0 + r * ra + c] += gr * gth[3 * j + c]
            continue
        W += hinge_element(xh, kh[e], theta0[e], project, gradh, hess, gth, Hth, work)
        thdot = 0.0
        for p in range(12):
            thdot += gth[p] * vh[p]
        for p in range(12):
            sk = 0.0
            for q in range(12):
                sk += hess[p, q] * vh[q]
            vi = hinges[e, p // 3]
            fK[vi, p % 3] += gradh[p]
            fL[vi, p % 3] += cd * thdot * gth[p]
            Kv[vi, p % 3] += sk
        if want_matrix:
            for i in range(4):
                ra = rowlen[hinges[e, i]]
                for j in range(4):
                    b0 = hinge_base[e, i, j]
                    for r in range(3):
                        for c in range(3):
                            data[b0 + r * ra + c] += c_stiff * hess[3 * i + r, 3 * j + c] + \
                                c_damp * cd * gth[3 * i + r] * gth[3 * j + c]
    for i in range(x.shape[0]):
        for a in range(3):
            fL[i, a] += alpha * mass[i] * v[i, a]
        if want_matrix:
            b0 = diag_base[i]
            ra = rowlen[i]
            for r in range(3):
                data[b0 + r * ra + r] += (c_mass + c_damp * alpha) * mass[i]
    return W


@dataclass
class Evaluation:
    energy: float
    K: np.ndarray  # (N,3) internal elastic force K(u) (= dW/du)
    L: np.ndarray  # (N,3) damping force L(v)
    Kv: np.ndarray  # (N,3) (dK/du) v
    matrix: sp.csr_matrix | None


class ShellOperator:
    """K(u), L(v) and their Fréchet derivatives for one discretised body.

    Parameters are arrays per element (so several bodies can share one operator).
    """

    def __init__(self, X, tris, hinges, g, area, mu, lam, beta_m, kh, theta0, beta_b, mass, alpha,
                 project=True):
        self.X = np.ascontiguousarray(X, float)
        self.tris = np.ascontiguousarray(tris, np.int64)
        self.hinges = np.ascontiguousarray(hinges, np.int64).reshape(-1, 4)
        self.g = np.ascontiguousarray(g, float)
        self.area = np.ascontiguousarray(area, float)
        self.mu = float(mu)
        self.lam = float(lam)
        self.beta_m = float(beta_m)
        self.kh = np.ascontiguousarray(kh, float)
        self.theta0 = np.ascontiguousarray(theta0, float)
        self.beta_b = float(beta_b)
        self.mass = np.ascontiguousarray(mass, float)
        self.alpha = float(alpha)
        self.project = bool(project)
        self.n = len(self.X)
        self.pattern = build_pattern(self.n, self.tris, self.hinges)
        self._data = np.zeros(self.pattern.nnz)
        self._fK = np.zeros((self.n, 3))
        self._fL = np.zeros((self.n, 3))
        self._Kv = np.zeros((self.n, 3))

    def evaluate(self, x, v, c_mass=0.0, c_damp=0.0, c_stiff=1.0, want_matrix=True, project=None,
                 copy=True) -> Evaluation:
        """Forces at (x, v) and optionally the matrix c_mass M + c_damp dL/dv + c_stiff dK/du."""
        p = self.pattern
        proj = self.project if project is None else bool(project)
        W = assemble_kernel(np.ascontiguousarray(x, float), np.ascontiguousarray(v, float), self.tris, self.g,
                            self.area, self.mu, self.lam, self.beta_m, self.hinges, self.kh, self.theta0,
                            self.beta_b, self.mass, self.alpha, float(c_mass), float(c_damp), float(c_stiff),
                            proj, bool(want_matrix), p.tri_base, p.hinge_base, p.rowlen, p.diag_base,
                            self._data, self._fK, self._fL, self._Kv)
        mat = None
        if want_matrix:
            d = self._data.copy() if copy else self._data
            mat = sp.csr_matrix((d, p.indices, p.indptr), shape=(3 * self.n, 3 * self.n))
        if copy:
            return Evaluation(W, self._fK.copy(), self._fL.copy(), self._Kv.copy(), mat)
        return Evaluation(W, self._fK, self._fL, self._Kv, mat)

    def multigrid(self):
        """The aggregation multigrid hierarchy of this operator's pattern (built once)."""
        if getattr(self, "_multigrid", None) is None:
            from .multigrid import Multigrid

            self._multigrid = Multigrid(self.pattern)
        return self._multigrid

    def stiffness_matrix(self, x, project=None) -> sp.csr_matrix:
        """dK/du at x (seed eq 6)."""
        return self.evaluate(x, np.zeros_like(x), 0.0, 0.0, 1.0, True, project).matrix

    def damping_matrix(self, x) -> sp.csr_matrix:
        """dL/dv at x (seed eq 6); L is linear in v at fixed u."""
        return self.evaluate(x, np.zeros_like(x), 0.0, 1.0, 0.0, True).matrix

    def mass_vector(self) -> np.ndarray:
        return np.repeat(self.mass, 3)
