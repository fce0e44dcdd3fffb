"""The equations of explicit weakly-compressible SPH, one compiled function each.

The seed (eq 44) states SPH as the Navier-Stokes equation closed by an equation
of state p = F(rho), solved explicitly. Here:

* state:       p = B ((rho/rho0)^gamma - 1), B = c0^2 rho0 / gamma          (Tait; Monaghan 1994)
* continuity:  D rho_i/Dt = rho_i sum_j V_j (v_i - v_j) . grad_i W_ij + D_i  (Monaghan 1992)
* diffusion:   D_i = 2 delta h c0 sum_j V_j (rho_j - rho_i - rho^H_ji) (x_j - x_i) . grad_i W_ij / |x_ij|^2
               (Molteni & Colagrossi 2009 with rho^H_ji = 0; Fourtakas et al. 2019 remove
               the hydrostatic part rho^H_ji = rho0 g . (x_j - x_i) / c0^2)
* momentum:    D v_i/Dt = -sum_j m_j (p_i + p_j)/(rho_i rho_j) grad_i W_ij      (Monaghan 1992)
               + sum_j m_j nu (rho_i + rho_j)/(rho_i rho_j) x_ij . grad_i W_ij / |x_ij|^2 v_ij
                                                                              (Morris, Fox & Zhu 1997)
               - sum_j m_j Pi_ij grad_i W_ij                                   (Monaghan 1992)
               + g
* walls:       p_w = (sum_f p_f W_wf + g . sum_f rho_f (x_w - x_f) W_wf) / sum_f W_wf,
               rho_w = rho(p_w), no-slip ghost velocity v_w = -sum_f v_f W_wf / sum_f W_wf
                                                                              (Adami, Hu & Adams 2012, eqs 22, 27, 28)
               with the wall mass rho_w V_w, V_w = l0^dim, so V_j = m_j / rho_j is l0^dim for walls

V_j = m_j / rho_j; x_ij = x_i - x_j, v_ij = v_i - v_j. With grad_i W_ij = F(r) x_ij
(kernels.py) the 1/|x_ij|^2 of the diffusion and viscosity terms cancels
(x_ij . grad_i W_ij / |x_ij|^2 = F, bounded at r = 0 for both kernels), so those
need no regularising eta^2; the artificial viscosity keeps its eta^2 = 0.01 h^2.

The pair terms are small inlined functions; :func:`continuity_rate` and
:func:`momentum_rate` sum them, one pass over a CSR neighbour list each (prange over
particles, every particle gathers its own sums, so there are no write conflicts): the
one-equation reference passes, which the tests hold the simulation's fused passes
(:func:`start_step`, :func:`wall_state`, :func:`fluid_forces`, see their notes) to.
Loops are written for 2D and 3D with scalar components (``dim3``: a z component) and
read a packed state, one row per particle (:func:`pack_state`).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from ..neighbors import min_image
from ..walls import reflect_at_box_walls
from .kernels import kernel_f, kernel_w

FLUID = 0


def state_width(dim: int) -> int:
    """Columns of the packed state: x (dim), v (dim), rho, 1/rho, p, is-fluid."""
    return 2 * dim + 4


@nb.njit(cache=True, parallel=True)
def pack_state(S, pos, vel, rho, inv_rho, p, kind):
    """Pack the particles' state into one row each, so a neighbour's data is one cache line:
    S[i] = (x_i, v_i, rho_i, 1/rho_i, p_i, 1 if fluid else 0). Wall and dummy rows get x and
    the flag only; :func:`adami_wall_state` fills their v (the no-slip ghost velocity), rho, 1/rho, p."""
    n, dim = pos.shape
    for i in nb.prange(n):
        for a in range(dim):
            S[i, a] = pos[i, a]
        if kind[i] == FLUID:
            for a in range(dim):
                S[i, dim + a] = vel[i, a]
            S[i, 2 * dim] = rho[i]
            S[i, 2 * dim + 1] = inv_rho[i]
            S[i, 2 * dim + 2] = p[i]
            S[i, 2 * dim + 3] = 1.0
        else:
            S[i, 2 * dim + 3] = 0.0


@nb.njit(cache=True, inline="always")
def separation(S, i, j, period, dim3):
    """x_i - x_j (minimum image on periodic axes) and its squared length, from packed rows."""
    dx = min_image(S[i, 0] - S[j, 0], period[0])
    dy = min_image(S[i, 1] - S[j, 1], period[1])
    dz = min_image(S[i, 2] - S[j, 2], period[2]) if dim3 else 0.0
    return dx, dy, dz, dx * dx + dy * dy + dz * dz


# ----------------------------------------------------------------------------- equation of state
@nb.njit(cache=True, inline="always")
def tait_pressure(rho, rho0, b, gamma):
    """Tait equation of state (the seed's eq 44, p = F(rho)): p = B ((rho/rho0)^gamma - 1) (Monaghan 1994)."""
    return b * ((rho / rho0) ** gamma - 1.0)


@nb.njit(cache=True, inline="always")
def tait_density(p, rho0, b, gamma):
    """Inverse of the Tait equation: rho = rho0 (1 + p/B)^(1/gamma) (p/B clamped above -1)."""
    x = 1.0 + p / b
    if x < 1e-6:
        x = 1e-6
    return rho0 * x ** (1.0 / gamma)


@nb.njit(cache=True, parallel=True)
def equation_of_state(rho, p, inv_rho, kind, rho0, b, gamma):
    """Tait equation of state on the fluid particles (seed eq 44): p_i = F(rho_i); also 1/rho_i."""
    for i in nb.prange(rho.shape[0]):
        if kind[i] == FLUID:
            p[i] = tait_pressure(rho[i], rho0, b, gamma)
            inv_rho[i] = 1.0 / rho[i]


# ----------------------------------------------------------------------------- walls
@nb.njit(cache=True, inline="always")
def adami_wall_finish(S, w, sw, sp, svx, svy, svz, dim, dim3, rho0, b, gamma, p, rho, vwall):
    """Adami, Hu & Adams (2012) wall state from the kernel-weighted sums over a wall particle's
    fluid neighbours: p_w = sum (p_f + rho_f g . r_wf) W / sum W (never below 0), rho_w by the
    inverted Tait equation (eq 44), and the no-slip wall velocity -sum v_f W / sum W; written
    into p, rho, vwall and the packed state S."""
    V, R = dim, 2 * dim
    if sw > 0.0:
        pw = sp / sw
        if pw < 0.0:
            pw = 0.0  # walls push, never pull: a free surface may leave a wall
        rw = tait_density(pw, rho0, b, gamma)
        inv = 1.0 / sw
        vwall[w, 0] = -svx * inv
        vwall[w, 1] = -svy * inv
        if dim3:
            vwall[w, 2] = -svz * inv
    else:
        pw = 0.0
        rw = rho0
        for a in range(dim):
            vwall[w, a] = 0.0
    p[w] = pw
    rho[w] = rw
    for a in range(dim):
        S[w, V + a] = vwall[w, a]
    S[w, R] = rw
    S[w, R + 1] = 1.0 / rho0  # volume m / rho0 = l0^dim: the wall lattice does not compress
    S[w, R + 2] = pw


@nb.njit(cache=True, parallel=True)
def adami_wall_state(S, kind, ptr, idx, kernel, h, sig, gravity, rho0, b, gamma, period, p, rho, vwall):
    """Wall and dummy particles' pressure, density and ghost velocity (Adami, Hu & Adams 2012).

    p_w = (sum_f p_f W_wf + g . sum_f rho_f (x_w - x_f) W_wf) / sum_f W_wf   (their eq 27, walls at rest)
    rho_w = rho0 (1 + p_w/B)^(1/gamma)                                     (their eq 28)
    vwall_w = 2 v_w - sum_f v_f W_wf / sum_f W_wf, v_w = 0                  (their eqs 22-23, no-slip)
    Reads the fluid rows of the packed state ``S``; writes the solid rows of ``S`` and of ``p``,
    ``rho``, ``vwall``. A wall particle's volume stays its lattice cell, m / rho0 = l0^dim (its
    1/rho slot in ``S`` holds 1/rho0): in the pressure term m_w / (rho_i rho_w) = V_w / rho_i, as
    for Adami's wall mass rho_w V_w; rho_w itself enters only the artificial viscosity. A solid
    particle with no fluid within 2h gets p = 0, rho = rho0, vwall = 0.
    p_w is clipped at 0 (and :func:`momentum_rate` clips the fluid's share of a fluid-wall pair):
    water in tension at a free surface beside a wall would otherwise be pulled into the wall.
    """
    n, width = S.shape
    dim = (width - 4) // 2
    dim3 = dim == 3
    inv_h = 1.0 / h
    r2cut = 4.0 * h * h
    gx, gy = gravity[0], gravity[1]
    gz = gravity[2] if dim3 else 0.0
    V, R = dim, 2 * dim
    for w in nb.prange(n):
        if kind[w] == FLUID:
            continue
        sw = 0.0
        sp = 0.0
        svx = 0.0
        svy = 0.0
        svz = 0.0
        for q in range(ptr[w], ptr[w + 1]):
            f = idx[q]
            if kind[f] != FLUID:
                continue
            dx, dy, dz, r2 = separation(S, w, f, period, dim3)
            if r2 >= r2cut:
                continue
            wk = kernel_w(kernel, np.sqrt(r2), inv_h, sig)
            sw += wk
            sp += (S[f, R + 2] + S[f, R] * (gx * dx + gy * dy + gz * dz)) * wk
            svx += S[f, V] * wk
            svy += S[f, V + 1] * wk
            if dim3:
                svz += S[f, V + 2] * wk
        adami_wall_finish(S, w, sw, sp, svx, svy, svz, dim, dim3, rho0, b, gamma, p, rho, vwall)


# ----------------------------------------------------------------------------- pair terms
@nb.njit(cache=True, inline="always")
def continuity_pair(vol_j, f, vij_dot_xij):
    """Continuity equation, one pair, without the factor rho_i:
    V_j (v_i - v_j) . grad_i W_ij = V_j F v_ij . x_ij (Monaghan 1992)."""
    return vol_j * f * vij_dot_xij


@nb.njit(cache=True, inline="always")
def hydrostatic_density_difference(rho0, g_dot_xji, inv_c02):
    """Fourtakas et al. (2019) hydrostatic density difference rho^H_j - rho^H_i: the Tait
    rho0 ((1 + rho0 g . (x_j - x_i) / B)^(1/gamma) - 1) to first order, rho0 g . (x_j - x_i) / c0^2
    (relative error ~ rho g dz / (rho0 c0^2) < 1e-4 within the kernel support)."""
    return rho0 * g_dot_xji * inv_c02


@nb.njit(cache=True, inline="always")
def density_diffusion_pair(drho_ji, vol_j, f):
    """delta-SPH density diffusion, one pair, without the factor 2 delta h c0 (Molteni &
    Colagrossi 2009, eq 8): (rho_j - rho_i) (x_j - x_i) . grad_i W_ij / |x_ij|^2 V_j = -(rho_j - rho_i) F V_j;
    ``drho_ji`` has the hydrostatic part removed for Fourtakas et al. (2019)."""
    return -drho_ji * vol_j * f


@nb.njit(cache=True, inline="always")
def pressure_pair(p_i, p_j, inv_rho_i, inv_rho_j, m_j):
    """Pressure gradient, one pair, the coefficient of grad_i W_ij:
    -m_j (p_i + p_j) / (rho_i rho_j) (symmetric, momentum-conserving form; Monaghan 1992)."""
    return -m_j * (p_i + p_j) * inv_rho_i * inv_rho_j


@nb.njit(cache=True, inline="always")
def morris_viscosity_pair(nu, inv_rho_i, inv_rho_j, m_j, f):
    """Laminar viscosity, one pair, the coefficient of v_ij (Morris, Fox & Zhu 1997, eq 8 with
    mu = rho nu): m_j nu (rho_i + rho_j) / (rho_i rho_j) x_ij . grad_i W_ij / |x_ij|^2
    = m_j nu (1/rho_i + 1/rho_j) F."""
    return m_j * nu * (inv_rho_i + inv_rho_j) * f


@nb.njit(cache=True, inline="always")
def artificial_viscosity_pair(alpha_c0_h, vij_dot_xij, rho_i, rho_j, m_j, r2, eta2):
    """Artificial viscosity, one pair, the coefficient of grad_i W_ij: -m_j Pi_ij with
    Pi_ij = -alpha c0 mu_ij / rho_ij, mu_ij = h v_ij . x_ij / (|x_ij|^2 + eta^2), rho_ij the mean
    density, only for approaching pairs (v_ij . x_ij < 0) (Monaghan 1992, eq 4.1 with beta = 0)."""
    approach = min(vij_dot_xij, 0.0)  # branch-free: the sign of v_ij . x_ij is a coin toss per pair
    return 2.0 * m_j * alpha_c0_h * approach / ((r2 + eta2) * (rho_i + rho_j))


# ----------------------------------------------------------------------------- the rates
@nb.njit(cache=True, parallel=True)
def continuity_rate(S, kind, ptr, idx, kernel, h, sig, m, gravity, rho0, c0, delta, fourtakas, period, drho):
    """Density rate of every fluid particle: the continuity equation (Monaghan 1992) plus
    delta-SPH diffusion between fluid particles (Molteni & Colagrossi 2009; with ``fourtakas``
    the hydrostatic part is removed, Fourtakas et al. 2019; ``delta`` = 0: off).

    Reads the packed state ``S`` (wall and dummy rows: at rest, rho_w of
    :func:`adami_wall_state`); writes ``drho`` of the fluid rows.
    """
    n, width = S.shape
    dim = (width - 4) // 2
    dim3 = dim == 3
    V, R = dim, 2 * dim
    inv_h = 1.0 / h
    r2cut = 4.0 * h * h
    two_delta_hc0 = 2.0 * delta * h * c0
    hydro = rho0 / (c0 * c0) if fourtakas else 0.0
    gx, gy = gravity[0], gravity[1]
    gz = gravity[2] if dim3 else 0.0
    for i in nb.prange(n):
        if kind[i] != FLUID:
            continue
        ux, uy = S[i, V], S[i, V + 1]
        uz = S[i, V + 2] if dim3 else 0.0
        rho_i = S[i, R]
        dr = 0.0
        dd = 0.0
        for q in range(ptr[i], ptr[i + 1]):
            j = idx[q]
            dx, dy, dz, r2 = separation(S, i, j, period, dim3)
            if r2 >= r2cut or r2 == 0.0:
                continue
            f = kernel_f(kernel, np.sqrt(r2), inv_h, sig)
            vol_j = m * S[j, R + 1]
            isf = S[j, R + 3]  # 1 fluid, 0 wall (at rest)
            vx = (ux - isf * S[j, V]) * dx + (uy - isf * S[j, V + 1]) * dy
            if dim3:
                vx += (uz - isf * S[j, V + 2]) * dz
            dr += continuity_pair(vol_j, f, vx)
            # rho^H_j - rho^H_i with g . (x_j - x_i) = -g . x_ij; fluid pairs only
            dji = S[j, R] - rho_i + hydro * (gx * dx + gy * dy + gz * dz)
            dd += isf * density_diffusion_pair(dji, vol_j, f)
        drho[i] = rho_i * dr + two_delta_hc0 * dd


@nb.njit(cache=True, parallel=True)
def momentum_rate(S, kind, ptr, idx, kernel, h, sig, m, gravity, c0, nu, alpha, wall_viscous, period, acc):
    """Acceleration of every fluid particle: the momentum equation, pressure gradient
    (Monaghan 1992) + laminar viscosity (Morris, Fox & Zhu 1997) + artificial viscosity
    (Monaghan 1992, ``alpha`` = 0: off) + gravity.

    Reads the packed state ``S``: wall and dummy rows carry p_w, rho_w and the no-slip ghost
    velocity of :func:`adami_wall_state`; walls are at rest in the artificial viscosity (which
    damps impacts on walls) and enter the laminar viscosity with the ghost velocity, unless
    ``wall_viscous`` is false (free slip). A fluid-wall pair never attracts (the fluid's
    pressure is clipped at 0 in it). Writes ``acc`` of the fluid rows.
    """
    n, width = S.shape
    dim = (width - 4) // 2
    dim3 = dim == 3
    V, R = dim, 2 * dim
    inv_h = 1.0 / h
    r2cut = 4.0 * h * h
    eta2 = 0.01 * h * h
    ach = alpha * c0 * h
    wall_nu = 1.0 if wall_viscous else 0.0
    for i in nb.prange(n):
        if kind[i] != FLUID:
            continue
        ux, uy = S[i, V], S[i, V + 1]
        uz = S[i, V + 2] if dim3 else 0.0
        rho_i = S[i, R]
        ir_i = S[i, R + 1]
        p_i = S[i, R + 2]
        p_iw = p_i if p_i > 0.0 else 0.0
        ax = 0.0
        ay = 0.0
        az = 0.0
        for q in range(ptr[i], ptr[i + 1]):
            j = idx[q]
            dx, dy, dz, r2 = separation(S, i, j, period, dim3)
            if r2 >= r2cut or r2 == 0.0:
                continue
            f = kernel_f(kernel, np.sqrt(r2), inv_h, sig)
            isf = S[j, R + 3]
            wx, wy = S[j, V], S[j, V + 1]  # fluid: v_j; wall: the no-slip ghost velocity
            wz = S[j, V + 2] if dim3 else 0.0
            ir_j = S[j, R + 1]
            cg = pressure_pair(p_i if isf > 0.0 else p_iw, S[j, R + 2], ir_i, ir_j, m)
            if alpha > 0.0:
                vx = (ux - isf * wx) * dx + (uy - isf * wy) * dy + (uz - isf * wz) * dz  # walls at rest
                cg += artificial_viscosity_pair(ach, vx, rho_i, S[j, R], m, r2, eta2)
            cg *= f
            ax += cg * dx
            ay += cg * dy
            az += cg * dz
            if nu > 0.0:
                cv = morris_viscosity_pair(nu, ir_i, ir_j, m, f)
                if isf == 0.0:
                    cv *= wall_nu
                ax += cv * (ux - wx)
                ay += cv * (uy - wy)
                az += cv * (uz - wz)
        acc[i, 0] = ax + gravity[0]
        acc[i, 1] = ay + gravity[1]
        if dim3:
            acc[i, 2] = az + gravity[2]


# ----------------------------------------------------------------------------- integration
@nb.njit(cache=True, parallel=True)
def max_norm(v, kind):
    """Largest |v_i| over the fluid particles."""
    n, dim = v.shape
    m = np.zeros(n)
    for i in nb.prange(n):
        if kind[i] == FLUID:
            s = 0.0
            for a in range(dim):
                s += v[i, a] * v[i, a]
            m[i] = s
    return np.sqrt(m.max()) if n else 0.0


@nb.njit(cache=True, parallel=True)
def kick(vel, acc, kind, half_dt):
    """Half kick of the fluid particles: v += dt/2 a."""
    n, dim = vel.shape
    for i in nb.prange(n):
        if kind[i] == FLUID:
            for a in range(dim):
                vel[i, a] += half_dt * acc[i, a]


@nb.njit(cache=True, parallel=True)
def drift(pos, vel, rho, drho, kind, dt):
    """Drift of the fluid particles: x += dt v, rho += dt D rho/Dt."""
    n, dim = pos.shape
    for i in nb.prange(n):
        if kind[i] == FLUID:
            for a in range(dim):
                pos[i, a] += dt * vel[i, a]
            rho[i] += dt * drho[i]


# ----------------------------------------------------------------------------- fused passes
# The simulation steps with three passes over fixed-row neighbour lists (neighbors.FixedNeighborList:
# a fluid row lists fluid and walls, a wall row only fluid), each row gathered by one particle
# (prange, no write conflicts), the same equations as the one-equation passes above:
#
#   start_step     kick v += dt/2 a, continuity + diffusion from the pair factors the last
#                  fluid_forces pass stored, drift x += dt v, rho += dt D rho/Dt, the wall guard,
#                  Tait, the packed state
#   wall_state     Adami's wall pressure, density and ghost velocity (solid rows)
#   fluid_forces   momentum + kick v += dt/2 a; and, at the same x and rho, the factors of the next
#                  step's continuity: V_j F x_ij per fluid pair, sum_walls V_j F x_ij and the
#                  density diffusion (which depend on x and rho only, not on v)
#
# The continuity equation of step n+1 is evaluated at (x^{n+1}, rho^{n+1}, v^{n+3/2}) and the
# momentum equation of step n at (x^{n+1}, rho^{n+1}): the kernel, V_j and the diffusion are
# shared, and only v_ij . (V_j F x_ij) is left to the next step, so each pair's kernel is
# evaluated once per step instead of twice.


@nb.njit(cache=True, inline="always")
def separation_fast(S, i, j, period, dim3, anyper):
    """x_i - x_j and its squared length from packed rows; the minimum image only if some axis is periodic."""
    dx = S[i, 0] - S[j, 0]
    dy = S[i, 1] - S[j, 1]
    dz = S[i, 2] - S[j, 2] if dim3 else 0.0
    if anyper:
        dx = min_image(dx, period[0])
        dy = min_image(dy, period[1])
        if dim3:
            dz = min_image(dz, period[2])
    return dx, dy, dz, dx * dx + dy * dy + dz * dz


@nb.njit(cache=True, inline="always")
def guard_due(pos, i, lo, hi, closed_hi, obs_lo, obs_hi):
    """True if walls.reflect_at_box_walls would correct particle i (its tests, in its order)."""
    dim = pos.shape[1]
    for a in range(dim):
        x = pos[i, a]
        if x < lo[a] or (closed_hi[a] and x > hi[a]):
            return True
    for o in range(obs_lo.shape[0]):
        inside = True
        for a in range(dim):
            if not (obs_lo[o, a] < pos[i, a] < obs_hi[o, a]):
                inside = False
        if inside:
            return True
    return False


@nb.njit(cache=True, parallel=True, error_model="numpy")
def start_step(S, fidx, cj, cw, cc, gw, dd, pos, vel, acc, rho, drho, inv_rho, p, half_dt, dt, rho0, b, gamma,
               fluid, lo, hi, closed_hi, obs_lo, obs_hi, restitution, bounds):
    """First half of a kick-drift-kick step on the fluid (see the notes above), one pass:

    v^{n+1/2} = v^n + dt/2 a^n; D rho_i/Dt = rho_i sum_j V_j F x_ij . v_ij + D_i (continuity, Monaghan
    1992, walls at rest; D_i the delta-SPH diffusion, stored by :func:`fluid_forces` at x^n, rho^n);
    rho^{n+1} = rho^n + dt D rho/Dt; x^{n+1} = x^n + dt v^{n+1/2}; p^{n+1} = F(rho^{n+1}) (Tait,
    seed eq 44) and the packed fluid rows of ``S``; then the shared wall guard
    (walls.reflect_at_box_walls), only if some particle needs it (:func:`guard_due`: its serial
    pass over all particles is a tenth of this pass on one thread, more on two). A neighbour's
    v^{n+1/2} is formed on the fly from ``vel`` and ``acc`` (the same operation as the kick), so
    that ``vel`` keeps v^n during the pass: v^{n+1/2} goes to the velocity columns of ``S`` only,
    and :func:`fluid_forces` writes v^{n+1} into ``vel``. ``bounds``: the fluid rows in runs, one
    per thread (:func:`balanced_chunks`; no default, so that every caller compiles the same
    specialisation).
    Returns the number of guard corrections.
    """
    nf = fidx.shape[0]
    dim = pos.shape[1]
    dim3 = dim == 3
    V, R = dim, 2 * dim
    bb = bounds
    due = 0
    for t in nb.prange(bb.shape[0] - 1):
        for k in range(bb[t], bb[t + 1]):
            i = fidx[k]
            ux = vel[i, 0] + half_dt * acc[i, 0]
            uy = vel[i, 1] + half_dt * acc[i, 1]
            uz = vel[i, 2] + half_dt * acc[i, 2] if dim3 else 0.0
            s = gw[k, 0] * ux + gw[k, 1] * uy  # walls at rest: v_ij = v_i
            if dim3:
                s += gw[k, 2] * uz
            for q in range(cc[k]):
                j = cj[k, q]
                s += cw[k, q, 0] * (ux - (vel[j, 0] + half_dt * acc[j, 0]))
                s += cw[k, q, 1] * (uy - (vel[j, 1] + half_dt * acc[j, 1]))
                if dim3:
                    s += cw[k, q, 2] * (uz - (vel[j, 2] + half_dt * acc[j, 2]))
            r = rho[i] * s + dd[k]
            drho[i] = r
            rho_i = rho[i] + dt * r
            rho[i] = rho_i
            pi = tait_pressure(rho_i, rho0, b, gamma)
            p[i] = pi
            ir = 1.0 / rho_i
            inv_rho[i] = ir
            S[i, V] = ux
            S[i, V + 1] = uy
            if dim3:
                S[i, V + 2] = uz
            for a in range(dim):
                x = pos[i, a] + dt * S[i, V + a]
                pos[i, a] = x
                S[i, a] = x
            S[i, R] = rho_i
            S[i, R + 1] = ir
            S[i, R + 2] = pi
            S[i, R + 3] = 1.0
            due += guard_due(pos, i, lo, hi, closed_hi, obs_lo, obs_hi)
    count = 0
    if due:
        count = reflect_at_box_walls(pos, S[:, V:V + dim], fluid, lo, hi, closed_hi, obs_lo, obs_hi, restitution)
    if count:  # a particle was put back on a wall face: its packed position anew
        for k in range(nf):
            i = fidx[k]
            for a in range(dim):
                S[i, a] = pos[i, a]
    return count


@nb.njit(cache=True, parallel=True)
def wall_state(S, sidx, kind, nbr, cnt, kernel, h, sig, gravity, rho0, b, gamma, period, p, rho, vwall):
    """:func:`adami_wall_state` (Adami, Hu & Adams 2012, eqs 22, 27, 28) on the solid rows ``sidx``
    of a fixed-row list (a solid row lists fluid neighbours only)."""
    n, width = S.shape
    dim = (width - 4) // 2
    dim3 = dim == 3
    inv_h = 1.0 / h
    r2cut = 4.0 * h * h
    gx, gy = gravity[0], gravity[1]
    gz = gravity[2] if dim3 else 0.0
    V, R = dim, 2 * dim
    anyper = period.max() > 0.0  # as in fluid_forces: not a literal False reassigned
    for k in nb.prange(sidx.shape[0]):
        w = sidx[k]
        sw = 0.0
        sp = 0.0
        svx = 0.0
        svy = 0.0
        svz = 0.0
        for q in range(cnt[w]):
            f = nbr[w, q]
            if kind[f] != FLUID:
                continue
            dx, dy, dz, r2 = separation_fast(S, w, f, period, dim3, anyper)
            if r2 >= r2cut:
                continue
            wk = kernel_w(kernel, np.sqrt(r2), inv_h, sig)
            sw += wk
            sp += (S[f, R + 2] + S[f, R] * (gx * dx + gy * dy + gz * dz)) * wk
            svx += S[f, V] * wk
            svy += S[f, V + 1] * wk
            if dim3:
                svz += S[f, V + 2] * wk
        adami_wall_finish(S, w, sw, sp, svx, svy, svz, dim, dim3, rho0, b, gamma, p, rho, vwall)


@nb.njit(cache=True)
def balanced_chunks(fidx, cnt, nchunk):
    """Row bounds b[0] = 0 <= ... <= b[nchunk] = len(fidx) splitting the fluid rows into ``nchunk``
    runs with about equal listed pairs (a pass's work), one run per thread."""
    nf = fidx.shape[0]
    b = np.empty(nchunk + 1, np.int64)
    tot = 0
    for k in range(nf):
        tot += cnt[fidx[k]]
    b[0] = 0
    c = 1
    run = 0
    for k in range(nf):
        while c < nchunk and run * nchunk >= c * tot:
            b[c] = k
            c += 1
        run += cnt[fidx[k]]
    while c <= nchunk:
        b[c] = nf
        c += 1
    return b


def _make_fluid_rows(dim3):
    """:func:`fluid_forces`'s loop for one dimension, ``dim3`` a compile-time constant (with a
    run-time test the 2D loops carry z code and run 1.4x slower)."""
    dim = 3 if dim3 else 2
    V, R = dim, 2 * dim

    @nb.njit(cache=True, parallel=True, error_model="numpy")
    def fluid_rows(S, fidx, nbr, cnt, kernel, inv_h, sig, m, gravity, r2cut, eta2, ach, nu, wall_nu,
                   two_delta_hc0, hydro, period, anyper, momentum, half_dt, acc, vel, cj, cw, cc, gw, dd, a2, v2, b):
        gx, gy = gravity[0], gravity[1]
        gz = gravity[2] if dim3 else 0.0
        cap = nbr.shape[1]
        for t in nb.prange(b.shape[0] - 1):
            T = np.empty((9, cap))  # per pair: x_ij (3), r2, fluid flag, V_j F x_ij (3), diffusion term
            P = np.empty((6, cap))  # per pair: pressure + artificial viscosity, laminar viscosity (3 each)
            for k in range(b[t], b[t + 1]):
                i = fidx[k]
                ux, uy = S[i, V], S[i, V + 1]
                uz = S[i, V + 2] if dim3 else 0.0
                rho_i = S[i, R]
                ir_i = S[i, R + 1]
                p_i = S[i, R + 2]
                p_iw = p_i if p_i > 0.0 else 0.0
                # (1) the listed neighbours within 2h (and r > 0), compacted without a branch
                c = 0
                if anyper:
                    for q in range(cnt[i]):
                        j = nbr[i, q]
                        dx, dy, dz, r2 = separation_fast(S, i, j, period, dim3, True)
                        cj[k, c] = j
                        T[0, c] = dx
                        T[1, c] = dy
                        if dim3:
                            T[2, c] = dz
                        T[3, c] = r2
                        c += (r2 < r2cut) & (r2 != 0.0)
                else:
                    for q in range(cnt[i]):
                        j = nbr[i, q]
                        dx, dy, dz, r2 = separation_fast(S, i, j, period, dim3, False)
                        cj[k, c] = j
                        T[0, c] = dx
                        T[1, c] = dy
                        if dim3:
                            T[2, c] = dz
                        T[3, c] = r2
                        c += (r2 < r2cut) & (r2 != 0.0)
                # (2) the pair terms, operation for operation those of momentum_rate and continuity_rate
                for e in range(c):
                    j = cj[k, e]
                    dx = T[0, e]
                    dy = T[1, e]
                    dz = T[2, e] if dim3 else 0.0
                    r2 = T[3, e]
                    f = kernel_f(kernel, np.sqrt(r2), inv_h, sig)
                    isf = S[j, R + 3]
                    ir_j = S[j, R + 1]
                    rho_j = S[j, R]
                    vol_j = m * ir_j
                    vf = vol_j * f
                    T[4, e] = isf
                    T[5, e] = vf * dx
                    T[6, e] = vf * dy
                    if dim3:
                        T[7, e] = vf * dz
                    # rho^H_j - rho^H_i with g . (x_j - x_i) = -g . x_ij (diffusion: fluid pairs only)
                    g_x = gx * dx + gy * dy
                    if dim3:
                        g_x += gz * dz
                    T[8, e] = isf * density_diffusion_pair(rho_j - rho_i + hydro * g_x, vol_j, f)
                    vjx, vjy = S[j, V], S[j, V + 1]  # fluid: v_j; wall: the no-slip ghost velocity
                    vjz = S[j, V + 2] if dim3 else 0.0
                    cg = pressure_pair(p_i if isf > 0.0 else p_iw, S[j, R + 2], ir_i, ir_j, m)
                    vx = (ux - isf * vjx) * dx + (uy - isf * vjy) * dy  # walls at rest
                    if dim3:
                        vx += (uz - isf * vjz) * dz
                    cg += artificial_viscosity_pair(ach, vx, rho_i, rho_j, m, r2, eta2)  # +-0 if alpha = 0
                    cg *= f
                    P[0, e] = cg * dx
                    P[1, e] = cg * dy
                    if dim3:
                        P[2, e] = cg * dz
                    cv = morris_viscosity_pair(nu, ir_i, ir_j, m, f) * (1.0 if isf > 0.0 else wall_nu)  # 0 if nu = 0
                    P[3, e] = cv * (ux - vjx)
                    P[4, e] = cv * (uy - vjy)
                    if dim3:
                        P[5, e] = cv * (uz - vjz)
                # (3) the sums, in list order
                ax = 0.0
                ay = 0.0
                az = 0.0
                wx = 0.0
                wy = 0.0
                wz = 0.0
                ddi = 0.0
                for e in range(c):
                    isf = T[4, e]
                    isw = 1.0 - isf
                    ex = T[5, e]
                    ey = T[6, e]
                    cw[k, e, 0] = isf * ex
                    cw[k, e, 1] = isf * ey
                    ddi += T[8, e]
                    wx += isw * ex
                    wy += isw * ey
                    if dim3:
                        ez = T[7, e]
                        cw[k, e, 2] = isf * ez
                        wz += isw * ez
                    ax += P[0, e]
                    ay += P[1, e]
                    if dim3:
                        az += P[2, e]
                    ax += P[3, e]
                    ay += P[4, e]
                    if dim3:
                        az += P[5, e]
                cc[k] = c
                gw[k, 0] = wx
                gw[k, 1] = wy
                if dim3:
                    gw[k, 2] = wz
                dd[k] = two_delta_hc0 * ddi
                if momentum:
                    ax += gravity[0]
                    ay += gravity[1]
                    acc[i, 0] = ax
                    acc[i, 1] = ay
                    s2 = ax * ax + ay * ay
                    if dim3:
                        az += gravity[2]
                        acc[i, 2] = az
                        s2 += az * az
                    a2[k] = s2
                    v2s = 0.0
                    for a in range(dim):
                        if half_dt != 0.0:  # v^{n+1} = v^{n+1/2} + dt/2 a^{n+1}, v^{n+1/2} from the packed row
                            vel[i, a] = S[i, V + a] + half_dt * acc[i, a]
                        v2s += vel[i, a] * vel[i, a]
                    v2[k] = v2s

    return fluid_rows


_fluid_rows_2d = _make_fluid_rows(False)
_fluid_rows_3d = _make_fluid_rows(True)


@nb.njit(cache=True)
def fluid_forces(S, fidx, nbr, cnt, kernel, h, sig, m, gravity, rho0, c0, nu, alpha, wall_viscous, delta,
                 fourtakas, period, momentum, half_dt, acc, vel, cj, cw, cc, gw, dd, a2, v2, bounds):
    """The fluid rows' pass at (x^{n+1}, rho^{n+1}), one kernel evaluation per pair:

    * with ``momentum``: the acceleration (:func:`momentum_rate`: pressure gradient, Monaghan 1992;
      laminar viscosity, Morris, Fox & Zhu 1997; artificial viscosity, Monaghan 1992; gravity),
      then the closing kick v += dt/2 a (``half_dt``; 0 at the start), a2[k] = |a_i|^2 and
      v2[k] = |v_i|^2 after the kick;
    * always: the factors of the continuity equation (Monaghan 1992) at this x and rho, for
      :func:`start_step`: for the neighbours within 2h, cj[k, :cc[k]] (fluid and walls, in list
      order), cw[k, c] = V_j F x_ij of a fluid neighbour and 0 of a wall (exact zeros, which add
      nothing to the continuity sum), gw[k] = sum over wall neighbours of V_j F x_ij, and dd[k] =
      the density diffusion 2 delta h c0 sum_j V_j (rho_j - rho_i - rho^H_ji) F (Molteni &
      Colagrossi 2009; Fourtakas et al. 2019 with ``fourtakas``; ``delta`` = 0: off).

    Row k of the outputs belongs to fluid particle i = fidx[k]. ``bounds``: the rows in runs, one
    per thread (:func:`balanced_chunks`; no default, as ``start_step``).

    Each row is three loops over per-run scratch (:func:`_make_fluid_rows`), with the floating-point
    operations of :func:`momentum_rate` and :func:`continuity_rate` and their sums in the same
    order, so the same answers to the last bit: (1) the listed neighbours within 2h, compacted
    without a branch (about a quarter of a skin list lies beyond 2h, a branch the processor
    mispredicts); (2) the pair terms, a loop without branches or sums, which the compiler
    vectorises (gathering the neighbours' packed rows); (3) the sums in list order.
    """
    n, width = S.shape
    dim = (width - 4) // 2
    dim3 = dim == 3
    inv_h = 1.0 / h
    r2cut = 4.0 * h * h
    eta2 = 0.01 * h * h
    ach = alpha * c0 * h
    wall_nu = 1.0 if wall_viscous else 0.0
    two_delta_hc0 = 2.0 * delta * h * c0
    hydro = rho0 / (c0 * c0) if fourtakas else 0.0
    anyper = period.max() > 0.0  # not a literal False reassigned: that compiled the rows' kernel twice
    b = bounds
    if dim3:
        _fluid_rows_3d(S, fidx, nbr, cnt, kernel, inv_h, sig, m, gravity, r2cut, eta2, ach, nu, wall_nu,
                       two_delta_hc0, hydro, period, anyper, momentum, half_dt, acc, vel, cj, cw, cc, gw, dd, a2, v2, b)
    else:
        _fluid_rows_2d(S, fidx, nbr, cnt, kernel, inv_h, sig, m, gravity, r2cut, eta2, ach, nu, wall_nu,
                       two_delta_hc0, hydro, period, anyper, momentum, half_dt, acc, vel, cj, cw, cc, gw, dd, a2, v2, b)
