"""Element forces of the thin elastic body and their analytic Fréchet derivatives.

Sign convention (seed eq 1): ``K(u)`` and ``L(v)`` are the *internal* force
vectors that appear on the left-hand side, ``M dv/dt + K(u) + L(v) = f``:
K(u) = dW/du (gradient of the elastic energy W) and L(v) the damping force that
resists strain rates. The Fréchet derivatives dK/du (the elastic Hessian) and
dL/dv (seed eqs 3-6) are computed element by element in closed form.

Elements
--------
* membrane: St Venant-Kirchhoff on triangles (plane stress), energy per area
  t (mu E:E + lam/2 tr(E)^2), E = (F^T F - I)/2 the Green strain of the 3x2
  deformation gradient F (stretch and shear).
* bending: discrete-shell hinge (Grinspun et al. 2003), W = k (theta - theta0)^2,
  k = D |e|^2 / (2 (A1 + A2)) with rest quantities, theta the signed dihedral
  angle, theta0 its rest value (flat or curved rest shape).
* damping (Baraff-Witkin style, on strain rates): membrane Kelvin-Voigt stress
  beta_m C(dE/dt); hinge force beta_b 2k grad(theta) d(theta)/dt; both linear in v
  at fixed u, so dL/dv is the (material) Gauss-Newton matrix times beta.

The numba kernels are written as small per-element functions; the loops over
elements are in :mod:`mpsflow.shell.assemble`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


# ---------------------------------------------------------------- material laws
def bending_stiffness(young: float, thickness: float, poisson: float) -> float:
    """Plate bending stiffness D = E t^3 / (12 (1 - nu^2))."""
    return young * thickness**3 / (12.0 * (1.0 - poisson**2))


def plane_stress_lame(young: float, poisson: float) -> tuple[float, float]:
    """Plane-stress Lamé parameters (mu, lam*) with lam* = E nu / (1 - nu^2)."""
    return young / (2.0 * (1.0 + poisson)), young * poisson / (1.0 - poisson**2)


def hinge_stiffness(D: float, rest_edge_length: np.ndarray, area1: np.ndarray, area2: np.ndarray) -> np.ndarray:
    """Hinge coefficient k = D |e|^2 / (2 (A1 + A2)) so that sum k theta^2 equals
    (D/2) kappa^2 x area for cylindrical bending of a grid mesh."""
    return D * rest_edge_length**2 / (2.0 * (area1 + area2))


# ------------------------------------------------------------- rest geometry
def triangle_rest_gradients(X: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients g (M,3,2) in a local orthonormal frame of each rest
    triangle (F = sum_i x_i g_i^T) and the rest areas (M,)."""
    p0 = X[tris[:, 0]]
    e1 = X[tris[:, 1]] - p0
    e2 = X[tris[:, 2]] - p0
    l1 = np.linalg.norm(e1, axis=1)
    t1 = e1 / l1[:, None]
    n = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(n, axis=1)
    t2 = np.cross(n / (2 * area)[:, None], t1)
    Dm = np.empty((len(tris), 2, 2))
    Dm[:, 0, 0] = l1
    Dm[:, 1, 0] = 0.0
    Dm[:, 0, 1] = np.einsum("ij,ij->i", e2, t1)
    Dm[:, 1, 1] = np.einsum("ij,ij->i", e2, t2)
    Dinv = np.linalg.inv(Dm)  # F = Ds Dinv, Ds = [x1-x0, x2-x0]
    g = np.empty((len(tris), 3, 2))
    g[:, 1, :] = Dinv[:, 0, :]
    g[:, 2, :] = Dinv[:, 1, :]
    g[:, 0, :] = -(g[:, 1, :] + g[:, 2, :])
    return g, area


# --------------------------------------------------------------- membrane
@njit(cache=True, inline="always")
def _sym2_psd(a, b, c):
    """PSD part of the symmetric 2x2 matrix [[a, b], [b, c]]."""
    tr = 0.5 * (a + c)
    df = 0.5 * (a - c)
    r = math.sqrt(df * df + b * b)
    l1 = tr + r
    l2 = tr - r
    if l2 >= 0.0:
        return a, b, c
    if l1 <= 0.0:
        return 0.0, 0.0, 0.0
    # keep only l1 with eigenvector (cos, sin)
    if r > 0.0:
        cth = df / r
        # projector onto eigvec of l1: 0.5*[[1+cth, s],[s, 1-cth]] with s = b/r
        return l1 * 0.5 * (1.0 + cth), l1 * 0.5 * b / r, l1 * 0.5 * (1.0 - cth)
    return max(a, 0.0), 0.0, max(c, 0.0)


@njit(cache=True, inline="always")
def stvk_element(xs, g, area, mu, lam, project, grad, G, F, B, CB):
    """St Venant-Kirchhoff membrane triangle (stretch + shear).

    xs (3,3) vertex positions, g (3,2) rest shape gradients, mu/lam plane-stress
    Lamé parameters already multiplied by the thickness. Writes the energy
    gradient K_e = dW/dx (9,), the strain Jacobian B (3,3,3) (B[i, k, a]: Voigt
    strain k (E00, E11, 2E01) by x_i,a), CB = A C B and the coefficients
    G_ij = A g_i.S g_j (3,3). The Fréchet derivative is dK/du = Hmat + Hgeo with the
    material part Hmat_ij = B_i^T CB_j (:func:`material_block`) and the geometric
    part Hgeo = G (x) I3 (seed eqs 3, 6). ``project`` replaces the second
    Piola-Kirchhoff stress S by its PSD part in G (definite linearisation for
    compressed cloth). ``F`` (3,2) is scratch. Returns the energy W."""
    for a in range(3):
        F[a, 0] = xs[0, a] * g[0, 0] + xs[1, a] * g[1, 0] + xs[2, a] * g[2, 0]
        F[a, 1] = xs[0, a] * g[0, 1] + xs[1, a] * g[1, 1] + xs[2, a] * g[2, 1]
    E00 = 0.5 * (F[0, 0] * F[0, 0] + F[1, 0] * F[1, 0] + F[2, 0] * F[2, 0] - 1.0)
    E11 = 0.5 * (F[0, 1] * F[0, 1] + F[1, 1] * F[1, 1] + F[2, 1] * F[2, 1] - 1.0)
    E01 = 0.5 * (F[0, 0] * F[0, 1] + F[1, 0] * F[1, 1] + F[2, 0] * F[2, 1])
    tr = E00 + E11
    S00 = 2.0 * mu * E00 + lam * tr
    S11 = 2.0 * mu * E11 + lam * tr
    S01 = 2.0 * mu * E01
    W = area * (mu * (E00 * E00 + E11 * E11 + 2.0 * E01 * E01) + 0.5 * lam * tr * tr)
    c0 = lam + 2.0 * mu
    for i in range(3):
        for a in range(3):
            b0 = g[i, 0] * F[a, 0]
            b1 = g[i, 1] * F[a, 1]
            b2 = g[i, 1] * F[a, 0] + g[i, 0] * F[a, 1]
            B[i, 0, a] = b0
            B[i, 1, a] = b1
            B[i, 2, a] = b2
            CB[i, 0, a] = area * (c0 * b0 + lam * b1)
            CB[i, 1, a] = area * (lam * b0 + c0 * b1)
            CB[i, 2, a] = area * mu * b2
    # gradient: A F S g_i
    for i in range(3):
        s0 = S00 * g[i, 0] + S01 * g[i, 1]
        s1 = S01 * g[i, 0] + S11 * g[i, 1]
        for a in range(3):
            grad[3 * i + a] = area * (F[a, 0] * s0 + F[a, 1] * s1)
    if project:
        S00, S01, S11 = _sym2_psd(S00, S01, S11)
    for i in range(3):
        for j in range(i, 3):
            gsg = area * (g[i, 0] * (S00 * g[j, 0] + S01 * g[j, 1]) + g[i, 1] * (S01 * g[j, 0] + S11 * g[j, 1]))
            G[i, j] = gsg
            G[j, i] = gsg
    return W


@njit(cache=True, inline="always")
def material_block(B, CB, i, j, a, b):
    """Entry (a, b) of the 3x3 block (i, j) of the membrane material stiffness
    Hmat = A B^T C B (seed eq 6): B_i[:, a] . CB_j[:, b]."""
    return B[i, 0, a] * CB[j, 0, b] + B[i, 1, a] * CB[j, 1, b] + B[i, 2, a] * CB[j, 2, b]


# ---------------------------------------------------------------- bending
@njit(cache=True, inline="always")
def _skew_into(H, r0, c0, w, s):
    """H[r0:r0+3, c0:c0+3] += s [w]_x (the matrix with [w]_x p = w x p)."""
    H[r0 + 0, c0 + 1] += -s * w[2]
    H[r0 + 0, c0 + 2] += s * w[1]
    H[r0 + 1, c0 + 0] += s * w[2]
    H[r0 + 1, c0 + 2] += -s * w[0]
    H[r0 + 2, c0 + 0] += -s * w[1]
    H[r0 + 2, c0 + 1] += s * w[0]


@njit(cache=True)
def dihedral_angle(x0, x1, x2, x3, want_hess, grad, hess, work):
    """Signed dihedral angle of the hinge (x0,x1 | x2 | x3) with its gradient (12,)
    and, if ``want_hess``, its Hessian (12,12). ``work`` is a (4,9,9) scratch array.

    With e = x1-x0, a = x2-x0, b = x3-x0 the normals n1 = e x a, n2 = b x e give
    n1.n2 = z = (e.a)(e.b) - (e.e)(a.b) and (n1 x n2).e/|e| = y = -|e| det(e,a,b),
    theta = atan2(y, z). The derivatives of the polynomials y, z in (e,a,b) are
    exact, then mapped to the four vertices (x0 gets minus the sum)."""
    e = work[3, 0, 0:3]
    a = work[3, 0, 3:6]
    b = work[3, 0, 6:9]
    for k in range(3):
        e[k] = x1[k] - x0[k]
        a[k] = x2[k] - x0[k]
        b[k] = x3[k] - x0[k]
    ea = e[0] * a[0] + e[1] * a[1] + e[2] * a[2]
    eb = e[0] * b[0] + e[1] * b[1] + e[2] * b[2]
    ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    ab = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    z = ea * eb - ee * ab
    gd = work[3, 1]  # (a x b, b x e, e x a)
    gd[0] = a[1] * b[2] - a[2] * b[1]
    gd[1] = a[2] * b[0] - a[0] * b[2]
    gd[2] = a[0] * b[1] - a[1] * b[0]
    gd[3] = b[1] * e[2] - b[2] * e[1]
    gd[4] = b[2] * e[0] - b[0] * e[2]
    gd[5] = b[0] * e[1] - b[1] * e[0]
    gd[6] = e[1] * a[2] - e[2] * a[1]
    gd[7] = e[2] * a[0] - e[0] * a[2]
    gd[8] = e[0] * a[1] - e[1] * a[0]
    d = e[0] * gd[0] + e[1] * gd[1] + e[2] * gd[2]
    r = math.sqrt(ee)
    y = -r * d
    theta = math.atan2(y, z)
    rho = y * y + z * z
    gz = work[3, 2]
    gy = work[3, 3]
    gq = work[3, 4]
    for k in range(3):
        gz[k] = a[k] * eb + b[k] * ea - 2.0 * e[k] * ab
        gz[3 + k] = e[k] * eb - b[k] * ee
        gz[6 + k] = e[k] * ea - a[k] * ee
        gy[k] = -(d * e[k] / r + r * gd[k])
        gy[3 + k] = -r * gd[3 + k]
        gy[6 + k] = -r * gd[6 + k]
    for k in range(9):
        gq[k] = (z * gy[k] - y * gz[k]) / rho
    for k in range(3):
        grad[k] = -(gq[k] + gq[3 + k] + gq[6 + k])
        grad[3 + k] = gq[k]
        grad[6 + k] = gq[3 + k]
        grad[9 + k] = gq[6 + k]
    if not want_hess:
        return theta
    Hz = work[0]
    Hd = work[1]
    Hq = work[2]
    Hz[:, :] = 0.0
    Hd[:, :] = 0.0
    for i in range(3):
        for j in range(3):
            dij = 1.0 if i == j else 0.0
            Hz[i, j] = a[i] * b[j] + b[i] * a[j] - 2.0 * ab * dij
            Hz[i, 3 + j] = eb * dij + b[i] * e[j] - 2.0 * e[i] * b[j]
            Hz[i, 6 + j] = a[i] * e[j] + ea * dij - 2.0 * e[i] * a[j]
            Hz[3 + i, 6 + j] = e[i] * e[j] - ee * dij
    for i in range(3):
        for j in range(3):
            Hz[3 + j, i] = Hz[i, 3 + j]
            Hz[6 + j, i] = Hz[i, 6 + j]
            Hz[6 + j, 3 + i] = Hz[3 + i, 6 + j]
    # Hd: ea = -[b]x, eb = [a]x, ab = -[e]x (and transposes)
    _skew_into(Hd, 0, 3, b, -1.0)
    _skew_into(Hd, 3, 0, b, 1.0)
    _skew_into(Hd, 0, 6, a, 1.0)
    _skew_into(Hd, 6, 0, a, -1.0)
    _skew_into(Hd, 3, 6, e, -1.0)
    _skew_into(Hd, 6, 3, e, 1.0)
    # y = -r d : Hy = -(d Hr + gr gd^T + gd gr^T + r Hd)
    for i in range(9):
        for j in range(9):
            hy = -r * Hd[i, j]
            if i < 3:
                hy -= (e[i] / r) * gd[j]
            if j < 3:
                hy -= gd[i] * (e[j] / r)
            if i < 3 and j < 3:
                hy -= d * ((1.0 if i == j else 0.0) - e[i] * e[j] / ee) / r
            Hq[i, j] = (z * hy - y * Hz[i, j] + gy[i] * gz[j] - gz[i] * gy[j]) / rho \
                - 2.0 * gq[i] * (y * gy[j] + z * gz[j]) / rho
    for i in range(9):
        for j in range(i + 1, 9):
            s = 0.5 * (Hq[i, j] + Hq[j, i])
            Hq[i, j] = s
            Hq[j, i] = s
    # map (e,a,b) -> (x0,x1,x2,x3): x_{1,2,3} blocks direct, x0 = -sum
    for I in range(3):
        for J in range(3):
            for i in range(3):
                for j in range(3):
                    hess[3 + 3 * I + i, 3 + 3 * J + j] = Hq[3 * I + i, 3 * J + j]
    for i in range(3):
        for j in range(3):
            s00 = 0.0
            for I in range(3):
                for J in range(3):
                    s00 += Hq[3 * I + i, 3 * J + j]
            hess[i, j] = s00
    for J in range(3):
        for i in range(3):
            for j in range(3):
                s = 0.0
                for I in range(3):
                    s += Hq[3 * I + i, 3 * J + j]
                hess[i, 3 + 3 * J + j] = -s
                hess[3 + 3 * J + j, i] = -s
    return theta


@njit(cache=True, inline="always")
def dihedral_gradient(x, i0, i1, i2, i3, grad):
    """Signed dihedral angle theta of the hinge (x[i0],x[i1] | x[i2] | x[i3]) and its
    gradient (12,): the formula of :func:`dihedral_angle` (theta = atan2(y, z),
    y = -|e| det(e,a,b), z = (e.a)(e.b) - (e.e)(a.b)) without the Hessian, in
    scalars read straight from the position array x (N,3)."""
    e0, e1, e2 = x[i1, 0] - x[i0, 0], x[i1, 1] - x[i0, 1], x[i1, 2] - x[i0, 2]
    a0, a1, a2 = x[i2, 0] - x[i0, 0], x[i2, 1] - x[i0, 1], x[i2, 2] - x[i0, 2]
    b0, b1, b2 = x[i3, 0] - x[i0, 0], x[i3, 1] - x[i0, 1], x[i3, 2] - x[i0, 2]
    ea = e0 * a0 + e1 * a1 + e2 * a2
    eb = e0 * b0 + e1 * b1 + e2 * b2
    ee = e0 * e0 + e1 * e1 + e2 * e2
    ab = a0 * b0 + a1 * b1 + a2 * b2
    z = ea * eb - ee * ab
    # gradients of d = det(e,a,b): a x b, b x e, e x a
    de0, de1, de2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    da0, da1, da2 = b1 * e2 - b2 * e1, b2 * e0 - b0 * e2, b0 * e1 - b1 * e0
    db0, db1, db2 = e1 * a2 - e2 * a1, e2 * a0 - e0 * a2, e0 * a1 - e1 * a0
    d = e0 * de0 + e1 * de1 + e2 * de2
    r = math.sqrt(ee)
    y = -r * d
    theta = math.atan2(y, z)
    rho = y * y + z * z
    cz = -y / rho  # d theta = (z dy - y dz) / rho
    cy = z / rho
    dr = d / r
    ge0 = cy * (-(dr * e0 + r * de0)) + cz * (a0 * eb + b0 * ea - 2.0 * e0 * ab)
    ge1 = cy * (-(dr * e1 + r * de1)) + cz * (a1 * eb + b1 * ea - 2.0 * e1 * ab)
    ge2 = cy * (-(dr * e2 + r * de2)) + cz * (a2 * eb + b2 * ea - 2.0 * e2 * ab)
    ga0 = cy * (-r * da0) + cz * (e0 * eb - b0 * ee)
    ga1 = cy * (-r * da1) + cz * (e1 * eb - b1 * ee)
    ga2 = cy * (-r * da2) + cz * (e2 * eb - b2 * ee)
    gb0 = cy * (-r * db0) + cz * (e0 * ea - a0 * ee)
    gb1 = cy * (-r * db1) + cz * (e1 * ea - a1 * ee)
    gb2 = cy * (-r * db2) + cz * (e2 * ea - a2 * ee)
    grad[0] = -(ge0 + ga0 + gb0)
    grad[1] = -(ge1 + ga1 + gb1)
    grad[2] = -(ge2 + ga2 + gb2)
    grad[3] = ge0
    grad[4] = ge1
    grad[5] = ge2
    grad[6] = ga0
    grad[7] = ga1
    grad[8] = ga2
    grad[9] = gb0
    grad[10] = gb1
    grad[11] = gb2
    return theta


@njit(cache=True)
def hinge_element(xs, k, theta0, project, grad, hess, gtheta, Htheta, work):
    """Discrete-shell bending hinge: W = k (theta - theta0)^2.

    Writes dW/dx (12,) into ``grad``, the Fréchet derivative
    2k (g g^T + (theta-theta0) d2theta) into ``hess`` (or the Gauss-Newton part
    2k g g^T if ``project``), and grad(theta) into ``gtheta`` (``Htheta`` is
    a (12,12) and ``work`` a (4,9,9) scratch array). Returns W."""
    theta = dihedral_angle(xs[0], xs[1], xs[2], xs[3], not project, gtheta, Htheta, work)
    dth = theta - theta0
    if dth > math.pi:
        dth -= 2.0 * math.pi
    elif dth < -math.pi:
        dth += 2.0 * math.pi
    for i in range(12):
        grad[i] = 2.0 * k * dth * gtheta[i]
        for j in range(12):
            h = gtheta[i] * gtheta[j]
            if not project:
                h += dth * Htheta[i, j]
            hess[i, j] = 2.0 * k * h
    return k * dth * dth


@njit(cache=True)
def rest_dihedral_angles(X, hinges):
    """theta0 per hinge from the rest positions (curved rest shapes)."""
    out = np.empty(hinges.shape[0])
    g = np.empty(12)
    h = np.empty((12, 12))
    w = np.empty((4, 9, 9))
    for e in range(hinges.shape[0]):
        out[e] = dihedral_angle(X[hinges[e, 0]], X[hinges[e, 1]], X[hinges[e, 2]], X[hinges[e, 3]], False, g, h, w)
    return out
