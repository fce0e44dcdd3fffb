"""The MPS semi-implicit step (seed sections 16-24), mapping the state at t[n] to t[n+1].

    V* = V[n] + tau (nu <lap V[n]> + g)              (eq 23, Laplacian model eq 18)
    U* = U[n] + tau V*                               (eq 24)
    collision of particles closer than 0.5 l0
    solve eq 41 for P* at U* (free surface: n* < beta n0 -> P* = 0)
    V' = -(tau/rho0) <grad P*>_{U*}                  (eqs 26, 31; gradient model eq 19, by default
                                                      moment-corrected off the free-surface layer)
    V[n+1] = V* + V',  U[n+1] = U* + tau V'          (eqs 25, 27)
    dynamic stabilisation of pairs closer than 0.99 l0, particle shifting (not in the seed: they
    hold the particle lattice, whose row-sliding mode is unstable; docs/pressure-study.md)
"""
from __future__ import annotations

import time as _time

import numpy as np

from ..errors import CaseError, SimulationError
from ..simulation import ParticleSimulation
from . import operators as op
from .ppe import (AUTO_MULTIGRID_FROM, BlockRows, anchor_floating_clusters, assemble_ppe, neumann_wall_source,
                  solve_damped_least_squares, solve_spd)

REAL_PRESSURE_TOLERANCE = 1e-6  # relative to ||G^T b||, b = -(rho0/tau) V'


class MPSSimulation(ParticleSimulation):
    # with the shared ones: what a step reads from the last (the warm starts P, P*, the state
    # form's P_e, the surface that seeds the next detection) and what frames show
    particle_fields = ParticleSimulation.particle_fields + ("number_density", "free_surface", "pressure_temporal",
                                                            "pressure_elastic")

    def __init__(self, case):
        s = case.solver
        l0 = case.particles.spacing
        self.re_n = s.re_number_density * l0
        self.re_g = s.re_gradient * l0
        self.re_l = s.re_laplacian * l0
        # the number density, gradient, divergence, collision and stabilisation kernels scan the
        # short list (within max(re_n, re_g) + skin), the Laplacian and the PPE the full one
        super().__init__(case, cutoff=max(self.re_n, self.re_g, self.re_l), short_cutoff=max(self.re_n, self.re_g))
        d = self.dim
        self.n0, _ = op.lattice_constants(d, self.re_n, l0)
        self.n0_g, _ = op.lattice_constants(d, self.re_g, l0)
        self.n0_l, self.lam = op.lattice_constants(d, self.re_l, l0)
        self.lap_coef = 2.0 * d / (self.lam * self.n0_l)  # eq 18
        self.grad_coef = d / self.n0_g  # eq 19
        self.beta = s.surface_threshold
        m = int(np.ceil(s.re_number_density)) + 1  # neighbours of a lattice particle within re_n
        g = np.arange(-m, m + 1, dtype=float)
        r = np.sqrt((np.stack(np.meshgrid(*([g] * d), indexing="ij"), -1).reshape(-1, d) ** 2).sum(1))
        self.count0 = int(((r > 0) & (r < s.re_number_density)).sum())
        self._count_at = None
        self._div_at = None  # the source's divergence taken with n* (number_density_at)
        self.number_density = op.number_density(self.pos, *self.nlist.short, self.re_n, self.period)
        self.free_surface = np.zeros(self.n, bool)
        self.pressure_temporal = np.zeros(self.n)
        self.pressure_elastic = np.zeros(self.n)  # P_e of the state form (= P without bulk viscosity)
        self.stats = {"ppe_iterations": [], "negative_clamped": 0, "collisions": 0, "floating_clusters": 0,
                      "ds_pairs": 0}
        self.timers = {"neighbors": 0.0, "operators": 0.0, "ppe_assembly": 0.0, "ppe_solve": 0.0}
        self._carries_pressure = self.fluid | self.wall
        self._everyone = np.ones(self.n, np.bool_)
        self.alpha, self.mu_b, self.sound_speed = self.acoustic_constants()

    def acoustic_constants(self):
        """(alpha, mu_b, c): the compressibility (1/Pa) of eq 41's matrix, the bulk viscosity
        (Pa s) of the equation-of-state form and the sound speed c = 1/sqrt(rho0 alpha) (inf when
        alpha = 0). A setting "sound_speed" takes c = sound_speed_factor max(sqrt(|g| H), U0) (H
        the fluid's initial height, U0 its largest initial speed), alpha = 1/(rho0 c^2), and
        mu_b = bulk_viscosity_factor rho0 c l0: the acoustic part then has the same Mach number
        and the same damping per wavelength (mu_b / (rho0 c l0)) in every tank and resolution."""
        s = self.case.solver
        g = float(np.sqrt((self.gravity ** 2).sum()))
        u0 = float(np.sqrt((self.vel[self.fluid] ** 2).sum(1)).max()) if self.n_fluid0 else 0.0
        c = s.sound_speed_factor * max(np.sqrt(g * self.initial_fluid_height()), u0)
        if "sound_speed" in (s.compressibility, s.bulk_viscosity) and not c > 0:
            key = "compressibility" if s.compressibility == "sound_speed" else "bulk_viscosity"
            raise CaseError(f"case key 'solver.{key}' = 'sound_speed': no gravity and no initial velocity to "
                            "scale the sound speed with; give a number")
        alpha = 1.0 / (self.rho0 * c * c) if s.compressibility == "sound_speed" else float(s.compressibility)
        if s.compressibility != "sound_speed":
            c = 1.0 / np.sqrt(self.rho0 * alpha) if alpha > 0 else np.inf
        mu_b = s.bulk_viscosity_factor * self.rho0 * c * self.l0 if s.bulk_viscosity == "sound_speed" \
            else float(s.bulk_viscosity)
        if not np.isfinite(mu_b):
            raise CaseError("case key 'solver.bulk_viscosity' = 'sound_speed': solver.compressibility is 0 "
                            "(an infinite sound speed); give a number")
        return alpha, mu_b, float(c)

    def renumbered(self):
        """After ``renumber``: the neighbour list again, and no count kept from the old numbering."""
        self._count_at = None
        self._div_at = None
        super().renumbered()

    # ------------------------------------------------------------------ pieces of the step
    def _neighbors(self, pos):
        """The full list (within re_l + skin), rebuilt if ``pos`` moved too far since the last build."""
        t = _time.perf_counter()
        self.nlist.update(pos)
        self.timers["neighbors"] += _time.perf_counter() - t
        return self.nlist.full

    def _near(self, pos=None):
        """The short list (within max(re_n, re_g) + skin), updated first if ``pos`` is given."""
        if pos is not None:
            self._neighbors(pos)
        return self.nlist.short

    def predict(self, dt):
        """Temporary velocity and position, eqs 23-24 (viscosity + gravity, explicit)."""
        ptr, end, idx = self._neighbors(self.pos)
        t = _time.perf_counter()
        vel = self.vel.copy()
        pos = self.pos.copy()
        lap = self.viscous_laplacian(ptr, end, idx) if self.nu > 0 else vel
        op.explicit_prediction(pos, vel, lap, np.ascontiguousarray(self.gravity, dtype=np.float64), float(self.nu),
                               self.fluid, dt)
        self.timers["operators"] += _time.perf_counter() - t
        return pos, vel

    def viscous_laplacian(self, ptr, end, idx):
        """<lap V[n]> at U[n] on the fluid particles (wall particles enter with their velocity):
        seed eq 18, or with ``solver.viscous_laplacian = "corrected"`` eq 18 less its response to
        the linear part of V (``laplacian_corrected``, the gradient renormalised at re_laplacian)."""
        src, f = self._carries_pressure, self.fluid
        if self.case.solver.viscous_laplacian == "mps":
            return op.laplacian(self.pos, self.vel, ptr, end, idx, self.re_l, self.lap_coef, src, f, self.period)
        grad = np.empty((self.n, self.dim, self.dim))
        coef = self.dim / self.n0_l  # cancels in the renormalised gradient
        for a in range(self.dim):
            grad[:, a, :] = op.gradient_renormalised(self.pos, np.ascontiguousarray(self.vel[:, a]), ptr, end, idx,
                                                     self.re_l, coef, src, f, self.period)
        return op.laplacian_corrected(self.pos, self.vel, grad, ptr, end, idx, self.re_l, src, f, self.period)

    def pressure_equation(self, pos, vel, dt, n_star, x0):
        """Assemble and solve eq 41 at the temporary positions U*; returns P* (all particles)."""
        return self.solve_poisson(pos, dt, n_star, self.source(pos, vel, dt, n_star), x0, "ppe_iterations")

    def density_from_deformation(self, pos_star):
        """Rho* = rho0 / det(dU*/dU[n]) per particle (seed eq 28, with Rho[n] = rho0 by eq 22)."""
        t = _time.perf_counter()
        jac = op.deformation_jacobian(self.pos, pos_star, *self._near(), self.re_g,
                                      self._carries_pressure, self._carries_pressure, self.period)
        self.timers["operators"] += _time.perf_counter() - t
        return self.rho0 / jac

    def _without_breakdown(self, solve, what, *args, **kw):
        """``solve(*args, **kw)`` with a breakdown (CG dividing by zero: the matrix is no longer
        positive definite, usually after the particles blew up) as a SimulationError naming ``what``."""
        try:
            return solve(*args, **kw)
        except ZeroDivisionError:
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: {what} broke down (division by zero in its CG: "
                "the matrix is no longer positive definite, usually after the particles blew up); "
                "hint: reduce time.courant") from None

    def solve_poisson(self, pos, dt, n_star, rhs, x0, counter):
        """Solve tau^2 (2d/(lambda n0)) sum_j w_ij (P_i - P_j) + alpha rho0 P_i = rhs_i (eq 41's
        matrix) on the non-surface fluid and wall particles at ``pos`` (number density ``n_star``
        there); P = 0 on the surface. Returns (P, surface mask)."""
        s = self.case.solver
        t = _time.perf_counter()
        surface = self.detect_surface(pos, n_star)
        unknown_mask, unknown, m = self.number_unknowns(surface)
        ptr, end, idx = self.nlist.full
        coef = dt * dt * self.lap_coef
        diag_add = self.compressibility(dt) * self.rho0
        A, diag_pos, anchored = assemble_ppe(pos, ptr, end, idx, self.re_l, unknown, surface, self.period,
                                             coef, diag_add, m)
        self.stats["floating_clusters"] += anchor_floating_clusters(
            A, diag_pos, anchored, n_star[unknown_mask], coef * op_weight_l0(self.re_l, self.l0))
        if s.wall_pressure == "neumann":  # wall rows: dP/dn = rho0 g.n instead of the source
            rhs = rhs.copy()
            rows = self.wall & unknown_mask
            # the compressibility term alpha rho0 P_i on the row's diagonal is balanced by its value
            # at the last step, so that the row is the Neumann condition once P settles (without
            # it the state form's alpha pulled the wall pressure to a third of rho g H in still water)
            rhs[rows] = neumann_wall_source(pos, ptr, end, idx, self.re_l, unknown, surface, rows, self.period, coef,
                                            self.rho0 * self.gravity)[rows] + diag_add * x0[rows]
        b = rhs[unknown_mask]
        if not surface.any():  # closed or periodic box: the Neumann problem needs a zero-mean source
            b = b - b.mean()
        self.timers["ppe_assembly"] += _time.perf_counter() - t
        t = _time.perf_counter()
        x, it, res = self._without_breakdown(solve_spd, "pressure solve", A,
                                             diag_pos, b, x0, s.tolerance, s.max_iterations,
                                             self.preconditioner_for(diag_add, coef, m), pos=pos,
                                             spacing=self.l0, partitioned=True, rows=unknown_mask)
        self.timers["ppe_solve"] += _time.perf_counter() - t
        if not res <= s.tolerance * 10:  # also catches NaN
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: pressure solve did not converge "
                f"(relative residual {res:.3g} after {it} iterations, tolerance {s.tolerance:g}); "
                "hint: reduce time.courant or raise solver.max_iterations")
        self.stats.setdefault(counter, []).append(it)
        p = np.zeros(self.n)
        p[unknown_mask] = x
        if not surface.any():  # no free surface (periodic or closed box): mean fluid pressure = 0
            p[unknown_mask] -= p[self.fluid].mean()
        if s.clamp_negative_pressure:
            neg = p < 0
            self.stats["negative_clamped"] += int(neg.sum())
            p[neg] = 0.0
        return p, surface

    def preconditioner_for(self, diag_add, coef, m=0):
        """``solver.preconditioner``, with "auto" resolved for this matrix of ``m`` unknowns: where
        the compressibility term alpha rho0 is at least AUTO_MIC_DIAGONAL of a lattice row's
        Laplacian diagonal (coef n0 = tau^2 2d / lambda), such a matrix's condition number is
        bounded independently of N (below 1 + 2 / that fraction), so no preconditioner's
        iterations grow with N. Where the fraction is AUTO_JACOBI_DIAGONAL or more "jacobi" (no
        set-up, three parallel passes an iteration) is the faster at any size, otherwise "mic". The first step's solve below multigrid's size (the state form's
        incompressible start, alpha = 0, a solve made once) is "jacobi" too: MIC's compile (11 s on a
        cold cache, its only use in such a case) and set-up cost more than its fewer iterations save
        (START_JACOBI). Elsewhere "auto" (ppe.solve_spd: multigrid from AUTO_MULTIGRID_FROM unknowns
        on)."""
        pc = self.case.solver.preconditioner
        lattice_diagonal = coef * self.n0_l
        if pc == "auto" and diag_add >= AUTO_MIC_DIAGONAL * lattice_diagonal:
            return "jacobi" if diag_add >= AUTO_JACOBI_DIAGONAL * lattice_diagonal else "mic"
        if pc == "auto" and START_JACOBI and self.step_count == 0 and m < AUTO_MULTIGRID_FROM.get(self.dim, 8_000):
            return "jacobi"
        return pc

    def compressibility(self, dt):
        """alpha of eq 41's matrix. With compressibility_form = "state" the first step is solved
        incompressibly (alpha = 0): the fluid starts from P = 0 and would otherwise ring
        acoustically at c = 1/sqrt(rho0 alpha) from its release; the first solve gives the
        pressure that holds it (hydrostatic for a fluid at rest), the equation of state follows.

        With a bulk viscosity mu_b (``solver.bulk_viscosity``) the state form's pressure is
        P = P_e - mu_b div V[n+1], P_e the equation of state's part, alpha (P_e[n+1] - P_e[n]) =
        -tau div V[n+1] (eq 36 with rho = rho0 (1 + alpha P_e)); eliminating div V[n+1] gives eq
        41's matrix with alpha_eff (P[n+1] - P_e[n]) = -tau div V[n+1],
        alpha_eff = alpha / (1 + alpha mu_b / tau), so the damping is implicit (no dt limit)."""
        s = self.case.solver
        if s.compressibility_form == "state" and self.step_count == 0:
            return 0.0
        if s.compressibility_form == "state" and self.mu_b > 0:
            return self.alpha / (1.0 + self.alpha * self.mu_b / dt)
        return self.alpha

    def rest_pressure(self, pos, vel, dt, n_star):
        """The equation-of-state form's first pressure with ``compressibility_start = "rest"``: the
        P that cancels the predicted acceleration (V* - V[n])/tau of every fluid particle in the
        least-squares sense, i.e. grad P = rho0 (g + nu lap V) (the momentum equation of seed
        eq 23 with dV/dt = 0; hydrostatic for a fluid at rest), P = 0 on the free surface, solved
        as the least-squares real pressure (sections 25-26) from the Poisson start
        (``poisson_start``: eq 41's matrix solved once, counted as the step's PPE solve), with
        the real pressure's anchor towards that start. Its CG takes 32 iterations at 3 k, 7 k,
        11 k and 24 k particles (from the incompressible P* with a weak anchor: 388 - 916,
        growing as N^0.3).

        Why: the first incompressible solve of the velocity-divergence source reads only 0.90 rho g
        H at the bottom of the still tank (the source sees the fluid-wall velocity jump of one step,
        not the weight of the column); taken as the equation of state's initial pressure, that
        10% deficit rings as the tank's acoustic mode (c / 4H = 9 Hz at alpha = 3e-6) for the whole
        run (docs/pressure-study.md, sixth session)."""
        return self.real_pressure_least_squares(pos, self.vel - vel, dt, n_star, None, start="poisson")

    def update_elastic_pressure(self, p, surface, dt):
        """P_e[n+1] = P_e[n] + (alpha_eff / alpha)(P[n+1] - P_e[n]): the equation of state's part
        of the pressure solved with the bulk viscosity (see ``compressibility``); P_e = P
        without it and on the first step. P_e = 0 on the free surface and where P was clamped."""
        s = self.case.solver
        if self.mu_b <= 0 or self.step_count == 0 or self.alpha <= 0:
            self.pressure_elastic = p.copy()
            return
        r = self.compressibility(dt) / self.alpha
        pe = self.pressure_elastic + r * (p - self.pressure_elastic)
        pe[surface | (p <= 0.0)] = 0.0
        self.pressure_elastic = pe

    def number_density_at(self, pos, ptr, end, idx, vel=None):
        """The number density n at ``pos`` (all kinds, within re_n), with the neighbour count at
        the same positions kept for ``detect_surface`` (one pass for both: the step and the real
        pressure each test the surface where they took n). With ``vel`` (the step's V* at U*), where
        ``source`` will take the divergence of vel there (``source = "mixed"`` with the plain
        divergence), that divergence too, in the same pass, kept for ``source``."""
        self._div_at = None
        if vel is not None and self._source_divergence() == "plain":
            u = self._fluid_velocity(vel)
            cp = self._carries_pressure
            n, cnt, div = op.number_density_count_and_divergence(pos, ptr, end, idx, self.re_n, u, self.re_g,
                                                                 self.grad_coef, cp, cp, self.period)
            self._div_at = (pos, vel, div)
        else:
            n, cnt = op.number_density_and_count(pos, ptr, end, idx, self.re_n, self.period)
        self._count_at = (pos, n, cnt)
        return n

    def _source_divergence(self):
        """The divergence model ``source`` takes of V* ("plain" or "renormalised"), or None if it
        takes none."""
        return self.case.solver.divergence if self.case.solver.source == "mixed" else None

    def _fluid_velocity(self, vel):
        """vel on the fluid, 0 on the walls and dummies (the source's divergence of V*)."""
        v = vel.copy()
        v[~self.fluid] = 0.0
        return v

    def _kept_count(self, pos, n):
        """The neighbour count within re_n that ``number_density_at`` made with ``n`` at ``pos``,
        or None."""
        kept = self._count_at
        return kept[2] if kept is not None and kept[0] is pos and kept[1] is n else None

    def _neighbor_count(self, pos, n_star):
        """The neighbour count within re_n at ``pos``: the one ``number_density_at`` made with
        ``n_star`` there, or a fresh pass."""
        cnt = self._kept_count(pos, n_star)
        return op.neighbor_count(pos, *self._near(), self.re_n, self.period) if cnt is None else cnt

    def detect_surface(self, pos, n_star):
        """Free-surface particles (Dirichlet P = 0, the boundary condition of eq 41): n* < beta n0
        (Koshizuka & Oka), and with ``surface_detection = "distribution"`` only where the
        neighbourhood is one-sided, with "count" only where fewer than count_threshold N0
        neighbours are within re. With ``surface_onset = "adjacent"`` (after the first step) only
        particles that were surface, or had a surface particle within re_number_density, at the
        step before: the surface moves under one l0 a step, so an interior particle beside a
        one-step vacancy is not a free surface."""
        s = self.case.solver
        surface = (n_star < self.beta * self.n0) & self._carries_pressure
        if s.surface_detection in ("count", "count_wall"):
            cnt = self._neighbor_count(pos, n_star)
            few = cnt < s.count_threshold * self.count0
            surface &= few if s.surface_detection == "count" else (few | self.fluid)
        if s.surface_detection == "distribution":
            off = op.neighbor_offset(pos, *self.nlist.full, self.re_l, self._everyone, surface,
                                     self.period)
            surface &= off > s.distribution_threshold * self.l0
        if s.surface_onset != "anywhere" and self.step_count > 0:
            # only where the last step's free surface was within re (see case.Solver.surface_onset)
            seed = self.free_surface
            if s.surface_onset == "adjacent_or_zero":  # or a particle at zero pressure (a void may open there)
                seed = seed | (self._carries_pressure & (self.pressure <= 0.0))
            surface &= op.near_mask(pos, *self._near(), self.re_n, seed, self._everyone, self.period,
                                     self.nlist.active)
        self._count_at = None  # used once: no state carried between steps (checkpoints)
        return surface

    def number_unknowns(self, surface):
        """Pressure unknowns: fluid and wall particles off the free surface, numbered in particle
        order. Returns (mask, number per particle or -1, count)."""
        mask = self._carries_pressure & ~surface
        unknown = np.full(self.n, -1, np.int64)
        m = int(mask.sum())
        unknown[mask] = np.arange(m)
        return mask, unknown, m

    def source(self, pos, vel, dt, n_star):
        """Right side of eq 41 times -tau^2, i.e. Rho* - rho0 (seed eq 41: lap P* = (rho0 - Rho*)/tau^2).

        "number_density": Rho* = rho0 n*/n0 relaxed by gamma (Koshizuka & Oka 1996).
        "mixed" (Tanaka & Masunaga 2010): Rho* from the continuity equation (eq 36),
        Rho* - rho0 = -tau rho0 div V*, plus mixed_relaxation times rho0 (n* - n0)/n0 so that
        the density error does not drift.
        "deformation" (the seed's eq 28): Rho* = rho0 / det(dU*/dU[n]), the same drift term added.
        """
        s = self.case.solver
        err = self.rho0 * (n_star - self.n0) / self.n0
        if s.source == "number_density":
            return s.relaxation * err
        if s.source == "deformation":
            return (self.density_from_deformation(pos) - self.rho0) + s.mixed_relaxation * err
        kept, self._div_at = self._div_at, None  # used once, as _count_at
        if kept is not None and kept[0] is pos and kept[1] is vel:
            div = kept[2]  # taken with n* (number_density_at)
        else:
            div = self.divergence(pos, self._fluid_velocity(vel))
        if s.compressibility_form == "state":
            # alpha rho0 (P[n+1] - P[n]) = -tau rho0 div V[n+1]: P[n]'s part to the right side; the
            # drift term relaxes the density towards its equation-of-state value rho0 (1 + alpha P[n])
            eos = self.compressibility(dt) * self.rho0 * self.pressure_elastic
            return -dt * self.rho0 * div + s.mixed_relaxation * (err - eos) + eos
        return -dt * self.rho0 * div + s.mixed_relaxation * err

    def divergence(self, pos, u):
        """<div u> on the fluid and wall particles at ``pos``: eq 19's inner-product form, or with
        ``solver.divergence = "renormalised"`` the trace of the renormalised gradient (first-order
        consistent on any arrangement)."""
        f = op.divergence_renormalised if self.case.solver.divergence == "renormalised" else op.divergence
        return f(pos, u, *self._near(), self.re_g, self.grad_coef, self._carries_pressure,
                 self._carries_pressure, self.period)

    def real_pressure(self, pos, dv, dt, x0, guess=None):
        """The next pressure P[n+1] (seed sections 25-26) at the new positions U[n+1].

        P[n+1] makes (V[n+1] - V[n])/tau = nu lap V[n] - (1/rho0) grad_{U[n+1]} P[n+1] + g hold,
        i.e. grad_{U[n+1]} P[n+1] = -(rho0/tau) V'. Taking the divergence at U[n+1] as the seed
        does for P* (eqs 31-32): -tau lap P[n+1] = rho0 div V', with P[n+1] = 0 on the free surface
        of U[n+1]; the same Laplacian model (eq 18) and matrix as eq 41 (``real_pressure_form =
        "divergence"``), or the least-squares form (``real_pressure_least_squares``, the default).
        ``x0``: P*, the starting guess (and the least-squares anchor); ``guess``: the least
        squares' start for P - P* (see ``real_pressure_least_squares``)).
        """
        ptr, end, idx = self._near(pos)
        t = _time.perf_counter()
        n_new = self.number_density_at(pos, ptr, end, idx)
        self.timers["operators"] += _time.perf_counter() - t
        if self.case.solver.real_pressure_form == "least_squares":
            return self.real_pressure_least_squares(pos, dv, dt, n_new, x0, guess=guess)
        t = _time.perf_counter()
        div = self.divergence(pos, dv)
        self.timers["operators"] += _time.perf_counter() - t
        # -tau^2 lap P = rho0 tau div V'  (the scaled form of eq 41's matrix)
        return self.solve_poisson(pos, dt, n_new, self.rho0 * dt * div, x0, "real_pressure_iterations")

    def poisson_start(self, pos, dt, n_new, target, unknown, m, surface):
        """A start for the least squares min |G P - b|: P0 = c z, z the solution of eq 41's matrix A
        (the Laplacian of eq 18, at ``pos``) for the normal equations' right side, A z = G^T b, and
        c = (G z . b) / |G z|^2 the best scale. G^T G and A are both -lap on smooth fields up to a
        constant, so P0 carries the smooth, long part of the answer that Jacobi-CG on G^T G takes
        ~N^0.3 iterations to build (557 / 916 / 1321 at 7 k / 24 k / 88 k particles), and A's
        solve (MIC or multigrid) does not grow with N; the CG is left the short modes. G is built
        again after A's solve rather than kept through it (at 1.3 M particles each is ~0.4 GB).
        Returns (P0 on the unknowns, G)."""
        mask = unknown >= 0
        rhs = np.zeros(self.n)
        rhs[mask] = self.gradient_matrix(pos, unknown, m, surface).rmatvec(target)
        z, _ = self.solve_poisson(pos, dt, n_new, rhs, np.zeros(self.n), "ppe_iterations")
        z = z[mask]
        G = self.gradient_matrix(pos, unknown, m, surface)
        gz = G @ z
        gg = float(np.vdot(gz, gz))
        return (z * (float(np.vdot(gz, target)) / gg) if gg > 0 else z), G

    def real_pressure_least_squares(self, pos, dv, dt, n_new, p_ref, anchor=None, guess=None, start="reference"):
        """P[n+1] minimising sum_i |<grad P>_i + (rho0/tau) V'_i|^2 over the fluid particles at
        U[n+1], P = 0 on the free surface of U[n+1]: the least-squares solution of the seed's
        modified time-difference N-S equation (section 25, after eq 42; section 26) less eq 42,
        grad_{U[n+1]} P[n+1] = grad_{U*} P* = -(rho0/tau) V'. Its normal equations are the
        divergence form -G^T G P = -G^T b with the divergence D = -G^T consistent with the gradient.
        <grad P> is the matrix G of the velocity correction's model (``gradient_matrix``), so
        a pressure that the correction reproduces exactly (a linear one with the renormalised
        model) is recovered exactly. Solved as the normal equations
        (G^T G + delta^2 I)(P - p_ref) = G^T (b - G p_ref) by Jacobi-preconditioned CG, matrix-free
        (``ppe.solve_damped_least_squares``), p_ref = P*. delta = ``anchor`` (default
        ``solver.real_pressure_anchor``) times G's rms column norm holds the unknowns no fluid row sees (wall particles out of every fluid particle's reach) at p_ref,
        and damps the modes that G barely sees (the wide stencil's odd-even modes, the wall
        particles' values) towards p_ref. The momentum residual |G P + (rho0/tau) V'| / |(rho0/tau) V'|
        of p_ref and of P[n+1] is kept in stats ("real_pressure_residual_ref" / "_new"). ``guess``
        (per particle): the CG's start for P - p_ref (the step passes the last step's P[n] - P*[n]:
        4 fewer iterations of 26 on dam_break_2d); zero by default. ``start = "poisson"``: the
        reference is ``poisson_start`` instead of ``p_ref`` (the rest start)."""
        s = self.case.solver
        t = _time.perf_counter()
        count = self._kept_count(pos, n_new)  # taken before detect_surface lets it go
        surface = self.detect_surface(pos, n_new)
        unknown_mask, unknown, m = self.number_unknowns(surface)
        target = -(self.rho0 / dt) * dv.compress(self.fluid, axis=0)  # = dv[fluid]; ~8x faster (7 k: 80 -> 10 us)
        if start == "poisson":
            x_ref, G = self.poisson_start(pos, dt, n_new, target, unknown, m, surface)
        else:
            G = self.gradient_matrix(pos, unknown, m, surface, count)
            x_ref = p_ref[unknown_mask]
        anchor = s.real_pressure_anchor if anchor is None else anchor
        norms2 = G.column_norms2()  # the CG's Jacobi diagonal less damp2, and the anchor's scale
        damp2 = anchor ** 2 * float(norms2.sum()) / max(m, 1)
        self.timers["real_pressure_assembly"] = self.timers.get("real_pressure_assembly", 0.0) + _time.perf_counter() - t
        t = _time.perf_counter()
        # the accuracy of a solve from zero to REAL_PRESSURE_TOLERANCE: relative to G^T b, not to the small rhs
        atol = REAL_PRESSURE_TOLERANCE * float(np.linalg.norm(G.rmatvec(target)))
        y0 = None if guess is None else guess[unknown_mask]
        g_ref = G @ x_ref
        x, it, res = self._without_breakdown(solve_damped_least_squares, "real-pressure solve", G, target, x_ref,
                                             damp2, atol, s.max_iterations, y0, g_ref, norms2)
        self.stats.setdefault("real_pressure_iterations", []).append(int(it))
        bn = max(float(np.linalg.norm(target)), 1e-300)
        self.stats.setdefault("real_pressure_residual_ref", []).append(float(np.linalg.norm(g_ref - target)) / bn)
        self.stats.setdefault("real_pressure_residual_new", []).append(float(np.linalg.norm(G @ x - target)) / bn)
        p = np.zeros(self.n)
        p[unknown_mask] = x
        if not surface.any():  # no free surface (periodic or closed box): mean fluid pressure = 0
            p[unknown_mask] -= p[self.fluid].mean()
        if s.clamp_negative_pressure:
            p[p < 0] = 0.0
        self.timers["real_pressure_solve"] = self.timers.get("real_pressure_solve", 0.0) + _time.perf_counter() - t
        return p, surface

    def gradient_matrix(self, pos, unknown, m, surface, count=None):
        """The velocity correction's gradient model over the pressure unknowns at ``pos``, one
        dim-vector row per fluid particle (a ``ppe.BlockRows``): renormalised off the free-surface
        layer with ``gradient = "renormalised_interior"``, plain eq 19 elsewhere (the P^ floor is
        not linear). ``count``: the particles within re_n of each particle at ``pos``
        (``number_density_and_count``): with re_g <= re_n, row i has room for count[i] entries and
        its diagonal instead of its whole short neighbour list (2D 1.6x, 3D 2.6x the entries). A
        row's entries are its neighbours at 0 < r < re_g (w(r) != 0, r = sqrt(r2)), and in binary
        floating point sqrt(r2) < re exactly when r2 < re^2 (sqrt(re (x) re) = re), the count's
        test: the room is never short."""
        ptr, end, idx = self._near()
        rows = np.flatnonzero(self.fluid)
        start = np.zeros(len(rows) + 1, np.int64)
        room = count[rows] if count is not None and self.re_g <= self.re_n else end[rows] - ptr[rows]
        np.cumsum(room.astype(np.int64) + 1, out=start[1:])
        if self.case.solver.gradient == "renormalised_interior":
            renorm = self.fluid & ~op.near_mask(pos, ptr, end, idx, self.re_g, surface, self.fluid, self.period,
                                                  self.nlist.active)
        else:
            renorm = np.zeros(self.n, np.bool_)
        col, val = op.gradient_block_storage(int(start[-1]), pos.shape[1])
        stop = op.gradient_matrix_blocks(pos, ptr, end, idx, self.re_g, self.grad_coef, rows, start,
                                         unknown, self._carries_pressure, renorm, self.period, col, val)
        # 3D rows had room for 2.6x their entries: G^T G x took 0.41x the time once compacted; 2D rows
        # 1.6x, no gain (0.99x) for a pass of 0.4 ms a step at 5 k, so 2D keeps its rows in place
        if pos.shape[1] == 3:
            col, val, start, stop = op.compacted_block_rows(col, val, start, stop)
        return BlockRows(col, val, start, stop, m)

    def correction(self, pos, p, dt, surface=None):
        """Velocity modifier V' = -(tau/rho0) <grad P*>_{U*} (eqs 26, 31). Gradient model by
        ``solver.gradient``: "min", eq 19 with the P^ = min floor (Koshizuka & Oka), or
        "renormalised_interior" (the default), the moment-matrix corrected eq 19 off the
        free-surface layer (``surface`` and its neighbours within re), the P^ floor in that layer."""
        t = _time.perf_counter()
        ptr, end, idx = self._near()
        src, dst = self._carries_pressure, self.fluid
        if self.case.solver.gradient == "renormalised_interior":
            # renormalised away from the free surface; eq 19 with the P^ floor in the surface layer
            if surface is None:
                surface = np.zeros(self.n, np.bool_)
            layer = op.near_mask(pos, ptr, end, idx, self.re_g, surface, dst, self.period, self.nlist.active)
            g = op.gradient_renormalised(pos, p, ptr, end, idx, self.re_g, self.grad_coef, src, dst & ~layer,
                                         self.period)
            g += op.gradient(pos, p, ptr, end, idx, self.re_g, self.grad_coef, src, dst & layer, self.period, True)
        else:
            g = op.gradient(pos, p, ptr, end, idx, self.re_g, self.grad_coef, src, dst, self.period, True)
        self.timers["operators"] += _time.perf_counter() - t
        return -(dt / self.rho0) * g

    def strain(self, pos, vel, dt):
        """tau |S_i|_F on the fluid particles at ``pos``: the strain of one step, S the symmetric part
        of the renormalised velocity gradient (``gradient_renormalised``, the moment-corrected form of
        the seed's eq 19; wall particles enter with their own velocity). Zero off the fluid."""
        G = self.velocity_gradient(pos, vel, *self._near(pos))
        S = 0.5 * (G + G.transpose(0, 2, 1))
        return dt * np.sqrt((S ** 2).sum(axis=(1, 2)))

    def velocity_gradient(self, pos, vel, ptr, end, idx):
        """G[i, a, b] = d v_a / d x_b on the fluid particles at ``pos``: the renormalised gradient
        (``gradient_renormalised``, exact for a linear field; wall particles enter with their own
        velocity), over the short list (ptr, end, idx). Zero off the fluid."""
        G = np.zeros((self.n, self.dim, self.dim))
        for a in range(self.dim):
            G[:, a, :] = op.gradient_renormalised(pos, np.ascontiguousarray(vel[:, a]), ptr, end, idx, self.re_g,
                                                  self.grad_coef, self._carries_pressure, self.fluid, self.period)
        return G

    def shift(self, pos, vel, e=None):
        """Particle shifting (Fickian, Lind et al. 2012 in number-density form): move each fluid
        particle down the number-density gradient, dr_i = -A l0^2 grad n_i / n0, |dr| <= 0.2 l0;
        on the free surface only the part along the surface. With ``shifting_velocity = "none"``
        velocities are not changed; with "taylor" each shifted particle takes the velocity field at
        its new position, u_i + (dr_i . <grad>) u_i, the gradient being the renormalised form of
        the seed's eq 19 at the unshifted positions (``gradient_renormalised``; wall particles
        enter with their own velocity). With ``shifting_near_boundary`` the fluid within re_l of a
        wall, dummy or free-surface particle is shifted with that coefficient instead; with
        ``shifting_strain`` (``e`` = ``strain``, tau |S|) the coefficient is A_i = A + shifting_strain e_i.
        Applied to U[n+1] after eqs 25 and 27 (not in the seed)."""
        ptr, end, idx = self._near(pos)
        t = _time.perf_counter()
        f = self.fluid
        n_now, g = op.number_density_with_gradient(pos, ptr, end, idx, self.re_n, self._everyone, f, self.period)
        s = self.case.solver
        if e is not None and s.shifting_strain > 0:
            dr = -((s.shifting + s.shifting_strain * e) * self.l0 ** 2 / self.n0)[:, None] * g
        else:
            dr = -(s.shifting * self.l0 ** 2 / self.n0) * g
        surf = f & (n_now < self.beta * self.n0)
        if s.shifting_near_boundary is not None:
            # the boundary layer: the fluid within re_l of a wall, dummy or free-surface particle
            layer = op.near_mask(pos, *self.nlist.full, self.re_l, surf | self.wall | self.dummy, f,
                                 self.period, self.nlist.active)
            dr[layer] = -(s.shifting_near_boundary * self.l0 ** 2 / self.n0) * g[layer]
        if surf.any():
            nrm = g[surf]
            nn = np.sqrt((nrm ** 2).sum(axis=1, keepdims=True))
            nrm = np.divide(nrm, nn, out=np.zeros_like(nrm), where=nn > 0)
            dr[surf] -= (dr[surf] * nrm).sum(axis=1, keepdims=True) * nrm
        mag = np.sqrt((dr ** 2).sum(axis=1, keepdims=True))
        cap = 0.2 * self.l0
        dr *= np.minimum(1.0, cap / np.maximum(mag, 1e-300))
        if s.shifting_velocity == "taylor":
            src = self._carries_pressure
            for a in range(self.dim):
                ga = op.gradient_renormalised(pos, np.ascontiguousarray(vel[:, a]), ptr, end, idx, self.re_g,
                                              self.grad_coef, src, f, self.period)
                vel[f, a] += (dr[f] * ga[f]).sum(axis=1)
        pos[f] += dr[f]
        self.timers["operators"] += _time.perf_counter() - t

    def stabilize(self, pos, vel, dt, ptr, end, idx, surface=None):
        """Dynamic stabilisation (Tsuruta, Khayyer & Gotoh 2013) of the pairs closer than
        ``dynamic_stabilization`` l0, in place. By default after the velocity correction (eq 25);
        with ``dynamic_stabilization_stage = "before_ppe"`` on V*, U* (after eq 24 and the
        collisions), so that eq 41's source sees the stabilisation's velocity and the pressure
        answers its divergence in the same step instead of the next one. With
        ``dynamic_stabilization_layer`` only the fluid within that many l0 of a wall, dummy or
        free-surface particle (``surface``, the free surface of eq 41's solve) is moved. With
        ``dynamic_stabilization_reference = "affine"`` each pair's kick is weighted by the non-affine
        fraction of its relative velocity (``operators.dynamic_stabilization_affine``): silent in a
        linear flow on a strained lattice, today's kick where the velocity gradient vanishes."""
        s = self.case.solver
        t = _time.perf_counter()
        moving, solid = self.fluid, self._carries_pressure | self.dummy
        if s.dynamic_stabilization_layer is not None:
            # only the fluid within the layer distance of a wall/dummy or free-surface particle
            marked = self.wall | self.dummy
            if surface is not None:
                marked = marked | (surface & self.fluid)
            near = op.near_mask(pos, *self.nlist.full, s.dynamic_stabilization_layer * self.l0,
                                marked, self.fluid, self.period, self.nlist.active)
            moving = self.fluid & near
        if s.dynamic_stabilization_reference in ("affine", "affine_approach"):
            # only the part of a close pair's relative velocity that the smooth flow does not explain
            grad = self.velocity_gradient(pos, vel, ptr, end, idx)
            hits, weight = op.dynamic_stabilization_affine(
                pos, vel, grad, self.fluid, ptr, end, idx, s.dynamic_stabilization * self.l0, moving, solid, dt,
                self.period, s.dynamic_stabilization_strength, s.dynamic_stabilization_affine_power,
                s.dynamic_stabilization_reference == "affine_approach",
                s.dynamic_stabilization_affine_part == "closing")
            self.stats["ds_pairs"] += int(hits)
            self.stats["ds_weight"] = self.stats.get("ds_weight", 0.0) + float(weight)
        else:
            self.stats["ds_pairs"] += int(op.dynamic_stabilization(
                pos, vel, ptr, end, idx, s.dynamic_stabilization * self.l0, moving, solid, dt,
                self.period, s.dynamic_stabilization_strength))
        self.timers["operators"] += _time.perf_counter() - t

    # ------------------------------------------------------------------ the step
    def step(self, dt):
        s = self.case.solver
        self.keep_sorted()
        pos, vel = self.predict(dt)
        ptr, end, idx = self._near(pos)
        t = _time.perf_counter()
        if s.collision_distance > 0:
            self.stats["collisions"] += int(op.collide(pos, vel, ptr, end, idx, s.collision_distance * self.l0,
                                                       s.restitution, self.fluid, self._carries_pressure | self.dummy,
                                                       dt, self.period))
        self.walls.apply(pos, vel, self.fluid)
        ptr, end, idx = self._near(pos)
        if s.dynamic_stabilization > 0 and s.dynamic_stabilization_stage == "before_ppe":
            self.stabilize(pos, vel, dt, ptr, end, idx)
            self.walls.apply(pos, vel, self.fluid)
            ptr, end, idx = self._near(pos)
        n_star = self.number_density_at(pos, ptr, end, idx, vel)
        self.timers["operators"] += _time.perf_counter() - t
        if s.compressibility_form == "state" and s.compressibility_start == "rest" and self.step_count == 0:
            p, surface = self.rest_pressure(pos, vel, dt, n_star)
        else:
            p, surface = self.pressure_equation(pos, vel, dt, n_star, self.pressure)  # warm start: last P
        dv = self.correction(pos, p, dt, surface)
        f = self.fluid
        op.apply_velocity_correction(pos, vel, dv, f, dt)  # eqs 25, 27
        e = self.strain(pos, vel, dt) if s.shifting_strain > 0 else None
        ptr = end = idx = None  # the particles moved: let the old lists go before a rebuild (~180 MB at 1.3 M)
        if s.dynamic_stabilization > 0 and s.dynamic_stabilization_stage == "after_correction":
            ptr, end, idx = self._near(pos)
            self.stabilize(pos, vel, dt, ptr, end, idx, surface)
        if s.shifting > 0 or s.shifting_strain > 0:  # shifting 0 + shifting_strain: A_i = shifting_strain tau |S_i|
            # strain of the step at U[n+1] before the stabilisation (as the experiments measured it)
            self.shift(pos, vel, e)
        self.walls.apply(pos, vel, f)
        self.pos, self.vel = pos, vel
        last_difference = self.pressure - self.pressure_temporal  # P[n] - P*[n]: the least squares' start
        self.pressure_temporal = p
        if s.compressibility_form == "state":
            self.update_elastic_pressure(p, surface, dt)
        self.number_density = n_star
        self.free_surface = surface
        if s.real_pressure:
            # from (and, for the least-squares form, anchored at) P*, the nearest known field
            self.pressure, self.free_surface = self.real_pressure(pos, dv, dt, p, last_difference)
        else:
            self.pressure = p
        self.time += dt
        self.step_count += 1
        self.note_courant(dt)
        return {"ppe_iterations": self.stats["ppe_iterations"][-1]}

    # ------------------------------------------------------------------ output
    def extra_fields(self):
        return {
            "number_density": self.number_density,
            "free_surface": self.free_surface.astype(np.int8),
            "pressure_temporal": self.pressure_temporal,
        }

    def summary(self):
        it = self.stats["ppe_iterations"] or [0]
        out = super().summary()
        rp = self.stats.get("real_pressure_iterations")
        if rp:
            out["real_pressure_iterations_mean"] = float(np.mean(rp))
            out["real_pressure_iterations_max"] = int(np.max(rp))
            for k in ("ref", "new"):
                r = self.stats.get(f"real_pressure_residual_{k}")
                if r:
                    out[f"real_pressure_momentum_residual_{k}_median"] = float(np.median(r))
        out.update({
            "ppe_iterations_mean": float(np.mean(it)),
            "ppe_iterations_max": int(np.max(it)),
            "negative_pressure_clamped": self.stats["negative_clamped"],
            "collisions": self.stats["collisions"],
            "dynamic_stabilization_pairs": self.stats["ds_pairs"],  # pair corrections summed over the steps
            # with the "affine" reference: the pairs' non-affine weights phi summed over the steps
            "dynamic_stabilization_weight": self.stats.get("ds_weight", float(self.stats["ds_pairs"])),
            "floating_clusters_anchored": self.stats["floating_clusters"],
            "n0": self.n0, "n0_laplacian": self.n0_l, "lambda": self.lam,
            "compressibility": self.alpha, "bulk_viscosity": self.mu_b, "sound_speed": self.sound_speed,
            "time_split_s": dict(self.timers),
        })
        return out


# "auto" takes MIC at any size when eq 41's compressibility term is this fraction of the
# Laplacian diagonal or more (preconditioner_for). Measured (ninth session, dam_break_2d at 24 k
# particles, the default's state form, fraction ~0.4, two threads): MIC 37 ms a solve (10-13
# iterations), multigrid 90 ms; the absorbing form's 0.45e-9 1/Pa gives a fraction of ~1e-4
AUTO_MIC_DIAGONAL = 0.01
# ... and Jacobi from this fraction on, at any size. Measured (thirteenth
# session, two threads, each step's system solved both ways, dam_break_2d): at 5.5 k unknowns the
# fraction is 3.6% over the first 20 steps (Jacobi 42-47 iterations, MIC 12-14: 0.90-0.99x MIC's
# time), 7-33% up to step 800 (17-35 against 7-11: 0.44-0.82x), 50-63% after the impact (12-13
# against 6: 0.37-0.48x); at 21 k unknowns 1.1-1.9% over the first 15 steps (65-83 against
# 18-21: 0.93-1.33x, so MIC there), 5-16% up to step 270 (23-39 against 9-12: 0.64-0.93x);
# dam_break_3d, 33 k unknowns, one thread: 19 against 7, 0.51-0.56x. MIC's ordering and set-up
# cost more than its fewer iterations save. Sixteenth session (two threads, one system solved
# three ways, three times): dam_break_3d at l0 x 0.565 (100 k fluid), 145 k unknowns, fraction
# 8.9% at step 4: Jacobi 25 iterations 226-248 ms, MIC 9 in 489-511 ms (its set-up ~220 ms),
# multigrid 8 in 768-801 ms; dam_break_2d at l0 / 4, 82 k unknowns, fraction 14% at step 400:
# Jacobi 24 iterations 43-67 ms, MIC 9 in 92-103 ms, multigrid 8 in 127-133 ms. Jacobi's and MIC's
# iterations are both bounded by the fraction, not N, so the size limit of 100 k unknowns that
# gave such systems to MIC (unmeasured there) is gone
AUTO_JACOBI_DIAGONAL = 0.03
# The first step's solve by Jacobi (preconditioner_for). Measured (fourteenth session, two threads,
# the first step's system solved both ways, twice): dam_break_2d, 5.5 k unknowns, alpha = 0: Jacobi
# 175 iterations 102 ms, MIC 40 iterations 90-123 ms; dam_break_3d, 33 k: Jacobi 74, 606-673 ms,
# MIC 27, 516-532 ms. Both cases take Jacobi on every later step, so MIC compiled for this one solve
# only (_eisenstat_setup, pcg_eisenstat, the domain split: 11 s of a cold start)
START_JACOBI = True


def op_weight_l0(re, l0):
    """w(l0): the weight of one neighbour at the lattice spacing (used to anchor floating clusters)."""
    return re / l0 - 1.0
