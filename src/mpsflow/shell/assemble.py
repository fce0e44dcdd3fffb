"""Sparse assembly of K(u), L(v), dK/du, dL/dv and the resolvent matrix (seed eqs 3-7).

The sparsity pattern (3x3 vertex blocks of every vertex pair sharing a
triangle or a hinge) is built once, vectorised, in a block-CSR (BSR) layout:
block k (row vertex a with vptr[a] <= k < vptr[a+1], column vertex vcols[k])
stores its 9 entries contiguously at data[9k : 9k+9], row-major. Each element
stores the data offset of each of its vertex blocks, so the numba element
loops scatter straight into ``data`` (no Python loop over elements or vertices).

The element loop runs in parallel (numba ``prange``) without write conflicts:
vertices are cut into 2T contiguous slabs (T threads) at least as wide as the
largest vertex-index span of an element, every element belongs to the slab
of its smallest vertex and so writes only rows of that slab and the next;
the even slabs run concurrently, then the odd ones.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from .forces import dihedral_gradient, hinge_element, material_block, stvk_element


@dataclass
class Pattern:
    n: int
    vptr: np.ndarray  # (N+1,) vertex-block row pointer
    vcols: np.ndarray  # block column (vertex) indices
    tri_base: np.ndarray  # (M,3,3) data offsets 9k of the triangle blocks
    hinge_base: np.ndarray  # (H,4,4)
    diag_base: np.ndarray  # (N,)
    tris: np.ndarray = field(repr=False, default=None)
    hinges: np.ndarray = field(repr=False, default=None)
    _slabs: dict = field(repr=False, default_factory=dict)

    @property
    def nnz(self) -> int:
        return 9 * int(self.vcols.shape[0])

    def matrix(self, data) -> sp.bsr_matrix:
        """The 3N x 3N matrix with this pattern and ``data`` (shared, not copied)."""
        return sp.bsr_matrix((data.reshape(-1, 3, 3), self.vcols, self.vptr), shape=(3 * self.n, 3 * self.n),
                             copy=False)

    def slabs(self, nthreads: int):
        """Element schedule of the conflict-free parallel assembly for ``nthreads``
        threads: (tri_order, tri_ptr, hinge_order, hinge_ptr), slab s holding
        tri_order[tri_ptr[s]:tri_ptr[s+1]] (see the module docstring)."""
        if nthreads not in self._slabs:
            self._slabs[nthreads] = slab_schedule(self.n, self.tris, self.hinges, nthreads)
        return self._slabs[nthreads]


def slab_schedule(n: int, tris: np.ndarray, hinges: np.ndarray, nthreads: int):
    """Group elements by the vertex slab of their smallest vertex; 2 nthreads slabs
    (fewer, down to one, if an element spans more vertex indices than a slab)."""
    elems = [e for e in (tris, hinges) if len(e)]
    span = max([int((e.max(1) - e.min(1)).max()) for e in elems] + [0])
    nslab = max(1, min(2 * max(nthreads, 1), n // (span + 1)))
    width = -(-n // nslab)
    out = []
    for e in (tris, hinges):
        lo = e.min(1) if len(e) else np.zeros(0, np.int64)
        s = lo // width
        order = np.argsort(lo, kind="stable").astype(np.int64)  # by smallest vertex: slabs, and locality
        ptr = np.concatenate([[0], np.cumsum(np.bincount(s, minlength=nslab))]).astype(np.int64)
        out += [order, ptr]
    return tuple(out)


def block_pattern(n: int, a: np.ndarray, b: np.ndarray):
    """Vertex-block BSR pattern of an n x n block matrix with 3x3 blocks at the
    (a, b) pairs (duplicates allowed; the diagonal is always included).
    Returns (keys, vptr, vcols) with keys = a n + b of the stored blocks, sorted."""
    ar = np.arange(n)
    keys = np.unique(np.concatenate([np.asarray(a, np.int64).ravel() * n + np.asarray(b, np.int64).ravel(),
                                     ar * n + ar]))
    pa = keys // n
    deg = np.bincount(pa, minlength=n)
    vptr = np.concatenate([[0], np.cumsum(deg)])
    return keys, vptr.astype(np.int64), (keys % n).astype(np.int64)


def block_index(keys: np.ndarray, n: int, a, b) -> np.ndarray:
    """Index k of the stored block (a, b) (see :func:`block_pattern`)."""
    return np.searchsorted(keys, np.asarray(a, np.int64) * n + b).astype(np.int64)


def block_base(keys: np.ndarray, n: int, a, b) -> np.ndarray:
    """Data offset 9k of the stored block (a, b)."""
    return 9 * block_index(keys, n, a, b)


def scalar_entries(vptr: np.ndarray, vcols: np.ndarray):
    """Scalar (row, column) of every data entry of a BSR pattern, in data order
    (entry 9k + 3r + c of block k = (a, b) is (3a + r, 3b + c))."""
    a = np.repeat(np.arange(len(vptr) - 1), np.diff(vptr))
    r = np.repeat(np.arange(3), 3)
    c = np.tile(np.arange(3), 3)
    rows = 3 * a[:, None] + r[None, :]
    cols = 3 * np.asarray(vcols)[:, None] + c[None, :]
    return rows.ravel(), cols.ravel()


def build_pattern(n: int, tris: np.ndarray, hinges: np.ndarray) -> Pattern:
    """BSR pattern of the 3N x 3N matrices and per-element block offsets."""
    ii, jj = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    hi, hj = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    a = np.concatenate([tris[:, ii.ravel()].ravel(), hinges[:, hi.ravel()].ravel()])
    b = np.concatenate([tris[:, jj.ravel()].ravel(), hinges[:, hj.ravel()].ravel()])
    keys, vptr, vcols = block_pattern(n, a, b)
    ar = np.arange(n)
    tri_base = block_base(keys, n, tris[:, :, None], tris[:, None, :])
    hinge_base = (block_base(keys, n, hinges[:, :, None], hinges[:, None, :]) if len(hinges)
                  else np.zeros((0, 4, 4), np.int64))
    diag_base = block_base(keys, n, ar, ar)
    return Pattern(n, vptr, vcols, tri_base, hinge_base.reshape(-1, 4, 4), diag_base, tris, hinges)


@njit(cache=True, inline="always")
def _triangle_into(e, x, v, tris, g, area, mu, lam, beta_m, c_damp, c_stiff, project, want_matrix, tri_base,
                   data, fK, fL, Kv, xs, vl, sm, grad, H, G, Fs, Bs, CBs):
    """Membrane triangle e: adds K_e, L_e = beta_m Hmat v, (dK/du)_e v and
    (c_stiff + c_damp beta_m) Hmat + c_stiff G (x) I3 into the global arrays; returns W_e.
    ``H`` (3,3) is scratch for one block of Hmat, ``sm`` (9,) for Hmat v."""
    for i in range(3):
        for a in range(3):
            xs[i, a] = x[tris[e, i], a]
            vl[3 * i + a] = v[tris[e, i], a]
    W = stvk_element(xs, g[e], area[e], mu, lam, project, grad, G, Fs, Bs, CBs)
    cm = c_stiff + c_damp * beta_m
    sm[:] = 0.0
    for i in range(3):
        for j in range(3):
            for a in range(3):
                s = 0.0
                for b in range(3):
                    h = material_block(Bs, CBs, i, j, a, b)
                    H[a, b] = h
                    s += h * vl[3 * j + b]
                sm[3 * i + a] += s
            if want_matrix:
                b0 = tri_base[e, i, j]
                gs = c_stiff * G[i, j]
                for r in range(3):
                    for c in range(3):
                        data[b0 + 3 * r + c] += cm * H[r, c]
                    data[b0 + 4 * r] += gs
    for i in range(3):
        vi = tris[e, i]
        for a in range(3):
            p = 3 * i + a
            sg = G[i, 0] * vl[a] + G[i, 1] * vl[3 + a] + G[i, 2] * vl[6 + a]
            fK[vi, a] += grad[p]
            fL[vi, a] += beta_m * sm[p]
            Kv[vi, a] += sm[p] + sg
    return W


@njit(cache=True, inline="always")
def _hinge_into(e, x, v, hinges, kh, theta0, beta_b, c_damp, c_stiff, project, want_matrix, hinge_base,
                data, fK, fL, Kv, xh, vh, gradh, hess, gth, Hth, work):
    """Bending hinge e: adds K_e, the damping force beta_b 2k grad(theta) theta_dot,
    (dK/du)_e v and c_stiff (dK/du)_e + c_damp beta_b 2k g g^T into the global arrays;
    returns W_e."""
    k = kh[e]
    cd = 2.0 * k * beta_b
    if project:
        # Gauss-Newton hinge: dK/du = 2k g g^T (rank one), no 12x12 Hessian needed
        theta = dihedral_gradient(x, hinges[e, 0], hinges[e, 1], hinges[e, 2], hinges[e, 3], gth)
        dth = theta - theta0[e]
        if dth > np.pi:
            dth -= 2.0 * np.pi
        elif dth < -np.pi:
            dth += 2.0 * np.pi
        thdot = 0.0
        for i in range(4):
            vi = hinges[e, i]
            thdot += gth[3 * i] * v[vi, 0] + gth[3 * i + 1] * v[vi, 1] + gth[3 * i + 2] * v[vi, 2]
        ck = 2.0 * k * dth
        cl = cd * thdot
        cv = 2.0 * k * thdot
        for i in range(4):
            vi = hinges[e, i]
            for a in range(3):
                gp = gth[3 * i + a]
                fK[vi, a] += ck * gp
                fL[vi, a] += cl * gp
                Kv[vi, a] += cv * gp
        if want_matrix:
            cc = c_stiff * 2.0 * k + c_damp * cd
            for i in range(4):
                for j in range(4):
                    b0 = hinge_base[e, i, j]
                    for r in range(3):
                        gr = cc * gth[3 * i + r]
                        for c in range(3):
                            data[b0 + 3 * r + c] += gr * gth[3 * j + c]
        return k * dth * dth
    for i in range(4):
        for a in range(3):
            xh[i, a] = x[hinges[e, i], a]
            vh[3 * i + a] = v[hinges[e, i], a]
    W = hinge_element(xh, k, theta0[e], project, gradh, hess, gth, Hth, work)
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
            for j in range(4):
                b0 = hinge_base[e, i, j]
                for r in range(3):
                    for c in range(3):
                        data[b0 + 3 * r + c] += c_stiff * hess[3 * i + r, 3 * j + c] + \
                            c_damp * cd * gth[3 * i + r] * gth[3 * j + c]
    return W


@njit(cache=True, parallel=True)
def assemble_kernel(x, v, tris, g, area, mu, lam, beta_m,
                    hinges, kh, theta0, beta_b, mass, alpha,
                    c_mass, c_damp, c_stiff, project, want_matrix,
                    vptr, tri_base, hinge_base, diag_base, tri_order, tri_ptr, hinge_order, hinge_ptr,
                    data, fK, fL, Kv):
    """One pass over all elements (slab-parallel, see the module docstring).

    Accumulates K(u) = dW/du into fK, L(v) into fL, (dK/du) v into Kv and, when
    ``want_matrix``, the matrix  c_mass M + c_damp dL/dv + c_stiff dK/du  into
    ``data`` (the resolvent matrix of seed eq 7 for c = (1, tau, tau^2)).
    Returns the elastic energy W."""
    n = x.shape[0]
    nslab = tri_ptr.shape[0] - 1
    for i in prange(n):  # vertex terms: mass damping alpha M v, c_mass M + c_damp alpha M
        for a in range(3):
            fK[i, a] = 0.0
            fL[i, a] = alpha * mass[i] * v[i, a]
            Kv[i, a] = 0.0
        if want_matrix:
            for t in range(9 * vptr[i], 9 * vptr[i + 1]):
                data[t] = 0.0
            b0 = diag_base[i]
            for r in range(3):
                data[b0 + 4 * r] = (c_mass + c_damp * alpha) * mass[i]
    Ws = np.zeros(nslab)
    for phase in range(2):
        for js in prange((nslab - phase + 1) // 2):
            s = phase + 2 * js
            xs = np.empty((3, 3))
            vl = np.empty(9)
            sm = np.empty(9)
            grad = np.empty(9)
            H = np.empty((3, 3))
            G = np.empty((3, 3))
            Fs = np.empty((3, 2))
            Bs = np.empty((3, 3, 3))
            CBs = np.empty((3, 3, 3))
            W = 0.0
            for t in range(tri_ptr[s], tri_ptr[s + 1]):
                W += _triangle_into(tri_order[t], x, v, tris, g, area, mu, lam, beta_m, c_damp, c_stiff, project,
                                    want_matrix, tri_base, data, fK, fL, Kv, xs, vl, sm, grad, H, G, Fs, Bs, CBs)
            xh = np.empty((4, 3))
            vh = np.empty(12)
            gradh = np.empty(12)
            hess = np.empty((12, 12))
            gth = np.empty(12)
            Hth = np.zeros((12, 12))
            work = np.empty((4, 9, 9))
            for t in range(hinge_ptr[s], hinge_ptr[s + 1]):
                e = hinge_order[t]
                if kh[e] != 0.0:
                    W += _hinge_into(e, x, v, hinges, kh, theta0, beta_b, c_damp, c_stiff, project, want_matrix,
                                     hinge_base, data, fK, fL, Kv, xh, vh, gradh, hess, gth, Hth, work)
            Ws[s] = W
    return Ws.sum()


@dataclass
class Evaluation:
    energy: float
    K: np.ndarray  # (N,3) internal elastic force K(u) (= dW/du)
    L: np.ndarray  # (N,3) damping force L(v)
    Kv: np.ndarray  # (N,3) (dK/du) v
    matrix: sp.bsr_matrix | None  # data shared with the operator when evaluate(copy=False)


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
        tri_order, tri_ptr, hinge_order, hinge_ptr = p.slabs(numba.get_num_threads())
        W = assemble_kernel(np.ascontiguousarray(x, float), np.ascontiguousarray(v, float), self.tris, self.g,
                            self.area, self.mu, self.lam, self.beta_m, self.hinges, self.kh, self.theta0,
                            self.beta_b, self.mass, self.alpha, float(c_mass), float(c_damp), float(c_stiff),
                            proj, bool(want_matrix), p.vptr, p.tri_base, p.hinge_base, p.diag_base,
                            tri_order, tri_ptr, hinge_order, hinge_ptr, self._data, self._fK, self._fL, self._Kv)
        mat = None
        if want_matrix:
            mat = p.matrix(self._data.copy() if copy else self._data)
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
        return self.evaluate(x, np.zeros_like(x), 0.0, 0.0, 1.0, True, project).matrix.tocsr()

    def damping_matrix(self, x) -> sp.csr_matrix:
        """dL/dv at x (seed eq 6); L is linear in v at fixed u."""
        return self.evaluate(x, np.zeros_like(x), 0.0, 1.0, 0.0, True).matrix.tocsr()

    def mass_vector(self) -> np.ndarray:
        return np.repeat(self.mass, 3)
