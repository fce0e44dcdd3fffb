"""Time stepping: the linearised backward-Euler resolvent step (seed eqs 2-9)
and an explicit symplectic Euler step for comparison.

Seed eq 7 (with the mass matrix M of the lumped discretisation),

    [ I         -tau I           ] [du]         [ v[n]                   ]
    [ tau dK/du  M + tau dL/dv   ] [dv] = tau   [ f[n+1] - K[n] - L[n]   ]

has first row du = tau (v[n] + dv); substituting it in the second row leaves one
sparse symmetric system in dv,

    (M + tau dL/dv + tau^2 dK/du) dv = tau (f[n+1] - K[n] - L[n] - tau dK/du v[n]),

solved by a preconditioned conjugate gradient with Baraff-Witkin constraint
filtering (pinned / prescribed vertices: all three components of dv fixed;
contact vertices: the normal component fixed) or by a sparse LU factorisation
of the same system with the constraints eliminated. Then u[n+1] = u[n] + du,
v[n+1] = v[n] + dv (seed eqs 8-9).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

from .multigrid import _inv3_spd, block_row, bsr_matvec, vcycle

FREE, FIXED, NORMAL = 0, 1, 2


@dataclass
class Constraints:
    """Per-vertex velocity constraints for one step: ``kind`` FREE/FIXED/NORMAL,
    ``normal`` (N,3) unit normals of NORMAL vertices, ``z`` (N,3) the prescribed
    part of dv (full vector for FIXED, along the normal for NORMAL)."""

    kind: np.ndarray
    normal: np.ndarray
    z: np.ndarray

    @classmethod
    def free(cls, n: int) -> "Constraints":
        return cls(np.zeros(n, np.int8), np.zeros((n, 3)), np.zeros((n, 3)))


# ----------------------------------------------------------- pure formulas
def resolvent_rhs(tau: float, f_ext: np.ndarray, K: np.ndarray, L: np.ndarray, Kv: np.ndarray) -> np.ndarray:
    """Right-hand side of the dv system: tau (f[n+1] - K[n] - L[n] - tau dK/du v[n])
    (seed eq 7, second row after eliminating du with the first row)."""
    return tau * (f_ext - K - L - tau * Kv)


def displacement_increment(tau: float, v: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """du = tau (v[n] + dv) (seed eq 7, first row)."""
    return tau * (v + dv)


def advance(u: np.ndarray, v: np.ndarray, du: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u[n+1] = u[n] + du, v[n+1] = v[n] + dv (seed eqs 8-9)."""
    return u + du, v + dv


def symplectic_euler_velocity(tau: float, v: np.ndarray, mass: np.ndarray, f_ext, K, L) -> np.ndarray:
    """Explicit (symplectic) Euler: v[n+1] = v[n] + tau M^-1 (f[n] - K(u[n]) - L(v[n]))."""
    return v + tau * (f_ext - K - L) / mass[:, None]


def mode_energy_ratio(omega: float, tau: float) -> float:
    """Energy ratio per backward-Euler step of an undamped linear mode, 1/(1 + omega^2 tau^2)."""
    return 1.0 / (1.0 + (omega * tau) ** 2)


# ----------------------------------------------------------- numba kernels
@njit(cache=True)
def _filter(kind, normal, r):
    """Baraff-Witkin filter S r (in place): FIXED -> 0, NORMAL -> (I - n n^T) r."""
    for i in range(kind.shape[0]):
        k = kind[i]
        if k == 1:
            r[3 * i] = 0.0
            r[3 * i + 1] = 0.0
            r[3 * i + 2] = 0.0
        elif k == 2:
            d = r[3 * i] * normal[i, 0] + r[3 * i + 1] * normal[i, 1] + r[3 * i + 2] * normal[i, 2]
            r[3 * i] -= d * normal[i, 0]
            r[3 * i + 1] -= d * normal[i, 1]
            r[3 * i + 2] -= d * normal[i, 2]


@njit(cache=True)
def _constraint_reaction(vptr, vcols, data, dv, b, rows, out):
    """out_a = (A dv - b)_a for the constrained vertices a in ``rows`` (the constraint impulse)."""
    for a in rows:
        s0, s1, s2 = block_row(vptr, vcols, data, dv, a)
        out[3 * a] = s0 - b[3 * a]
        out[3 * a + 1] = s1 - b[3 * a + 1]
        out[3 * a + 2] = s2 - b[3 * a + 2]


@njit(cache=True)
def _block_jacobi(data, diag_base):
    """Inverses of the 3x3 diagonal blocks (block-Jacobi preconditioner)."""
    n = diag_base.shape[0]
    P = np.empty((n, 3, 3))
    for i in range(n):
        _inv3_spd(data, diag_base[i], P, i)
    return P


@njit(cache=True)
def _precond(P, r, out):
    for i in range(P.shape[0]):
        for a in range(3):
            out[3 * i + a] = P[i, a, 0] * r[3 * i] + P[i, a, 1] * r[3 * i + 1] + P[i, a, 2] * r[3 * i + 2]


@njit(cache=True)
def pcg_filtered(vptr, vcols, data, b, z, kind, normal, diag_base, tol, maxit, x0):
    """Modified PCG of Baraff & Witkin (1998, sec. 5.3): solves A x = b on the
    free subspace with x = z on the constrained one, block-Jacobi preconditioner,
    started from the filtered guess z + S x0 (warm start). Converged when the
    preconditioned residual norm is below tol times that of S b.
    Returns (x, iterations, relative residual)."""
    n = b.shape[0]
    P = _block_jacobi(data, diag_base)
    g = x0.copy()
    _filter(kind, normal, g)
    x = z + g
    q = np.empty(n)
    s = np.empty(n)
    r = np.empty(n)
    c = np.empty(n)
    bsr_matvec(vptr, vcols, data, x, q)
    for i in range(n):
        r[i] = b[i] - q[i]
    _filter(kind, normal, r)
    fb = b.copy()
    _filter(kind, normal, fb)
    _precond(P, fb, s)
    delta0 = 0.0
    for i in range(n):
        delta0 += fb[i] * s[i]
    _precond(P, r, c)
    _filter(kind, normal, c)
    delta = 0.0
    for i in range(n):
        delta += r[i] * c[i]
    it = 0
    if delta0 <= 0.0:
        return x, 0, 0.0
    tol2 = tol * tol * delta0
    while delta > tol2 and it < maxit:
        bsr_matvec(vptr, vcols, data, c, q)
        _filter(kind, normal, q)
        cq = 0.0
        for i in range(n):
            cq += c[i] * q[i]
        if cq <= 0.0:
            break
        alpha = delta / cq
        for i in range(n):
            x[i] += alpha * c[i]
            r[i] -= alpha * q[i]
        _precond(P, r, s)
        dnew = 0.0
        for i in range(n):
            dnew += r[i] * s[i]
        beta = dnew / delta
        for i in range(n):
            c[i] = s[i] + beta * c[i]
        _filter(kind, normal, c)
        delta = dnew
        it += 1
    return x, it, np.sqrt(max(delta, 0.0) / delta0)


@njit(cache=True)
def _jacobi_norm2(P, r):
    """r^T P r for the block-diagonal P (N,3,3): the residual norm of the stopping test."""
    s = 0.0
    for i in range(P.shape[0]):
        r0, r1, r2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
        s += r0 * (P[i, 0, 0] * r0 + P[i, 0, 1] * r1 + P[i, 0, 2] * r2) \
            + r1 * (P[i, 1, 0] * r0 + P[i, 1, 1] * r1 + P[i, 1, 2] * r2) \
            + r2 * (P[i, 2, 0] * r0 + P[i, 2, 1] * r1 + P[i, 2, 2] * r2)
    return s


@njit(cache=True)
def _mg_start(vptr, vcols, data, b, z, kind, normal, P, x0, x, r, fb):
    """x = z + S x0, r = S (b - A x), fb = S b; returns (fb^T P fb, r^T P r)."""
    g = x0.copy()
    _filter(kind, normal, g)
    for i in range(x.shape[0]):
        x[i] = z[i] + g[i]
    bsr_matvec(vptr, vcols, data, x, r)
    for i in range(x.shape[0]):
        r[i] = b[i] - r[i]
        fb[i] = b[i]
    _filter(kind, normal, r)
    _filter(kind, normal, fb)
    return _jacobi_norm2(P, fb), _jacobi_norm2(P, r)


@njit(cache=True)
def _mg_cg_update(vptr, vcols, Af, P, delta, c, q, x, r):
    """q = A_f c (= S A c for the filtered direction c), x += alpha c, r -= alpha q
    with alpha = delta / c.q; returns (c.q, r^T P r)."""
    bsr_matvec(vptr, vcols, Af, c, q)
    cq = 0.0
    for i in range(c.shape[0]):
        cq += c[i] * q[i]
    if cq <= 0.0:
        return cq, 0.0
    alpha = delta / cq
    for i in range(c.shape[0]):
        x[i] += alpha * c[i]
        r[i] -= alpha * q[i]
    return cq, _jacobi_norm2(P, r)


@njit(cache=True)
def _mg_cg_direction(kind, normal, delta, s, r, c):
    """c = S (s + beta c), beta = (r.s) / delta; returns r.s."""
    dnew = 0.0
    for i in range(s.shape[0]):
        dnew += r[i] * s[i]
    beta = dnew / delta if delta != 0.0 else 0.0
    for i in range(s.shape[0]):
        c[i] = s[i] + beta * c[i]
    _filter(kind, normal, c)
    return dnew


@njit(cache=True)
def _mg_pcg_loop(vptr, vcols, Af, P, kind, normal, x, r, tol2, crit, maxit, h):
    """The iterations of :func:`pcg_multigrid` (``h``: the V-cycle hierarchy,
    :meth:`Multigrid.hierarchy`); returns (iterations, r^T P r)."""
    n = x.shape[0]
    s = np.empty(n)
    q = np.empty(n)
    c = np.zeros(n)
    delta = 1.0
    it = 0
    while crit > tol2 and it < maxit:
        vcycle(r, s, *h)
        delta = _mg_cg_direction(kind, normal, delta, s, r, c)  # c = 0 at the start: beta irrelevant
        if delta <= 0.0:
            break
        cq, crit = _mg_cg_update(vptr, vcols, Af, P, delta, c, q, x, r)
        if cq <= 0.0:
            break
        it += 1
    return it, crit


def pcg_multigrid(mg, vptr, vcols, data, b, z, kind, normal, diag_base, tol, maxit, x0):
    """The modified PCG of :func:`pcg_filtered` with the aggregation multigrid
    V-cycle of :mod:`mpsflow.shell.multigrid` (built on A_f = S A S + (I - S), exact
    every step) as preconditioner; the CG products use A_f too (A_f c = S A c for
    a filtered c). Stopping test unchanged: the block-Jacobi norm of the filtered
    residual below tol times that of S b. Returns (x, iterations, relative residual)."""
    if not mg.levels:  # mesh too small for a coarse level: the multigrid is block Jacobi
        return pcg_filtered(vptr, vcols, data, b, z, kind, normal, diag_base, tol, maxit, x0)
    n = b.shape[0]
    P = _block_jacobi(data, diag_base)
    x = np.empty(n)
    r = np.empty(n)
    fb = np.empty(n)
    delta0, crit = _mg_start(vptr, vcols, data, b, z, kind, normal, P, x0, x, r, fb)
    if delta0 <= 0.0:
        return x, 0, 0.0
    tol2 = tol * tol * delta0
    it = 0
    if crit > tol2:
        mg.update(data, kind, normal)
        it, crit = _mg_pcg_loop(vptr, vcols, mg.Af, P, kind, normal, x, r, tol2, crit, maxit, mg.hierarchy())
        if crit > tol2 and it < maxit:
            # breakdown (preconditioner not positive definite, e.g. rho underestimated):
            # sharpen rho for the next steps and finish with block-Jacobi PCG from x
            mg.estimate_rho(20)
            x, it2, res = pcg_filtered(vptr, vcols, data, b, z, kind, normal, diag_base, tol, maxit - it, x)
            return x, it + it2, res
    return x, it, np.sqrt(max(crit, 0.0) / delta0)


# --------------------------------------------------------------- solvers
def filter_matrix(cons: Constraints) -> sp.csr_matrix:
    """Block-diagonal projector S (I for free, 0 for fixed, I - n n^T for contact)."""
    n = len(cons.kind)
    blocks = np.zeros((n, 3, 3))
    blocks[cons.kind == FREE] = np.eye(3)
    m = cons.kind == NORMAL
    nn = cons.normal[m]
    blocks[m] = np.eye(3) - nn[:, :, None] * nn[:, None, :]
    return sp.bsr_matrix((blocks, np.arange(n), np.arange(n + 1)), shape=(3 * n, 3 * n)).tocsr()


def solve_direct(A: sp.csr_matrix, b: np.ndarray, cons: Constraints) -> np.ndarray:
    """Sparse LU of the constrained system: dv = z + S y with
    (S A S + (I - S)) y = S (b - A z). Pure pin/prescribed constraints are
    eliminated by indexing instead (smaller system)."""
    z = cons.z.ravel()
    A = A.tocsr()
    if not np.any(cons.kind == NORMAL):
        free = np.repeat(cons.kind == FREE, 3)
        x = z.copy()
        if not free.any():
            return x
        Aff = A[free][:, free].tocsc()
        rhs = b[free] - A[free] @ z
        lu = spla.splu(Aff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        x[free] = lu.solve(rhs)
        return x
    S = filter_matrix(cons)
    I = sp.identity(A.shape[0], format="csr")
    A2 = (S @ A @ S + (I - S)).tocsc()
    rhs = S @ (b - A @ z)
    lu = spla.splu(A2, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    return z + S @ lu.solve(rhs)


@dataclass
class StepResult:
    du: np.ndarray
    dv: np.ndarray
    iterations: int
    residual: float
    t_assemble: float
    t_solve: float
    reaction: np.ndarray  # (N,3) constraint impulse A dv - b on constrained vertices


def implicit_step(op, u: np.ndarray, v: np.ndarray, f_ext: np.ndarray, tau: float, cons: Constraints,
                  linear: str = "cg", tol: float = 1e-6, maxit: int = 1000,
                  extra_damping: np.ndarray | None = None, guess: np.ndarray | None = None,
                  preconditioner: str = "multigrid") -> StepResult:
    """One linearised backward-Euler step (seed eqs 2-7) -> (du, dv).

    ``extra_damping`` (N,3,3) optional per-vertex damping blocks (e.g. linearised
    air drag) added to dL/dv; their force is already part of ``f_ext``. ``guess``
    (N,3) warm start of the CG iteration (e.g. the previous dv). ``preconditioner``
    of the CG: "multigrid" (aggregation V-cycle, :mod:`mpsflow.shell.multigrid`)
    or "jacobi" (3x3 block Jacobi)."""
    import time

    t0 = time.perf_counter()
    x = op.X + u
    ev = op.evaluate(x, v, c_mass=1.0, c_damp=tau, c_stiff=tau * tau, want_matrix=True, copy=False)
    A = ev.matrix
    data = A.data.reshape(-1)  # the operator's BSR data (shared)
    if extra_damping is not None:
        p = op.pattern
        _add_vertex_blocks(data, p.diag_base, extra_damping, tau)
    b = resolvent_rhs(tau, f_ext, ev.K, ev.L, ev.Kv).ravel()
    t1 = time.perf_counter()
    z = np.ascontiguousarray(cons.z.ravel())
    if linear == "cg":
        p = op.pattern
        x0 = np.zeros_like(b) if guess is None else np.ascontiguousarray(guess, float).ravel()
        if preconditioner == "multigrid":
            dv, it, res = pcg_multigrid(op.multigrid(), p.vptr, p.vcols, data, b, z, cons.kind, cons.normal,
                                        p.diag_base, tol, maxit, x0)
        elif preconditioner == "jacobi":
            dv, it, res = pcg_filtered(p.vptr, p.vcols, data, b, z, cons.kind, cons.normal,
                                       p.diag_base, tol, maxit, x0)
        else:
            raise ValueError(f"unknown preconditioner {preconditioner!r}")
    elif linear == "direct":
        dv = solve_direct(A, b, cons)
        it, res = 0, 0.0
    else:
        raise ValueError(f"unknown linear solver {linear!r}")
    t2 = time.perf_counter()
    reaction = np.zeros_like(b)
    rows = np.flatnonzero(cons.kind != FREE)
    if len(rows):
        p = op.pattern
        _constraint_reaction(p.vptr, p.vcols, data, dv, b, rows, reaction)
    dv = dv.reshape(-1, 3)
    du = displacement_increment(tau, v, dv)
    return StepResult(du, dv, int(it), float(res), t1 - t0, t2 - t1, reaction.reshape(-1, 3))


@njit(cache=True)
def _add_vertex_blocks(data, diag_base, blocks, scale):
    for i in range(blocks.shape[0]):
        for r in range(3):
            for c in range(3):
                data[diag_base[i] + 3 * r + c] += scale * blocks[i, r, c]


def explicit_velocity(op, u, v, f_ext, tau, cons: Constraints) -> np.ndarray:
    """Symplectic Euler velocity update with constraints applied to the new velocity."""
    ev = op.evaluate(op.X + u, v, want_matrix=False, copy=False)
    vn = symplectic_euler_velocity(tau, v, op.mass, f_ext, ev.K, ev.L)
    fixed = cons.kind == FIXED
    vn[fixed] = v[fixed] + cons.z[fixed]
    m = cons.kind == NORMAL
    if m.any():
        nrm = cons.normal[m]
        target = np.einsum("ij,ij->i", v[m] + cons.z[m], nrm)
        vn[m] += (target - np.einsum("ij,ij->i", vn[m], nrm))[:, None] * nrm
    return vn
