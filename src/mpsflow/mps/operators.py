"""MPS discrete operators, one formula per function (seed eqs 18, 19 and the weight function).

All kernels loop over a neighbour list ``(ptr, end, idx)``: the neighbours of i are
``idx[ptr[i]:end[i]]`` (``NeighborList.full`` or its prefix ``NeighborList.short``, from
:class:`mpsflow.neighbors.NeighborList`), and test the true distance against their own radius
``re``; ``period`` gives the periodic lengths (0 = open axis).
``src`` masks the particles that contribute, ``dst`` the particles computed.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from ..jit import CHUNKS, FASTMATH, ONE, PARALLEL, chunk_count, chunk_range, unsigned
from ..neighbors import distance2, min_image, offset_and_distance2


@nb.njit(cache=True, inline="always")
def weight_inside(r, re):
    """The MPS weight's formula re/r - 1 (Koshizuka & Oka 1996), without its range 0 < r < re
    (``weight`` and ``weight_r2`` apply it, one with a branch, one by a selected zero)."""
    return re / r - 1.0


@nb.njit(cache=True, inline="always")
def weight(r, re):
    """MPS weight w(r) = re/r - 1 for 0 < r < re, else 0 (Koshizuka & Oka 1996)."""
    if r < re and r > 0.0:
        return weight_inside(r, re)
    return 0.0


@nb.njit(cache=True, inline="always")
def weight_r2(r2, re):
    """The weight w from the squared distance r2: the same value as :func:`weight`, taken without
    a branch (the square root and the division for every pair, then 0 selected outside
    0 < r < re), so that a pair loop compiled with ``jit.FASTMATH`` runs four pairs at a time.
    (In a loop that does not vectorise, a branch that skips the square root for the pairs beyond
    re is the faster: 1.48x on the viscous Laplacian, twenty-fourth session.)"""
    w = weight_inside(np.sqrt(r2), re)
    return w if (r2 < re * re) & (r2 > 0.0) else 0.0


@nb.njit(cache=True, inline="always")
def inverse_small(m, det_min, inv):
    """inv = m^-1 for the dim x dim (2 or 3) matrix m, by its adjugate, if det m > det_min;
    returns whether it was inverted (inv untouched otherwise)."""
    if m.shape[0] == 2:
        det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
        if not det > det_min:
            return False
        inv[0, 0] = m[1, 1] / det
        inv[0, 1] = -m[0, 1] / det
        inv[1, 0] = -m[1, 0] / det
        inv[1, 1] = m[0, 0] / det
        return True
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    if not det > det_min:
        return False
    inv[0, 0] = c00 / det
    inv[1, 0] = c01 / det
    inv[2, 0] = c02 / det
    inv[0, 1] = (m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]) / det
    inv[1, 1] = (m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]) / det
    inv[2, 1] = (m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]) / det
    inv[0, 2] = (m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]) / det
    inv[1, 2] = (m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]) / det
    inv[2, 2] = (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) / det
    return True


@nb.njit(cache=True, inline="always")
def inverse_moment_2d(m00, m01, m11):
    """The inverse (l00, l01, l11) of the symmetric moment matrix [[m00, m01], [m01, m11]] of the
    renormalisation, by its adjugate, and True where det > 1e-3 (``inverse_small``'s test); the
    identity and False where the matrix is near singular (the row falls back to eq 19)."""
    det = m00 * m11 - m01 * m01
    if det > 1e-3:
        return m11 / det, -m01 / det, m00 / det, True
    return 1.0, 0.0, 1.0, False


@nb.njit(cache=True, inline="always")
def inverse_moment_3d(m00, m01, m02, m11, m12, m22):
    """The inverse (l00, l01, l02, l11, l12, l22) of the symmetric 3x3 moment matrix (upper triangle
    m00 .. m22) by its adjugate, and True where det > 1e-3; the identity and False where it is near
    singular (as ``inverse_moment_2d``)."""
    c00 = m11 * m22 - m12 * m12
    c01 = m12 * m02 - m01 * m22
    c02 = m01 * m12 - m11 * m02
    det = m00 * c00 + m01 * c01 + m02 * c02
    if det > 1e-3:
        return (c00 / det, c01 / det, c02 / det, (m00 * m22 - m02 * m02) / det, (m01 * m02 - m00 * m12) / det,
                (m00 * m11 - m01 * m01) / det, True)
    return 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, False


@nb.njit(cache=True, inline="always")
def add_moment(m, d, w, r2, coef):
    """m += coef w d (x) d / |d|^2: one neighbour's term of the moment matrix
    (d/n0) sum_j w_ij r_ij (x) r_ij / |r_ij|^2 whose inverse renormalises eq 19."""
    for a in range(d.shape[0]):
        for b in range(d.shape[0]):
            m[a, b] += coef * w * d[a] * d[b] / r2


@nb.njit(cache=True, inline="always")
def separation(pos, i, j, period, d):
    """d = r_j - r_i (minimum image, written into d, 2 or 3 components); returns |d|^2."""
    dx = min_image(pos[j, 0] - pos[i, 0], period[0])
    dy = min_image(pos[j, 1] - pos[i, 1], period[1])
    d[0] = dx
    d[1] = dy
    if d.shape[0] == 2:
        return dx * dx + dy * dy
    dz = min_image(pos[j, 2] - pos[i, 2], period[2])
    d[2] = dz
    return dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def explicit_prediction(pos, vel, lap, gravity, nu, fluid, dt):
    """Eqs 23-24 on the ``fluid`` particles, in place: V* = V[n] + tau (nu <lap V[n]> + g),
    U* = U[n] + tau V* (``lap`` = <lap V[n]>, ignored when nu = 0). One compiled pass instead of
    numpy's masked copies (about 0.7 ms a step at 7 k particles)."""
    n, dim = pos.shape
    for i in range(n):
        if not fluid[i]:
            continue
        for a in range(dim):
            acc = gravity[a] + nu * lap[i, a] if nu > 0.0 else gravity[a]
            vel[i, a] += dt * acc
            pos[i, a] += dt * vel[i, a]


@nb.njit(cache=True)
def apply_velocity_correction(pos, vel, dv, fluid, dt):
    """Eqs 25 and 27 on the ``fluid`` particles, in place: V[n+1] = V* + V', U[n+1] = U* + tau V';
    V' is set to 0 off the fluid."""
    n, dim = pos.shape
    for i in range(n):
        for a in range(dim):
            if fluid[i]:
                vel[i, a] += dv[i, a]
                pos[i, a] += dt * dv[i, a]
            else:
                dv[i, a] = 0.0


def lattice_constants(dim: int, re: float, spacing: float = 1.0) -> tuple[float, float]:
    """Reference number density n0 = sum_j w(|r_j|) and lambda (seed eq 18) on a full lattice.

    lambda = sum_j |r_j|^2 w(|r_j|) / sum_j w(|r_j|), over the square/cubic lattice of
    spacing l0 around a particle (the initial arrangement).
    """
    m = int(np.ceil(re / spacing)) + 1
    g = np.arange(-m, m + 1) * spacing
    pts = np.stack(np.meshgrid(*([g] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    r = np.sqrt((pts**2).sum(axis=1))
    r = r[(r > 0) & (r < re)]
    w = re / r - 1.0
    n0 = float(w.sum())
    lam = float((r**2 * w).sum() / n0)
    return n0, lam


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def number_density_and_count(pos, ptr, end, idx, re, period):
    """(n_i, c_i) in one pass: the particle number density n_i = sum_{j != i} w(|r_ij|) (all
    particle kinds; Koshizuka & Oka 1996) and the number c_i of particles within re, itself
    excluded (the "count" free-surface test needs both at the same positions). The pair loop
    has no branch (``jit.FASTMATH``)."""
    n = pos.shape[0]
    out = np.zeros(n)
    cnt = np.zeros(n, np.int64)
    nc = chunk_count(n)
    re2 = re * re
    for b in nb.prange(nc):  # spread blocks: the particles without a row (dummies) are numbered last
        first, last = chunk_range(b, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            s = 0.0
            c = 0
            for q in range(ptr[i], end[i]):
                r2 = distance2(pos, i, idx[q], period)
                s += weight_r2(r2, re)
                c += (r2 < re2) & (r2 > 0.0)
            out[i] = s
            cnt[i] = c
    return out, cnt


def number_density_count_and_divergence(pos, ptr, end, idx, re, u, re_div, coef, src, dst, period):
    """(n_i, c_i, <div u>_i) in one pass over the neighbour list: the particle number density
    n_i = sum_{j != i} w(|r_ij|) (all particle kinds; Koshizuka & Oka 1996), the number c_i of
    particles within re, itself excluded (the "count" free-surface test needs both at the same
    positions), and on the ``dst`` particles the divergence model of eq 19's inner-product form
    over the ``src`` neighbours within re_div,

        <div u>_i = (d/n0) sum_j (u_j - u_i) . r_ij / |r_ij|^2 w(r_ij),  ``coef`` = d/n0,

    zero off ``dst``. The step's source (eq 41's right side, ``MPSSimulation.source``) takes its
    divergence of V* at U* with n* in this one pass (2D 5 k 0.73x, 3D 100 k 0.76-0.79x the time of
    the two passes, twenty-third session). The divergence's weight is taken apart even where
    re_div = re (the default re_number_density = re_gradient): in the vectorised loop the shared
    weight, selected, ran no faster (2D 5 k, twenty-fifth session); so is the divergence on the
    rows off ``dst`` (kept zero there), which costs no measurable time and spares a second loop.
    ``number_density_and_count`` and ``divergence`` are the two passes: each part alone runs
    faster in its own kernel (the number density 0.70x, the divergence 0.79x at 2D 5 k).

    2D and 3D are separate compiled kernels, written out and without a branch in the pair loop
    (a neighbour outside ``src`` adds a zero weight), so that each runs four pairs at a time
    (``jit.FASTMATH``; a load under a dimension test inside the loop kept it scalar) and a case
    compiles only its own (both in one kernel: 2 s more of cold compile)."""
    kernel = _number_density_count_and_divergence_2d if pos.shape[1] == 2 else _number_density_count_and_divergence_3d
    return kernel(pos, ptr, end, idx, re, u, re_div, coef, src, dst, period)


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _number_density_count_and_divergence_2d(pos, ptr, end, idx, re, u, re_div, coef, src, dst, period):
    """``number_density_count_and_divergence`` in 2D."""
    n = pos.shape[0]
    out = np.zeros(n)
    cnt = np.zeros(n, np.int64)
    div = np.zeros(n)
    nc = chunk_count(n)
    re2 = re * re
    for b in nb.prange(nc):  # spread blocks: the particles without a row (dummies) are numbered last
        first, last = chunk_range(b, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            s = 0.0
            c = 0
            sd = 0.0
            xi = pos[i, 0]
            yi = pos[i, 1]
            for q in range(ptr[i], end[i]):  # the divergence summed on every row, kept on dst's
                j = idx[q]
                dx = min_image(pos[j, 0] - xi, period[0])
                dy = min_image(pos[j, 1] - yi, period[1])
                r2 = dx * dx + dy * dy
                s += weight_r2(r2, re)
                c += (r2 < re2) & (r2 > 0.0)
                wd = weight_r2(r2, re_div)
                sd += divergence_term_2d(u, i, j, dx, dy, wd if src[j] else 0.0, r2)
            out[i] = s
            cnt[i] = c
            if dst[i]:
                div[i] = coef * sd
    return out, cnt, div


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _number_density_count_and_divergence_3d(pos, ptr, end, idx, re, u, re_div, coef, src, dst, period):
    """``number_density_count_and_divergence`` in 3D."""
    n = pos.shape[0]
    out = np.zeros(n)
    cnt = np.zeros(n, np.int64)
    div = np.zeros(n)
    nc = chunk_count(n)
    re2 = re * re
    for b in nb.prange(nc):  # spread blocks: the particles without a row (dummies) are numbered last
        first, last = chunk_range(b, n, nc)
        for i in range(np.uint64(first), np.uint64(last)):
            s = 0.0
            c = 0
            sd = 0.0
            xi = pos[i, 0]
            yi = pos[i, 1]
            zi = pos[i, 2]
            for q in range(ptr[i], end[i]):  # as the 2D kernel's
                j = idx[q]
                dx = min_image(pos[j, 0] - xi, period[0])
                dy = min_image(pos[j, 1] - yi, period[1])
                dz = min_image(pos[j, 2] - zi, period[2])
                r2 = dx * dx + dy * dy + dz * dz
                s += weight_r2(r2, re)
                c += (r2 < re2) & (r2 > 0.0)
                wd = weight_r2(r2, re_div)
                sd += divergence_term_3d(u, i, j, dx, dy, dz, wd if src[j] else 0.0, r2)
            out[i] = s
            cnt[i] = c
            if dst[i]:
                div[i] = coef * sd
    return out, cnt, div


def number_density(pos, ptr, end, idx, re, period):
    """Particle number density n_i = sum_{j != i} w(|r_ij|) (all particle kinds)."""
    return number_density_and_count(pos, ptr, end, idx, re, period)[0]


def neighbor_count(pos, ptr, end, idx, re, period):
    """Number of particles (all kinds) within re of each particle, itself excluded."""
    return number_density_and_count(pos, ptr, end, idx, re, period)[1]


def laplacian(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """Laplacian model, seed eq 18: <lap phi>_i = (2d / (lambda n0)) sum_j (phi_j - phi_i) w(r_ij).

    ``coef`` = 2d/(lambda n0); ``phi`` is (N, k) (k components); rows not in ``dst`` are 0.
    The 2D velocity's (k = 2) and the other shapes' are separate compiled kernels (a case compiles
    only its own).
    """
    kernel = _laplacian_2d if pos.shape[1] == 2 and phi.shape[1] == 2 else _laplacian_nd
    return kernel(pos, phi, ptr, end, idx, re, coef, src, dst, period)


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _laplacian_2d(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """``laplacian`` of a 2D vector field in 2D, its sums held in scalars; the pair loop has no
    branch (a pair outside re or a neighbour outside ``src`` adds its value times a selected zero
    weight: the fields are finite), so that it runs four pairs at a time (``jit.FASTMATH``; a
    selected zero term instead of a zero weight keeps LLVM from vectorising the sum)."""
    n = pos.shape[0]
    out = np.zeros((n, 2))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            s0 = 0.0
            s1 = 0.0
            xi = pos[i, 0]
            yi = pos[i, 1]
            p0 = phi[i, 0]
            p1 = phi[i, 1]
            for q in range(ptr[i], end[i]):
                j = idx[q]
                dx = min_image(pos[j, 0] - xi, period[0])
                dy = min_image(pos[j, 1] - yi, period[1])
                w = weight_r2(dx * dx + dy * dy, re)
                w = w if src[j] else 0.0
                s0 += (phi[j, 0] - p0) * w
                s1 += (phi[j, 1] - p1) * w
            out[i, 0] = s0 * coef
            out[i, 1] = s1 * coef
    return out


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _laplacian_nd(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """``laplacian`` in any dimension, of any number of components (the 3D velocity's sums in scalars)."""
    n, dim = pos.shape
    k = phi.shape[1]
    out = np.zeros((n, k))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            if k == 3 and dim == 3:  # the 3D velocity's
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for q in range(ptr[i], end[i]):  # no branch (as _laplacian_2d's)
                    j = idx[q]
                    w = weight_r2(distance2(pos, i, j, period), re)
                    w = w if src[j] else 0.0
                    s0 += (phi[j, 0] - phi[i, 0]) * w
                    s1 += (phi[j, 1] - phi[i, 1]) * w
                    s2 += (phi[j, 2] - phi[i, 2]) * w
                out[i, 0] = s0 * coef
                out[i, 1] = s1 * coef
                out[i, 2] = s2 * coef
                continue
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = distance2(pos, i, j, period)
                if not r2 < re * re:  # a branch: this loop does not vectorise
                    continue
                w = weight_r2(r2, re)
                if w == 0.0:
                    continue
                for m in range(k):
                    out[i, m] += (phi[j, m] - phi[i, m]) * w
            for m in range(k):
                out[i, m] *= coef
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def laplacian_corrected(pos, phi, grad, ptr, end, idx, re, src, dst, period):
    """Laplacian model with the first-moment correction and the local second moment (an opt-in
    replacement of seed eq 18 for the viscous term, ``solver.viscous_laplacian = "corrected"``):

        <lap phi>_i = 2d sum_j w(r_ij) (phi_j - phi_i - r_ij . grad_i phi) / sum_j w(r_ij) |r_ij|^2

    ``grad`` (N, k, d) is a first-order consistent gradient of ``phi`` (N, k) at the particles (the
    renormalised gradient). On the regular lattice this is eq 18 (sum_j w r^2 = lambda n0 and
    sum_j w r_ij = 0 there). Eq 18 on a disordered arrangement answers a linear field with
    (2d/(lambda n0)) sum_j w r_ij . grad phi, a particle-scale term of order (disorder) |grad phi| / l0
    that grows under refinement; subtracting r_ij . grad_i phi removes it (exact for linear phi on
    any arrangement, and for isotropic quadratics where the second moment is isotropic); the
    local normalisation follows the local number density (Brookshaw 1985's normalisation)."""
    n, dim = pos.shape
    k = phi.shape[1]
    out = np.zeros((n, k))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        d = np.empty(dim)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            mom = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = separation(pos, i, j, period, d)
                if not r2 < re * re:  # a branch: this loop does not vectorise
                    continue
                w = weight_r2(r2, re)
                if w == 0.0:
                    continue
                mom += w * r2
                for m in range(k):
                    lin = 0.0
                    for a in range(dim):
                        lin += d[a] * grad[i, m, a]
                    out[i, m] += (phi[j, m] - phi[i, m] - lin) * w
            if mom > 0.0:
                for m in range(k):
                    out[i, m] *= 2.0 * dim / mom
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def gradient(pos, phi, ptr, end, idx, re, coef, src, dst, period, use_min):
    """Gradient model, seed eq 19: <grad phi>_i = (d/n0) sum_j (phi_j - phi^_i) r_ij / |r_ij|^2 w(r_ij).

    ``coef`` = d/n0. With ``use_min`` phi^_i = min(phi_i, min_j phi_j) over the
    neighbours within re (Koshizuka & Oka's stabilised pressure gradient, always
    repulsive); otherwise phi^_i = phi_i, the plain eq 19.
    """
    n, dim = pos.shape
    out = np.zeros((n, dim))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        d = np.empty(dim)  # scratch, one per block of particles
        g = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            ref = phi[i]
            if use_min:
                for q in range(ptr[i], end[i]):
                    j = idx[q]
                    if not src[j] or phi[j] >= ref:
                        continue
                    r2 = distance2(pos, i, j, period)
                    if r2 < re * re:
                        ref = phi[j]
            g[:] = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = separation(pos, i, j, period, d)
                if not r2 < re * re:  # a branch: this loop does not vectorise
                    continue
                w = weight_r2(r2, re)
                if w == 0.0:
                    continue
                f = (phi[j] - ref) * w / r2
                for a in range(dim):
                    g[a] += f * d[a]
            for a in range(dim):
                out[i, a] = coef * g[a]
    return out


@nb.njit(cache=True, inline="always")
def close_separation(pos, i, j, period, dist, e):
    """e = r_j - r_i (minimum image); returns |e| when 0 < |e| < dist, else 0 (the pair test of
    the collision model and of dynamic stabilisation)."""
    if e.shape[0] == 2:  # 2D: e written only for a close pair (most are not)
        dx = min_image(pos[j, 0] - pos[i, 0], period[0])
        dy = min_image(pos[j, 1] - pos[i, 1], period[1])
        r2 = dx * dx + dy * dy
        if r2 >= dist * dist or r2 == 0.0:
            return 0.0
        e[0] = dx
        e[1] = dy
        return np.sqrt(r2)
    r2 = separation(pos, i, j, period, e)
    if r2 >= dist * dist or r2 == 0.0:
        return 0.0
    return np.sqrt(r2)


@nb.njit(cache=True, parallel=PARALLEL)
def collide(pos, vel, ptr, end, idx, dist, restitution, moving, solid, dt, period):
    """Collision model: particles of ``moving`` closer than ``dist`` and approaching exchange
    momentum with restitution e: equal masses between moving particles, infinite mass for
    ``solid`` ones (walls do not move); positions move by dt times the velocity change. Jacobi-style (reads the old velocities), so the
    result does not depend on the order of the particles. Returns the number of contacts."""
    n, dim = pos.shape
    newv = vel.copy()
    hits = np.zeros(n, np.int64)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        e = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not moving[i]:
                continue
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not (moving[j] or solid[j]):
                    continue
                r = close_separation(pos, i, j, period, dist, e)
                if r == 0.0:
                    continue
                vn = 0.0
                for a in range(dim):
                    e[a] /= r
                    vn += (vel[i, a] - vel[j, a]) * e[a]
                if vn > 0.0:
                    imp = (1.0 + restitution) * vn * (0.5 if moving[j] else 1.0)
                    for a in range(dim):
                        newv[i, a] -= imp * e[a]
                    hits[i] += 1
    total = 0
    for i in range(n):  # serial: a light pass whose parallel form (and the sum's) cost 1 s of compile
        total += hits[i]
        if moving[i]:
            for a in range(dim):
                pos[i, a] += (newv[i, a] - vel[i, a]) * dt
                vel[i, a] = newv[i, a]
    return total


@nb.njit(cache=True, parallel=PARALLEL)
def weighted_average(points, pos, values, re, src, period):
    """MPS-weighted mean of ``values`` over ``src`` particles within re of each point
    (sum w v / sum w; 0 where no particle is near). Used by pressure probes."""
    m = points.shape[0]
    n, dim = pos.shape
    out = np.zeros(m)
    for p in range(m):
        num = np.zeros(n)
        den = np.zeros(n)
        for i in nb.prange(n):
            if not src[i]:
                continue
            r2 = 0.0
            for a in range(dim):
                d = min_image(pos[i, a] - points[p, a], period[a])
                r2 += d * d
            if not r2 < re * re:  # num[i], den[i] stay 0 (and no square root beyond re)
                continue
            w = weight_r2(r2, re)
            num[i] = w * values[i]
            den[i] = w
        s = den.sum()
        out[p] = num.sum() / s if s > 0 else 0.0
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def neighbor_offset(pos, ptr, end, idx, re, src, dst, period):
    """|sum_j (r_j - r_i)| over ``src`` neighbours within re: ~0 inside a full
    neighbourhood, large (several l0) where one side is missing (a free surface).
    Used by the distribution free-surface criterion (Khayyer et al. 2009; MPS-Basic)."""
    n, dim = pos.shape
    out = np.zeros(n)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        s = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            s[:] = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = distance2(pos, i, j, period)
                if r2 < re * re:
                    for a in range(dim):
                        s[a] += min_image(pos[j, a] - pos[i, a], period[a])
            t = 0.0
            for a in range(dim):
                t += s[a] * s[a]
            out[i] = np.sqrt(t)
    return out


@nb.njit(cache=True, inline="always")
def divergence_term(u, i, j, dx, dy, dz, w, r2):
    """One neighbour's term of eq 19's inner-product divergence, (u_j - u_i) . r_ij w / |r_ij|^2
    (r_ij = (dx, dy) in 2D, (dx, dy, dz) in 3D), for ``divergence`` and
    ``number_density_count_and_divergence``."""
    if u.shape[1] == 2:
        return divergence_term_2d(u, i, j, dx, dy, w, r2)
    return divergence_term_3d(u, i, j, dx, dy, dz, w, r2)


@nb.njit(cache=True, inline="always")
def divergence_term_2d(u, i, j, dx, dy, w, r2):
    """``divergence_term`` of a 2D field, without the test of its width (a pair loop with a load
    under that test does not vectorise)."""
    dot = (u[j, 0] - u[i, 0]) * dx + (u[j, 1] - u[i, 1]) * dy
    return dot * w / (r2 if r2 > 0.0 else 1.0)  # w = 0 at r = 0: a zero, not 0/0, where the loop has no branch


@nb.njit(cache=True, inline="always")
def divergence_term_3d(u, i, j, dx, dy, dz, w, r2):
    """``divergence_term`` of a 3D field (as ``divergence_term_2d``)."""
    dot = (u[j, 0] - u[i, 0]) * dx + (u[j, 1] - u[i, 1]) * dy + (u[j, 2] - u[i, 2]) * dz
    return dot * w / (r2 if r2 > 0.0 else 1.0)


@nb.njit(cache=True, parallel=PARALLEL)
def divergence(pos, u, ptr, end, idx, re, coef, src, dst, period):
    """Divergence model (the inner product form of eq 19):
    <div u>_i = (d/n0) sum_j (u_j - u_i) . r_ij / |r_ij|^2 w(r_ij); ``coef`` = d/n0."""
    n = pos.shape[0]
    out = np.zeros(n)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            s = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                dx, dy, dz, r2 = offset_and_distance2(pos, i, j, period)
                if not r2 < re * re:  # a branch: this loop does not vectorise
                    continue
                w = weight_r2(r2, re)
                if w > 0.0:
                    s += divergence_term(u, i, j, dx, dy, dz, w, r2)
            out[i] = coef * s
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def divergence_renormalised(pos, u, ptr, end, idx, re, coef, src, dst, period):
    """Renormalised divergence model, the trace of the renormalised velocity gradient:
    <div u>_i = tr(L_i T_i), T_i = (d/n0) sum_j r_ij (x) (u_j - u_i) w(r_ij) / |r_ij|^2, with the
    moment matrix inverse L_i of ``gradient_renormalised`` (exact for a linear u at any
    positions); eq 19's inner-product form (``divergence``) where the moment matrix is near
    singular (det < 1e-3)."""
    n, dim = pos.shape
    out = np.zeros(n)
    for i in nb.prange(n):
        if not dst[i]:
            continue
        d = np.empty(dim)
        t = np.zeros((dim, dim))
        m = np.zeros((dim, dim))
        L = np.empty((dim, dim))
        for q in range(ptr[i], end[i]):
            j = idx[q]
            if not src[j]:
                continue
            r2 = separation(pos, i, j, period, d)
            w = weight(np.sqrt(r2), re)
            if w == 0.0:
                continue
            for a in range(dim):
                for b in range(dim):
                    t[a, b] += coef * d[a] * (u[j, b] - u[i, b]) * w / r2
            add_moment(m, d, w, r2, coef)
        s = 0.0
        if inverse_small(m, 1e-3, L):  # trace(L T)
            for a in range(dim):
                for b in range(dim):
                    s += L[a, b] * t[b, a]
        else:
            for a in range(dim):
                s += t[a, a]
        out[i] = s
    return out


def gradient_block_storage(cap, dim):
    """(col, val) for ``gradient_matrix_blocks``: cap int32 columns and (cap, dim) float32 entries."""
    return np.empty(cap, np.int32), np.empty((cap, dim), np.float32)


def gradient_matrix_blocks(pos, ptr, end, idx, re, coef, rows, start, unknown, src, renorm, period, col, val):
    """The gradient of the velocity correction as a sparse matrix over the unknowns, in blocks: the
    renormalised model (``gradient_renormalised``: L_i times eq 19 with phi^_i = phi_i) on the rows
    with ``renorm[i]``, the plain eq 19 on the others. Row r belongs to particle i = rows[r];
    <grad P>_i = sum_k val[k, :] P[col[k]] over k in [start[r], stop[r]) (``start`` from the
    caller: each row has room for its neighbour list and its diagonal). Neighbours with
    unknown[j] < 0 hold P = 0 (free surface) and add only to the diagonal term, stored last.
    Writes the entries into the caller's ``col`` (int32, >= start[-1] long: unknowns < 2^31, 4 B an
    entry less at 1.3 M particles) and ``val`` (float32, (start[-1], dim): 8 B an entry less, the
    products sum in float64), made by numpy so that they lie in huge pages (a numba array of this
    size is a fresh mmap of 4 KB pages each step: 75 k page faults at 1.3 M particles). Returns stop.

    The 2D and 3D rows are separate compiled kernels written out in scalars, so that a case compiles
    only its own (the two in one kernel cost 11 s of cold compile); the 3D rows written out took
    0.65-0.8x the time of the generic loops over the axes (3D 100 k, sixteenth session), the same
    bits."""
    start = unsigned(start)  # the entry positions k unsigned: no wraparound test on each write
    if pos.shape[1] == 2:
        return _gradient_matrix_blocks_2d(pos, ptr, end, idx, re, coef, rows, start, unknown, src, renorm, period,
                                          col, val)
    return _gradient_matrix_blocks_3d(pos, ptr, end, idx, re, coef, rows, start, unknown, src, renorm, period,
                                      col, val)


@nb.njit(cache=True, inline="always")
def _row_scratch(ptr, end, rows, lo, hi, width):
    """A chunk's scratch for the rows lo..hi-1 (particles rows[r]): ``width`` float64 values and the
    neighbour's index for each entry of the longest of their neighbour lists."""
    longest = np.int64(0)
    for r in range(lo, hi):
        i = rows[r]
        longest = max(longest, np.int64(end[i] - ptr[i]))
    return np.empty((longest, width)), np.empty(longest, np.uint32)


@nb.njit(cache=True, parallel=PARALLEL)
def _gradient_matrix_blocks_2d(pos, ptr, end, idx, re, coef, rows, start, unknown, src, renorm, period, col, val):
    """``gradient_matrix_blocks`` in 2D, row by row (``_gradient_block_row_2d``)."""
    nr = rows.shape[0]
    stop = np.empty(nr, np.int64)
    nc = chunk_count(nr)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, nr, nc)
        geo, nbr = _row_scratch(ptr, end, rows, lo, hi, 3)
        for r in range(lo, hi):
            stop[r] = _gradient_block_row_2d(pos, ptr, end, idx, re, coef, rows[r], start[r], unknown, src,
                                             renorm[rows[r]], period, col, val, geo, nbr)
    return stop


@nb.njit(cache=True, inline="always")
def _gradient_block_row_2d(pos, ptr, end, idx, re, coef, i, k, unknown, src, renorm, period, col, val, geo, nbr):
    """Row r (particle i) of ``gradient_matrix_blocks`` from entry k on, in 2D, with the moment matrix
    and its inverse in scalars; returns the row's stop. One pass over the neighbour list keeps each
    neighbour within re (r_ij, f = coef w / |r_ij|^2, j) in the chunk's scratch ``geo``, ``nbr``
    (``_row_scratch``); the moment matrix (its upper triangle: it is symmetric) and the entries are
    then summed from it, so each square root, weight and division is taken once a neighbour, not
    twice (2D 5 k: 0.77x the time with the same bits) or seven times (0.6x)."""
    xi = pos[i, 0]
    yi = pos[i, 1]
    n = np.uint64(0)
    for q in range(ptr[i], end[i]):
        j = idx[q]
        if not src[j]:
            continue
        dx = min_image(pos[j, 0] - xi, period[0])
        dy = min_image(pos[j, 1] - yi, period[1])
        r2 = dx * dx + dy * dy
        w = weight(np.sqrt(r2), re)
        if w == 0.0:
            continue
        geo[n, 0] = dx
        geo[n, 1] = dy
        geo[n, 2] = coef * w / r2
        nbr[n] = j
        n += ONE
    l00 = 1.0
    l01 = 0.0
    l11 = 1.0
    if renorm:
        m00 = 0.0
        m01 = 0.0
        m11 = 0.0
        for t in range(n):
            dx = geo[t, 0]
            dy = geo[t, 1]
            f = geo[t, 2]
            m00 += f * dx * dx
            m01 += f * dx * dy
            m11 += f * dy * dy
        l00, l01, l11, _ = inverse_moment_2d(m00, m01, m11)
    g0 = 0.0
    g1 = 0.0
    for t in range(n):
        dx = geo[t, 0]
        dy = geo[t, 1]
        f = geo[t, 2]
        e0 = l00 * dx + l01 * dy
        e1 = l01 * dx + l11 * dy
        g0 -= f * e0
        g1 -= f * e1
        uj = unknown[nbr[t]]
        if uj >= 0:
            val[k, 0] = f * e0
            val[k, 1] = f * e1
            col[k] = uj
            k += ONE
    if unknown[i] >= 0:
        col[k] = unknown[i]
        val[k, 0] = g0
        val[k, 1] = g1
        k += ONE
    return k


@nb.njit(cache=True, parallel=PARALLEL)
def _gradient_matrix_blocks_3d(pos, ptr, end, idx, re, coef, rows, start, unknown, src, renorm, period, col, val):
    """``gradient_matrix_blocks`` in 3D, row by row (``_gradient_block_row_3d``)."""
    nr = rows.shape[0]
    stop = np.empty(nr, np.int64)
    nc = chunk_count(nr)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, nr, nc)
        geo, nbr = _row_scratch(ptr, end, rows, lo, hi, 4)
        for r in range(lo, hi):
            stop[r] = _gradient_block_row_3d(pos, ptr, end, idx, re, coef, rows[r], start[r], unknown, src,
                                             renorm[rows[r]], period, col, val, geo, nbr)
    return stop


@nb.njit(cache=True, inline="always")
def _gradient_block_row_3d(pos, ptr, end, idx, re, coef, i, k, unknown, src, renorm, period, col, val, geo, nbr):
    """Row r (particle i) of ``gradient_matrix_blocks`` from entry k on, in 3D, with the moment matrix
    and its inverse in scalars (the inverse as ``inverse_small``'s); returns the row's stop. The
    neighbours within re are kept in ``geo``, ``nbr`` as in ``_gradient_block_row_2d`` (3D 100 k:
    0.69x the time with the same bits, before the divisions were made one)."""
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    n = np.uint64(0)
    for q in range(ptr[i], end[i]):
        j = idx[q]
        if not src[j]:
            continue
        dx = min_image(pos[j, 0] - xi, period[0])
        dy = min_image(pos[j, 1] - yi, period[1])
        dz = min_image(pos[j, 2] - zi, period[2])
        r2 = dx * dx + dy * dy + dz * dz
        w = weight(np.sqrt(r2), re)
        if w == 0.0:
            continue
        geo[n, 0] = dx
        geo[n, 1] = dy
        geo[n, 2] = dz
        geo[n, 3] = coef * w / r2
        nbr[n] = j
        n += ONE
    l00 = 1.0
    l01 = 0.0
    l02 = 0.0
    l11 = 1.0
    l12 = 0.0
    l22 = 1.0
    if renorm:
        m00 = 0.0
        m01 = 0.0
        m02 = 0.0
        m11 = 0.0
        m12 = 0.0
        m22 = 0.0
        for t in range(n):
            dx = geo[t, 0]
            dy = geo[t, 1]
            dz = geo[t, 2]
            f = geo[t, 3]
            m00 += f * dx * dx
            m01 += f * dx * dy
            m02 += f * dx * dz
            m11 += f * dy * dy
            m12 += f * dy * dz
            m22 += f * dz * dz
        l00, l01, l02, l11, l12, l22, _ = inverse_moment_3d(m00, m01, m02, m11, m12, m22)
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for t in range(n):
        dx = geo[t, 0]
        dy = geo[t, 1]
        dz = geo[t, 2]
        f = geo[t, 3]
        e0 = l00 * dx + l01 * dy + l02 * dz
        e1 = l01 * dx + l11 * dy + l12 * dz
        e2 = l02 * dx + l12 * dy + l22 * dz
        g0 -= f * e0
        g1 -= f * e1
        g2 -= f * e2
        uj = unknown[nbr[t]]
        if uj >= 0:
            val[k, 0] = f * e0
            val[k, 1] = f * e1
            val[k, 2] = f * e2
            col[k] = uj
            k += ONE
    if unknown[i] >= 0:
        col[k] = unknown[i]
        val[k, 0] = g0
        val[k, 1] = g1
        val[k, 2] = g2
        k += ONE
    return k


def compacted_block_rows(col, val, start, stop):
    """The rows of ``gradient_matrix_blocks`` moved together into new arrays: (col, val, start, stop)
    with row r at start[r] = the sum of the rows' lengths before it, stop[r] its end. Each row was
    written into room for its whole short neighbour list (2.6x its entries in 3D, 1.6x in 2D);
    contiguous, the CG's products stream through 2.5x fewer cache lines (3D dam break, 545 k
    entries: 0.41x the time of G^T G x; 2D: no change). The copy runs in parallel, row blocks
    into their places (an in-place move must run serially, row by row: 30 ms a step at 3D 100 k),
    and the room the rows had is freed with the old arrays."""
    lens = stop - start[:-1]
    new_start = np.zeros(stop.shape[0] + 1, np.int64)
    np.cumsum(lens, out=new_start[1:])
    new_col, new_val = gradient_block_storage(int(new_start[-1]), val.shape[1])
    _copy_block_rows(col, val, unsigned(start), unsigned(stop), unsigned(new_start), new_col, new_val)
    return new_col, new_val, new_start, new_start[1:]  # row r ends where row r + 1 starts


@nb.njit(cache=True, parallel=PARALLEL)
def _copy_block_rows(col, val, start, stop, new_start, new_col, new_val):
    """Row r's entries start[r]:stop[r] to new_start[r]:new_start[r + 1], the rows in parallel."""
    nr = stop.shape[0]
    dim = val.shape[1]
    for c in nb.prange(CHUNKS):
        lo, hi = (nr * c) // CHUNKS, (nr * (c + 1)) // CHUNKS
        for r in range(np.uint64(lo), np.uint64(hi)):
            k = new_start[r]
            for q in range(start[r], stop[r]):
                new_col[k] = col[q]
                for a in range(dim):
                    new_val[k, a] = val[q, a]
                k += ONE


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def blocks_apply(col, val, start, stop, x):
    """(G x)[r, :] = sum_k val[k, :] x[col[k]]: the block matrix of ``gradient_matrix_blocks``."""
    nr = stop.shape[0]
    dim = val.shape[1]
    out = np.zeros((nr, dim))
    for r in nb.prange(nr):
        if dim == 2:  # the sums in scalars, 2D or 3D (a loop over the axes as the fallback cost compile time)
            g0 = 0.0
            g1 = 0.0
            for k in range(start[r], stop[r]):
                xc = x[col[k]]
                g0 += val[k, 0] * xc
                g1 += val[k, 1] * xc
            out[r, 0] = g0
            out[r, 1] = g1
        else:  # 3D
            g0 = 0.0
            g1 = 0.0
            g2 = 0.0
            for k in range(start[r], stop[r]):
                xc = x[col[k]]
                g0 += val[k, 0] * xc
                g1 += val[k, 1] * xc
                g2 += val[k, 2] * xc
            out[r, 0] = g0
            out[r, 1] = g1
            out[r, 2] = g2
    return out


# row chunks of the block products' scatters: each accumulates into a buffer of its own, and the
# buffers are summed in chunk order, so the result does not depend on the thread count
SCATTER_CHUNKS = 4


@nb.njit(cache=True, inline="always")
def _chunk_rows(nr, c):
    return (nr * c) // SCATTER_CHUNKS, (nr * (c + 1)) // SCATTER_CHUNKS


@nb.njit(cache=True, parallel=PARALLEL)
def _sum_chunks(buf):
    """The column sums of ``buf``'s SCATTER_CHUNKS rows, each row summed in chunk order; ``buf`` is
    left zero (see ``scatter_buffer``)."""
    m = buf.shape[1]
    out = np.empty(m)
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        for j in range(np.uint64(lo), np.uint64(hi)):
            s = 0.0
            for t in range(SCATTER_CHUNKS):
                s += buf[t, j]
                buf[t, j] = 0.0
            out[j] = s
    return out


def scatter_buffer(m):
    """The block products' workspace, one row of m per row chunk (SCATTER_CHUNKS), made by numpy
    (huge pages) and reused over a solve's iterations: made inside each product it was a fresh
    42 MB mmap per CG iteration at 1.3 M particles (306 k page faults a step, 0.7 s). It is made
    zero and each product leaves it zero: the pass that sums the chunks' rows clears them as it
    reads them, so no product clears it first (one write pass over SCATTER_CHUNKS x m fewer)."""
    return np.zeros((SCATTER_CHUNKS, m))


@nb.njit(cache=True, parallel=PARALLEL)
def _scatter_columns(col, val, start, stop, y, squares, buf):
    """sum over the entries k of each column c (row r) of val[k, :] . y[r, :], or of |val[k, :]|^2
    with ``squares``: a scatter of each row chunk into a row of ``buf`` of its own
    (SCATTER_CHUNKS x m, zero on entry and left zero: a ``scatter_buffer``)."""
    nr = stop.shape[0]
    dim = val.shape[1]
    for t in nb.prange(SCATTER_CHUNKS):
        bt = buf[t]
        lo, hi = _chunk_rows(nr, t)
        for r in range(lo, hi):
            if dim == 2:  # written out (the same operations in the same order)
                y0 = 0.0 if squares else y[r, 0]
                y1 = 0.0 if squares else y[r, 1]
                for k in range(start[r], stop[r]):
                    v0 = val[k, 0]
                    v1 = val[k, 1]
                    s = 0.0
                    if squares:  # the products in float64 (as val[k] * y[r] is)
                        s += v0 * np.float64(v0)
                        s += v1 * np.float64(v1)
                    else:
                        s += v0 * y0
                        s += v1 * y1
                    bt[col[k]] += s
            else:  # 3D
                y0 = 0.0 if squares else y[r, 0]
                y1 = 0.0 if squares else y[r, 1]
                y2 = 0.0 if squares else y[r, 2]
                for k in range(start[r], stop[r]):
                    v0 = val[k, 0]
                    v1 = val[k, 1]
                    v2 = val[k, 2]
                    s = 0.0
                    if squares:
                        s += v0 * np.float64(v0)
                        s += v1 * np.float64(v1)
                        s += v2 * np.float64(v2)
                    else:
                        s += v0 * y0
                        s += v1 * y1
                        s += v2 * y2
                    bt[col[k]] += s
    return _sum_chunks(buf)


def blocks_apply_transpose(col, val, start, stop, y, buf):
    """G^T y for the block matrix G of ``gradient_matrix_blocks`` (no column lists), its m columns
    those of ``buf``, a ``scatter_buffer(m)`` (zero, left zero)."""
    return _scatter_columns(col, val, start, stop, y, False, buf)


@nb.njit(cache=True, inline="always")
def _normal_rows(col, val, start, stop, x, lo, hi, bt):
    """bt[col[k]] += val[k, :] . (G x)_r over the rows lo..hi-1 and their entries k: the scatter of
    ``blocks_normal_apply``, with (G x)_r held in scalars (2D and 3D written out: a dim-vector
    made per chunk and indexed in the loop cost 2.3x the time of the whole product). (G x)_r's
    loop is a plain sum, which ``jit.FASTMATH`` lets LLVM vectorise and split into independent
    chains itself (until the twenty-fourth session the 2D sum was split by hand into its even
    and odd entries, two chains: 0.85x the one chain's time then); the scatter stays scalar."""
    if val.shape[1] == 2:
        for r in range(lo, hi):
            g0 = 0.0
            g1 = 0.0
            for k in range(start[r], stop[r]):
                xa = x[col[k]]
                g0 += val[k, 0] * xa
                g1 += val[k, 1] * xa
            for k in range(start[r], stop[r]):
                bt[col[k]] += val[k, 0] * g0 + val[k, 1] * g1
    else:  # 3D: one chain (two were 1.04x at 3D 100 k, whose product waits on memory instead)
        for r in range(lo, hi):
            g0 = 0.0
            g1 = 0.0
            g2 = 0.0
            for k in range(start[r], stop[r]):
                xc = x[col[k]]
                g0 += val[k, 0] * xc
                g1 += val[k, 1] * xc
                g2 += val[k, 2] * xc
            for k in range(start[r], stop[r]):
                bt[col[k]] += val[k, 0] * g0 + val[k, 1] * g1 + val[k, 2] * g2


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def blocks_normal_apply_into(col, val, start, stop, x, damp2, buf, out):
    """out = G^T G x + damp2 x in one pass over G's entries (G as for ``blocks_apply``): each row's
    (G x)_r is formed and scattered back through the same entries at once, each of the
    SCATTER_CHUNKS row chunks into its row of ``buf`` (a ``scatter_buffer(m)``: zero, left zero), the
    rows summed in chunk order (the same answer on any thread count). Returns p . out with
    p = x, the CG's curvature, summed over fixed blocks in block order."""
    nr = stop.shape[0]
    m = x.shape[0]
    for t in nb.prange(SCATTER_CHUNKS):
        lo, hi = _chunk_rows(nr, t)
        _normal_rows(col, val, start, stop, x, lo, hi, buf[t])
    part = np.zeros(CHUNKS)
    for c in nb.prange(CHUNKS):
        lo, hi = (m * c) // CHUNKS, (m * (c + 1)) // CHUNKS
        acc = 0.0
        for j in range(np.uint64(lo), np.uint64(hi)):
            s = 0.0
            for t in range(SCATTER_CHUNKS):
                s += buf[t, j]
                buf[t, j] = 0.0  # left zero for the next product (see scatter_buffer)
            s += damp2 * x[j]
            out[j] = s
            acc += x[j] * s
        part[c] = acc
    total = 0.0
    for c in range(CHUNKS):
        total += part[c]
    return total


def blocks_normal_apply(col, val, start, stop, x, damp2, buf):
    """G^T G x + damp2 x (``blocks_normal_apply_into`` into a new array)."""
    out = np.empty(x.shape[0])
    blocks_normal_apply_into(col, val, start, stop, x, damp2, buf, out)
    return out


def blocks_column_norms2(col, val, start, stop, buf):
    """sum_r |G[r, :, c]|^2 per column c: the diagonal of G^T G (G as for ``blocks_apply``; ``buf``
    as for ``blocks_apply_transpose``)."""
    return _scatter_columns(col, val, start, stop, np.zeros((1, val.shape[1])), True, buf)


@nb.njit(cache=True, parallel=PARALLEL)
def number_density_with_gradient(pos, ptr, end, idx, re, src, dst, period):
    """(n_i, grad_i n) on the ``dst`` particles, both over the ``src`` neighbours within re, in one
    pass: n_i = sum_j w(|r_ij|) (as :func:`number_density` with src = every particle, the same
    terms, summed in another order: to rounding) and grad_i n = sum_j re r_ij / |r_ij|^3, the exact gradient of n with
    respect to r_i, pointing to the crowded side (r_ij = r_j - r_i). Zero off ``dst``."""
    n, dim = pos.shape
    nd = np.zeros(n)
    out = np.zeros((n, dim))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        d = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            s = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = separation(pos, i, j, period, d)
                if r2 >= re * re:
                    continue
                s += weight_r2(r2, re)
                if r2 == 0.0:
                    continue
                f = re / (r2 * np.sqrt(r2))
                for a in range(dim):
                    out[i, a] += f * d[a]
            nd[i] = s
    return nd, out


@nb.njit(cache=True, parallel=PARALLEL)
def deformation_jacobian(pos_old, pos_new, ptr, end, idx, re, src, dst, period):
    """det F_i of the deformation gradient F = dU*/dU[n] (seed eq 28's d U*/d alpha taken over one
    step, since Rho[n] = rho0 by eq 22), from the MPS-weighted least-squares fit over the ``src``
    neighbours within re at U[n]: F = A B^-1 with A = sum_j w_ij dU*_ij (x) dU_ij and
    B = sum_j w_ij dU_ij (x) dU_ij (dU = U_j - U_i), so det F = det A / det B. A particle with a
    degenerate neighbourhood (det B ~ 0) gets det F = 1."""
    n, dim = pos_old.shape
    out = np.ones(n)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        a = np.empty((dim, dim))
        b = np.empty((dim, dim))
        d0 = np.empty(dim)
        d1 = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            a[:] = 0.0
            b[:] = 0.0
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not src[j]:
                    continue
                r2 = 0.0
                for k in range(dim):
                    dd = min_image(pos_old[j, k] - pos_old[i, k], period[k])
                    d0[k] = dd
                    d1[k] = min_image(pos_new[j, k] - pos_new[i, k], period[k])
                    r2 += dd * dd
                if not r2 < re * re:  # a branch: this loop does not vectorise
                    continue
                w = weight_r2(r2, re)
                if w == 0.0:
                    continue
                w /= r2  # scale-free fit (each neighbour weighs by direction, as eq 19)
                for k in range(dim):
                    for m in range(dim):
                        a[k, m] += w * d1[k] * d0[m]
                        b[k, m] += w * d0[k] * d0[m]
            if dim == 2:
                da = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
                db = b[0, 0] * b[1, 1] - b[0, 1] * b[1, 0]
            else:
                da = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
                      + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
                db = (b[0, 0] * (b[1, 1] * b[2, 2] - b[1, 2] * b[2, 1]) - b[0, 1] * (b[1, 0] * b[2, 2] - b[1, 2] * b[2, 0])
                      + b[0, 2] * (b[1, 0] * b[2, 1] - b[1, 1] * b[2, 0]))
            tr = 0.0
            for k in range(dim):
                tr += b[k, k]
            if db > 1e-6 * tr ** dim:
                out[i] = da / db
    return out


@nb.njit(cache=True, inline="always")
def _gradient_renormalised_row_2d(pos, phi, ptr, end, idx, re, coef, src, period, i, out):
    """Row i of ``gradient_renormalised`` in 2D, its sums and the moment matrix held in scalars, one
    division a neighbour (instead of five) and the moment matrix's upper triangle."""
    xi = pos[i, 0]
    yi = pos[i, 1]
    g0 = 0.0
    g1 = 0.0
    m00 = 0.0
    m01 = 0.0
    m11 = 0.0
    for q in range(ptr[i], end[i]):  # no branch: runs four pairs at a time (jit.FASTMATH)
        j = idx[q]
        dx = min_image(pos[j, 0] - xi, period[0])
        dy = min_image(pos[j, 1] - yi, period[1])
        r2 = dx * dx + dy * dy
        w = weight_r2(r2, re)
        t = (w if src[j] else 0.0) / (r2 if r2 > 0.0 else 1.0)  # one division a neighbour; 0 outside re or src
        f = (phi[j] - phi[i]) * t
        g0 += f * dx
        g1 += f * dy
        t *= coef
        m00 += t * dx * dx  # the moment matrix's upper triangle (it is symmetric)
        m01 += t * dx * dy
        m11 += t * dy * dy
    l00, l01, l11, inverted = inverse_moment_2d(m00, m01, m11)
    if inverted:
        out[i, 0] = coef * (l00 * g0 + l01 * g1)
        out[i, 1] = coef * (l01 * g0 + l11 * g1)
    else:
        out[i, 0] = coef * g0
        out[i, 1] = coef * g1


def gradient_renormalised(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """First-order corrected (renormalised) gradient model:
    <grad phi>_i = L_i (d/n0) sum_j (phi_j - phi_i) r_ij / |r_ij|^2 w(r_ij),
    L_i = [(d/n0) sum_j w(r_ij) r_ij (x) r_ij / |r_ij|^2]^-1 over the ``src`` neighbours within re
    (Randles & Libersky 1996; the MPS form of Khayyer & Gotoh 2011's corrective matrix, used in
    ISPH by Lind et al. 2012). Exact for linear fields on any arrangement. Where the moment matrix
    is near singular (det < 1e-3 of its lattice value, e.g. an isolated particle) L_i = I (eq 19).

    2D and 3D are separate compiled kernels (a case compiles only its own)."""
    kernel = _gradient_renormalised_2d if pos.shape[1] == 2 else _gradient_renormalised_3d
    return kernel(pos, phi, ptr, end, idx, re, coef, src, dst, period)


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _gradient_renormalised_2d(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """``gradient_renormalised`` in 2D (``_gradient_renormalised_row_2d`` row by row)."""
    n = pos.shape[0]
    out = np.zeros((n, 2))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if dst[i]:
                _gradient_renormalised_row_2d(pos, phi, ptr, end, idx, re, coef, src, period, i, out)
    return out


@nb.njit(cache=True, parallel=PARALLEL, fastmath=FASTMATH)
def _gradient_renormalised_3d(pos, phi, ptr, end, idx, re, coef, src, dst, period):
    """``gradient_renormalised`` in 3D (``_gradient_renormalised_row_3d`` row by row)."""
    n = pos.shape[0]
    out = np.zeros((n, 3))
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if dst[i]:
                _gradient_renormalised_row_3d(pos, phi, ptr, end, idx, re, coef, src, period, i, out)
    return out


@nb.njit(cache=True, inline="always")
def _gradient_renormalised_row_3d(pos, phi, ptr, end, idx, re, coef, src, period, i, out):
    """Row i of ``gradient_renormalised`` in 3D, its sums, the moment matrix and its inverse held in
    scalars (the inverse as ``inverse_small``'s). Written out it took 0.6-0.8x the time of loops
    over the axes with scratch arrays (3D 100 k, sixteenth session, the same bits); one division a
    neighbour instead of ten, and the moment matrix's upper triangle: 0.66x (3D 100 k, twenty-third)."""
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    m00 = 0.0
    m01 = 0.0
    m02 = 0.0
    m11 = 0.0
    m12 = 0.0
    m22 = 0.0
    for q in range(ptr[i], end[i]):  # no branch: runs four pairs at a time (jit.FASTMATH)
        j = idx[q]
        dx = min_image(pos[j, 0] - xi, period[0])
        dy = min_image(pos[j, 1] - yi, period[1])
        dz = min_image(pos[j, 2] - zi, period[2])
        r2 = dx * dx + dy * dy + dz * dz
        w = weight_r2(r2, re)
        t = (w if src[j] else 0.0) / (r2 if r2 > 0.0 else 1.0)  # one division a neighbour; 0 outside re or src
        f = (phi[j] - phi[i]) * t
        g0 += f * dx
        g1 += f * dy
        g2 += f * dz
        t *= coef
        m00 += t * dx * dx  # the moment matrix's upper triangle (it is symmetric)
        m01 += t * dx * dy
        m02 += t * dx * dz
        m11 += t * dy * dy
        m12 += t * dy * dz
        m22 += t * dz * dz
    l00, l01, l02, l11, l12, l22, inverted = inverse_moment_3d(m00, m01, m02, m11, m12, m22)
    if inverted:
        out[i, 0] = coef * (l00 * g0 + l01 * g1 + l02 * g2)
        out[i, 1] = coef * (l01 * g0 + l11 * g1 + l12 * g2)
        out[i, 2] = coef * (l02 * g0 + l12 * g1 + l22 * g2)
    else:
        out[i, 0] = coef * g0
        out[i, 1] = coef * g1
        out[i, 2] = coef * g2


def near_mask(pos, ptr, end, idx, re, marked, dst, period, rows=None):
    """``dst`` particles that are ``marked`` or have a ``marked`` neighbour within re (e.g. the
    free-surface layer: the surface particles and the particles next to them). ``rows``: the
    particles that have a neighbour row (``NeighborList.active``; None: unknown). Where every
    marked particle has a row and they are under a quarter of the particles (the free surface),
    the marked rows are scanned and mark their neighbours (``_near_mask_from_marked``) instead of
    every ``dst`` row looking for a marked neighbour: the same mask, since the rows are symmetric
    (j is in i's row exactly when i is in j's, j having a row). Measured (nineteenth session):
    the four calls of a 3D 100 k step 22.9 -> 13.2 ms."""
    if rows is not None:
        seeds = np.flatnonzero(marked)
        if 4 * seeds.size < pos.shape[0] and not (marked & ~rows).any():
            return _near_mask_from_marked(pos, ptr, end, idx, re, seeds, dst, period)
    return _near_mask_of_rows(pos, ptr, end, idx, re, marked, dst, period)


@nb.njit(cache=True, parallel=PARALLEL)
def _near_mask_from_marked(pos, ptr, end, idx, re, seeds, dst, period):
    """``near_mask`` from the marked particles' rows (``seeds``, each with a row): each marks
    itself and its ``dst`` neighbours within re that have a row of their own (a particle without
    one, such as MPS's dummies, finds no marked neighbour in ``_near_mask_of_rows``). Threads may
    mark one particle together: they all write True."""
    n = pos.shape[0]
    out = np.zeros(n, np.bool_)
    m = seeds.shape[0]
    nc = chunk_count(m)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, m, nc)
        for k in range(np.uint64(lo), np.uint64(hi)):
            i = seeds[k]
            if dst[i]:
                out[i] = True
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if out[j] or not dst[j] or end[j] <= ptr[j]:
                    continue
                if distance2(pos, i, j, period) < re * re:
                    out[j] = True
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def _near_mask_of_rows(pos, ptr, end, idx, re, marked, dst, period):
    """``near_mask`` from every ``dst`` particle's row: marked itself or a marked neighbour within re."""
    n, dim = pos.shape
    out = np.zeros(n, np.bool_)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not dst[i]:
                continue
            if marked[i]:
                out[i] = True
                continue
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not marked[j]:
                    continue
                r2 = distance2(pos, i, j, period)
                if r2 < re * re:
                    out[i] = True
                    break
    return out


@nb.njit(cache=True, parallel=PARALLEL)
def dynamic_stabilization(pos, vel, ptr, end, idx, dist, moving, solid, dt, period, strength):
    """Dynamic stabilisation (DS, Tsuruta, Khayyer & Gotoh 2013, Comput. Fluids 82), pair-wise
    form: for each pair closer than ``dist`` the velocity change that restores the pair distance
    within one step, shared by mass, du_i = -sum_j m_j/(m_i + m_j) (dist - r_ij)/dt e_ij
    (e_ij = r_ij/|r_ij|, r_ij = r_j - r_i; m_j/(m_i+m_j) = 1/2 between ``moving`` particles
    of equal mass, 1 against a ``solid`` one). Jacobi-style (the old positions only); positions
    move by dt du. Momentum is conserved between moving particles. Returns the number of pairs."""
    n, dim = pos.shape
    du = np.zeros((n, dim))
    hits = np.zeros(n, np.int64)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        e = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not moving[i]:
                continue
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not (moving[j] or solid[j]):
                    continue
                r = close_separation(pos, i, j, period, dist, e)
                if r == 0.0:
                    continue
                f = strength * (0.5 if moving[j] else 1.0) * (dist - r) / dt / r
                for a in range(dim):
                    du[i, a] -= f * e[a]
                hits[i] += 1
    total = 0
    for i in range(n):  # serial, as in collide
        total += hits[i]
        if moving[i]:
            for a in range(dim):
                vel[i, a] += du[i, a]
                pos[i, a] += du[i, a] * dt
    return total


@nb.njit(cache=True, parallel=PARALLEL)
def dynamic_stabilization_affine(pos, vel, grad, graded, ptr, end, idx, dist, moving, solid, dt, period, strength,
                                 power, approach, closing):
    """Strain-aware (non-affine) dynamic stabilisation: ``dynamic_stabilization``'s pair kick,
    weighted by the fraction of the pair's relative velocity that the smooth flow does not explain,

        du_i = -sum_j m_j/(m_i + m_j) phi_ij (dist - r_ij)/dt e_ij,
        phi_ij = (|v_ij - G_ij r_ij| / (|v_ij| + |G_ij r_ij|))^power  in [0, 1]  (1 where both vanish),

    v_ij = v_j - v_i, r_ij = r_j - r_i, G_ij = (G_i + G_j)/2 the pair's mean velocity gradient
    (``grad[i, a, b]`` = d v_a / d x_b, the renormalised gradient, exact for a linear field on any
    arrangement, given on the ``graded`` particles; G_i alone against a j without one, a wall).
    The trapezoid G_ij makes G_ij r_ij the relative velocity of a smooth field to O(r^3).

    Properties: in a linear flow (v = G x + c, rigid rotation included) on any arrangement, a
    strained lattice in particular, phi = 0 to rounding and the stabilisation is silent however
    close the pairs are (their deficit is the flow's strain, not a lattice defect); where the
    velocity gradient vanishes (v_ij = 0, or G = 0 with v_ij != 0) phi = 1 and the kick is
    ``dynamic_stabilization``'s exactly. In a smooth flow phi ~ l0^2 |grad^3 v| / |grad v| plus
    the velocity's lattice-scale noise, so the effective strength falls under refinement
    (measured, docs/pressure-study.md eighth session: mean phi 0.21 / 0.19 / 0.12 in Taylor-Green
    at l0 0.04 / 0.02 / 0.01, 0.62 in still water). A ``power`` above 1 sharpens the switch (phi^power).
    phi_ij = phi_ji: momentum is conserved between moving particles. Jacobi-style;
    positions move by dt du. Returns (number of pairs within dist, sum of their phi).

    With ``closing`` only the approaching part of the non-affine relative velocity counts,
    phi_ij = (max(0, -(v_ij - G_ij r_ij) . e_ij) / (|v_ij| + |G_ij r_ij|))^power (1 where the
    denominator vanishes): a pair that the kick of the step before set apart is not kicked again.

    With ``approach`` the kick is instead capped by the pair's non-affine approach speed,
    a = -(v_ij - G_ij r_ij) . e_ij (0 if the non-affine motion separates the pair):
    the pair's relative velocity along e_ij rises by min(a, strength (dist - r_ij)/dt), shared
    as above; phi then reports min(a, .) / (strength (dist - r_ij)/dt). It only removes the
    non-affine approach of a close pair, so it cannot feed the non-affine motion it answers; a
    pair at rest (or moving affinely) is not pushed (measured: still water then fails, +-11.5%:
    the square lattice needs the push)."""
    n, dim = pos.shape
    du = np.zeros((n, dim))
    hits = np.zeros(n, np.int64)
    wsum = np.zeros(n)
    nc = chunk_count(n)
    for c in nb.prange(nc):
        e = np.empty(dim)
        lo, hi = chunk_range(c, n, nc)
        for i in range(np.uint64(lo), np.uint64(hi)):
            if not moving[i]:
                continue
            for q in range(ptr[i], end[i]):
                j = idx[q]
                if not (moving[j] or solid[j]):
                    continue
                r = close_separation(pos, i, j, period, dist, e)
                if r == 0.0:
                    continue
                both = graded[j]
                num2 = 0.0
                vr2 = 0.0
                gr2 = 0.0
                for a in range(dim):
                    gr = 0.0
                    for b in range(dim):
                        gab = 0.5 * (grad[i, a, b] + grad[j, a, b]) if both else grad[i, a, b]
                        gr += gab * e[b]
                    vr = vel[j, a] - vel[i, a]
                    num2 += (vr - gr) * (vr - gr)
                    vr2 += vr * vr
                    gr2 += gr * gr
                if approach:
                    wn = 0.0  # (v_ij - G_ij r_ij) . e_ij |r_ij|
                    for a in range(dim):
                        gr = 0.0
                        for b in range(dim):
                            gab = 0.5 * (grad[i, a, b] + grad[j, a, b]) if both else grad[i, a, b]
                            gr += gab * e[b]
                        wn += (vel[j, a] - vel[i, a] - gr) * e[a]
                    kick = strength * (dist - r) / dt
                    cap = -wn / r
                    phi = min(cap, kick) / kick if cap > 0.0 else 0.0
                else:
                    den = np.sqrt(vr2) + np.sqrt(gr2)
                    if closing and den > 0.0:
                        wn = 0.0
                        for a in range(dim):
                            gr = 0.0
                            for b in range(dim):
                                gab = 0.5 * (grad[i, a, b] + grad[j, a, b]) if both else grad[i, a, b]
                                gr += gab * e[b]
                            wn += (vel[j, a] - vel[i, a] - gr) * e[a]
                        phi = min(1.0, max(0.0, -wn / r) / den) ** power
                    else:
                        phi = min(1.0, np.sqrt(num2) / den) ** power if den > 0.0 else 1.0
                f = strength * (0.5 if moving[j] else 1.0) * phi * (dist - r) / dt / r
                for a in range(dim):
                    du[i, a] -= f * e[a]
                hits[i] += 1
                wsum[i] += phi
    total = 0
    for i in range(n):  # serial, as in collide
        total += hits[i]
        if moving[i]:
            for a in range(dim):
                vel[i, a] += du[i, a]
                pos[i, a] += du[i, a] * dt
    return total, wsum.sum()
