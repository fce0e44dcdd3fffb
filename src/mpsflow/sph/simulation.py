"""Explicit weakly-compressible SPH (the seed's eq 44: Navier-Stokes closed by p = F(rho)).

One step is velocity Verlet (kick-drift-kick) with the density as a position-like
variable, so the acoustic pair (rho, v) is integrated symplectically; the
continuity and the momentum equation are each evaluated once per step, and the
acceleration at the end of a step is the one at the start of the next:

    v^{n+1/2} = v^n + dt/2 a^n
    rho^{n+1} = rho^n + dt (D rho/Dt)(x^n, v^{n+1/2})
    x^{n+1}   = x^n + dt v^{n+1/2}
    p^{n+1}   = F(rho^{n+1}) on the fluid (Tait)                       (these four: equations.start_step)
    walls: p_w, rho_w, ghost velocity from the fluid at x^{n+1}
                (Adami, Hu & Adams 2012)                               (equations.wall_state)
    a^{n+1}   = a(x^{n+1}, rho^{n+1}, p^{n+1}; v^{n+1/2} in the viscous terms)
    v^{n+1}   = v^{n+1/2} + dt/2 a^{n+1}                               (these two: equations.fluid_forces,
                which also leaves the kernel factors of the next step's continuity equation)

dt = min(cfl_acoustic h / c0, cfl_force sqrt(h / max|a|), cfl_viscous h^2 / nu,
time.courant l0 / max|v|, time.dt_max). Wall and dummy particles are the same
particles MPS uses (geometry.py); all of them are Adami wall particles.
"""
from __future__ import annotations

import math
import time as _time
from types import SimpleNamespace

import numba as nb
import numpy as np

from ..errors import CaseError, SimulationError
from ..neighbors import FixedNeighborList
from ..simulation import ParticleSimulation
from . import equations as eq
from .kernels import KERNELS, sigma


def _row_capacity(dim: int, reach: float) -> int:
    """Neighbour-row capacity for a list radius of ``reach`` spacings: the lattice count with room
    for compression (the list grows when a row overflows)."""
    vol = math.pi * reach ** 2 if dim == 2 else 4.0 / 3.0 * math.pi * reach ** 3
    return int(1.25 * vol) + 8


@nb.njit(cache=True, error_model="numpy")
def _state_ok(pos, vel, p, rho, fluid, lo, hi, period, tank_lo, tank_hi, tank_hi_closed, obs_lo, obs_hi, tol, rho0,
              n_fluid0):
    """True when none of the conditions of ParticleSimulation.check() and WCSPHSimulation.check()
    holds: a non-finite position, velocity or pressure, a particle outside the domain, a changed
    fluid count, a fluid particle beyond a wall face or inside an obstacle (leaked()), a fluid
    density outside 0.7-1.3 rho0. One pass instead of some twenty numpy passes; serial (a few
    microseconds, and no thread barrier per step), each test a loop of its own without branches
    or an early exit (a count of failures), which the compiler vectorises."""
    n, dim = pos.shape
    bad = 0
    nfl = 0
    good = 0  # finite values (|x| < inf: false for NaN and +-inf)
    inf = np.inf
    for i in range(n):
        nfl += fluid[i]
        good += abs(p[i]) < inf
    x = pos.reshape(n * dim)
    v = vel.reshape(n * dim)
    for q in range(n * dim):
        good += (abs(x[q]) < inf) & (abs(v[q]) < inf)
    for a in range(dim):
        if period[a] == 0.0:
            l, u = lo[a], hi[a]
            tl, tu = tank_lo[a] - tol, tank_hi[a] + tol
            closed = tank_hi_closed[a]
            for i in range(n):
                y = pos[i, a]
                bad += (y < l) | (y > u)
                bad += fluid[i] & ((y < tl) | (closed & (y > tu)))
    for k in range(obs_lo.shape[0]):
        for i in range(n):
            inside = fluid[i]
            for a in range(dim):
                inside &= (pos[i, a] > obs_lo[k, a] + tol) & (pos[i, a] < obs_hi[k, a] - tol)
            bad += inside
    dense = 0  # fluid densities within 0.7-1.3 rho0 (NaN is not)
    for i in range(n):
        r = rho[i] / rho0
        dense += fluid[i] & (r >= 0.7) & (r <= 1.3)
    return bad == 0 and good == n * (dim + 1) and dense == nfl and nfl == n_fluid0


class WCSPHSimulation(ParticleSimulation):
    # with the shared ones: the density and its rate, the walls' ghost velocity, the packed state
    # and the acceleration of the last closing kick
    particle_fields = ParticleSimulation.particle_fields + ("rho", "inv_rho", "drho", "vwall", "S", "acc")

    def __init__(self, case):
        s = case.solver.sph
        l0 = case.particles.spacing
        self.h = s.smoothing_ratio * l0
        t = case.tank
        layers = t.wall_layers + t.dummy_layers
        if layers * l0 < 2.0 * self.h * (1 - 1e-9):
            raise CaseError(
                f"case key 'solver.sph.smoothing_ratio' = {s.smoothing_ratio!r}: the kernel support 2h = "
                f"{2 * s.smoothing_ratio:g} l0 is thicker than the {layers} wall + dummy layers; "
                "raise tank.dummy_layers or lower the ratio")
        super().__init__(case, cutoff=2.0 * self.h)
        self.sph = s
        # Adami walls: every wall and dummy particle extrapolates its state from the fluid. The
        # passes read fixed-row lists (the shared list's cells, skin and rebuild rule): a fluid
        # row lists fluid and walls, a wall or dummy row only the fluid it extrapolates from.
        self.kind_i8 = self.kind.astype(np.int8)
        shared = self.nlist
        self.nlist = FixedNeighborList(shared.lo, shared.hi, shared.cutoff, shared.skin, shared.period,
                                       _row_capacity(self.dim, (shared.cutoff + shared.skin) / l0))
        self.nlist.build(self.pos, full=self.fluid)
        self.fidx = np.flatnonzero(self.fluid)
        self.sidx = np.flatnonzero(~self.fluid)
        self.kernel = KERNELS[s.kernel]
        self.sig = sigma(self.kernel, self.dim, self.h)
        self.mass = self.rho0 * l0 ** self.dim
        self.gamma = s.gamma
        self.g_abs = float(np.sqrt((self.gravity ** 2).sum()))
        self.fluid_height = self.initial_fluid_height()
        if s.max_speed == "auto":
            if self.g_abs == 0.0 and s.sound_speed == "auto":
                raise CaseError("case key 'solver.sph.sound_speed' = 'auto': no gravity to estimate the speed "
                                "from; set solver.sph.sound_speed or solver.sph.max_speed")
            self.max_speed = math.sqrt(2.0 * self.g_abs * self.fluid_height)
        else:
            self.max_speed = float(s.max_speed)
        self.c0 = self.max_speed / s.mach if s.sound_speed == "auto" else float(s.sound_speed)
        self.B = self.c0 ** 2 * self.rho0 / self.gamma
        self.rho = np.full(self.n, self.rho0)
        self.inv_rho = np.full(self.n, 1.0 / self.rho0)
        self._hydrostatic_start()
        self.vwall = np.zeros_like(self.pos)
        self.S = np.zeros((self.n, eq.state_width(self.dim)))  # packed state, see equations.pack_state
        self.acc = None
        self.drho = np.zeros(self.n)
        self.amax = 0.0
        self.max_mach = 0.0
        self.dt_limits: dict[str, float] = {}
        self.dt_counts: dict[str, int] = {}
        self.timers = {"neighbors": 0.0, "continuity": 0.0, "walls": 0.0, "momentum": 0.0}
        # per-step work arrays: the continuity factors fluid_forces leaves for the next step (valid
        # for the state at ``at``), the squared |a| and |v| of the fluid rows. A plain
        # namespace, so checkpoints leave them out (they are recomputed from the packed state S).
        self._work = SimpleNamespace(at=None, vmax_at=None, vmax=0.0)
        t = case.tank
        self._check_arrays = SimpleNamespace(  # what the shared check() and leaked() test, as arrays
            tank_lo=np.array(t.min, float), tank_hi=np.array(t.max, float),
            tank_hi_closed=np.array([not (t.open_top and a == self.dim - 1) for a in range(self.dim)], np.bool_),
            obs_lo=np.array([o.min for o in case.obstacle], float).reshape(-1, self.dim),
            obs_hi=np.array([o.max for o in case.obstacle], float).reshape(-1, self.dim))
        self.acceleration()  # the walls' state and the rates of the start (the first frame shows wall pressures)

    # ------------------------------------------------------------------ set-up
    def _hydrostatic_start(self) -> None:
        """Start from hydrostatic equilibrium. In each vertical lattice column a particle with k
        particles above it carries p = rho0 g l0 (k + 1/2) (the weight above it), rho from the
        inverse Tait equation, and the column is compressed to match: each particle's height
        shrinks to l0 rho0 / rho, so that the particle volumes m / rho tile the fluid. (On the
        uncompressed lattice the volumes would be short by p / (rho0 c0^2), and the wall would
        carry the weight only at a bottom pressure about twice that fraction above rho g H.)"""
        f = np.flatnonzero(self.fluid)
        if self.g_abs > 0 and np.allclose(self.gravity[:-1], 0.0) and self.gravity[-1] < 0 and f.size:
            x = self.pos[f]
            key = np.floor((x[:, :-1] - x[:, :-1].min(axis=0)) / self.l0 + 0.5).astype(np.int64)  # lattice columns
            _, col = np.unique(key, axis=0, return_inverse=True)
            col = col.ravel()
            order = np.lexsort((-x[:, -1], col))  # by column, top first
            c = col[order]
            first = np.r_[True, c[1:] != c[:-1]]
            start = np.maximum.accumulate(np.where(first, np.arange(len(c)), 0))
            above = np.arange(len(c)) - start  # particles above, in the same column
            p = np.empty(len(c))
            p[order] = self.rho0 * self.g_abs * self.l0 * (above + 0.5)
            rho = self.rho0 * (1.0 + p / self.B) ** (1.0 / self.gamma)
            self.rho[f] = rho
            # compression: shift each particle down by the shortening of the particles below it
            # (cumulative from the bottom of its column) plus half its own
            short = self.l0 * (1.0 - self.rho0 / rho)
            sh = short[order][::-1]  # by column, bottom first
            cr = c[::-1]
            cum = np.cumsum(sh)
            base = np.where(np.r_[True, cr[1:] != cr[:-1]], cum - sh, 0.0)
            base = np.maximum.accumulate(base)
            below = cum - sh - base
            shift = np.empty(len(c))
            shift[order[::-1]] = below + 0.5 * sh
            self.pos[f, -1] -= shift
            self.nlist.build(self.pos)
        eq.equation_of_state(self.rho, self.pressure, self.inv_rho, self.kind_i8, self.rho0, self.B, self.gamma)

    # ------------------------------------------------------------------ rates
    def _work_arrays(self):
        """The work arrays, (re)allocated for the current neighbour-row capacity."""
        w = self._work
        nf, cap = self.fidx.shape[0], self.nlist.nbr.shape[1]
        if getattr(w, "cj", None) is None or w.cj.shape != (nf, cap):
            w.cj = np.zeros((nf, cap), np.int32)
            w.cw = np.zeros((nf, cap, self.dim))
            w.cc = np.zeros(nf, np.int32)
            w.gw = np.zeros((nf, self.dim))
            w.dd = np.zeros(nf)
            w.a2 = np.zeros(nf)
            w.v2 = np.zeros(nf)
            w.at = None
        return w

    def _bounds(self, w):
        """The fluid rows in one run per numba thread with about equal listed pairs (equations.balanced_chunks),
        for the current neighbour list and thread count."""
        key = (self.nlist.builds, nb.get_num_threads())
        if getattr(w, "bounds_key", None) != key:
            w.bounds = eq.balanced_chunks(self.fidx, self.nlist.cnt, key[1])
            w.bounds_key = key
        return w.bounds

    def _fluid_forces(self, momentum: bool, half_dt: float) -> None:
        s = self.sph
        w = self._work_arrays()
        nl = self.nlist
        if self.acc is None:
            self.acc = np.zeros_like(self.pos)
        eq.fluid_forces(self.S, self.fidx, nl.nbr, nl.cnt, self.kernel, self.h, self.sig, self.mass, self.gravity,
                        self.rho0, self.c0, self.nu, s.artificial_viscosity, s.wall == "no_slip",
                        s.delta if s.density_diffusion != "none" else 0.0, s.density_diffusion == "fourtakas",
                        self.period, momentum, half_dt, self.acc, self.vel, w.cj, w.cw, w.cc, w.gw, w.dd, w.a2, w.v2,
                        self._bounds(w))
        w.at = (self.step_count, self.time)
        if momentum:
            nf = self.fidx.shape[0]
            self.amax = math.sqrt(w.a2.max()) if nf else 0.0
            w.vmax = math.sqrt(w.v2.max()) if nf else 0.0
            w.vmax_at = w.at

    def _wall_state(self, full: bool = False) -> None:
        """Adami's wall state (equations.wall_state). A solid row that lists no fluid gets the same
        constants (p = 0, rho = rho0, no ghost velocity) every step, so after a pass over all solid
        rows for the current neighbour list (``full``, or a new list) only the rows that list fluid
        are evaluated (a fifth of them in the dam break: 2.5x less work)."""
        nl, w = self.nlist, self._work
        key = (nl.builds, id(nl.cnt))
        if full or getattr(w, "walls_key", None) != key:
            rows = self.sidx
            w.wall_rows = self.sidx[nl.cnt[self.sidx] > 0]
            w.walls_key = key
        else:
            rows = w.wall_rows
        eq.wall_state(self.S, rows, self.kind_i8, nl.nbr, nl.cnt, self.kernel, self.h, self.sig, self.gravity,
                      self.rho0, self.B, self.gamma, self.period, self.pressure, self.rho, self.vwall)

    def acceleration(self) -> None:
        """Pressure from the density (Tait), the wall state (Adami), then the fluid's acceleration
        (and the factors of the next continuity evaluation) at the current state."""
        t0 = _time.perf_counter()
        self.nlist.update(self.pos)
        t1 = _time.perf_counter()
        eq.equation_of_state(self.rho, self.pressure, self.inv_rho, self.kind_i8, self.rho0, self.B, self.gamma)
        eq.pack_state(self.S, self.pos, self.vel, self.rho, self.inv_rho, self.pressure, self.kind_i8)
        self._wall_state(full=True)
        t2 = _time.perf_counter()
        self._fluid_forces(True, 0.0)
        t3 = _time.perf_counter()
        self.timers["neighbors"] += t1 - t0
        self.timers["walls"] += t2 - t1
        self.timers["momentum"] += t3 - t2

    # ------------------------------------------------------------------ time step
    def stable_dt(self) -> float:
        s = self.sph
        if self.acc is None:
            self.acceleration()
        lim = {"acoustic": s.cfl_acoustic * self.h / self.c0}
        if self.amax > 0:
            lim["force"] = s.cfl_force * math.sqrt(self.h / self.amax)
        if self.nu > 0:
            lim["viscous"] = s.cfl_viscous * self.h * self.h / self.nu
        v = self._max_speed()
        tc = self.case.time
        lim["dt_max"] = tc.dt_max
        if v > 0:
            lim["courant"] = tc.courant * self.l0 / v
        name = min(lim, key=lim.get)
        self.dt_limits = lim
        self.dt_counts[name] = self.dt_counts.get(name, 0) + 1
        return lim[name]

    def _max_speed(self) -> float:
        """Largest fluid speed: the one the last step's closing kick measured, if the state is still that one."""
        w = self._work
        if w.vmax_at is not None and w.vmax_at == (self.step_count, self.time):
            return w.vmax
        return float(eq.max_norm(self.vel, self.kind_i8))

    def renumbered(self):
        """After ``renumber``: the fixed-row list again (fluid rows full), and the continuity
        factors of the fluid rows, which name neighbours by number, taken again from the packed
        state at the step's start (as after a checkpoint restore)."""
        self.nlist.build(self.pos, full=self.fluid)
        self._work.at = None
        self._work.vmax_at = None

    def step(self, dt):
        self.keep_sorted()
        if self.acc is None:
            self.acceleration()
        if dt > 2.0 * self.h / self.c0 * self.sph.cfl_acoustic and self.case.time.dt != "auto":
            raise CaseError(
                f"case key 'time.dt' = {self.case.time.dt!r}: above twice the acoustic limit "
                f"{self.sph.cfl_acoustic:g} h / c0 = {self.sph.cfl_acoustic * self.h / self.c0:.3g} s of WCSPH; "
                "use time.dt = 'auto'")
        w = self._work_arrays()
        if w.at != (self.step_count, self.time):  # e.g. after a checkpoint restore: from the packed state
            self._fluid_forces(False, 0.0)
        nl, g = self.nlist, self.walls
        t0 = _time.perf_counter()
        # kick, continuity, drift, wall guard, Tait, packed fluid rows (equations.start_step)
        count = eq.start_step(self.S, self.fidx, w.cj, w.cw, w.cc, w.gw, w.dd, self.pos, self.vel, self.acc,
                              self.rho, self.drho, self.inv_rho, self.pressure, 0.5 * dt, dt, self.rho0, self.B,
                              self.gamma, self.fluid, g.lo, g.hi, g.closed_hi, g.obs_lo, g.obs_hi, g.restitution,
                              self._bounds(w))
        g.count += int(count)  # a guard only: Adami walls should never need it
        t1 = _time.perf_counter()
        if nl.update(self.pos):  # the shared rebuild rule (neighbors.displacement_spread2)
            w = self._work_arrays()
        t2 = _time.perf_counter()
        self._wall_state()
        t3 = _time.perf_counter()
        self.time += dt
        self.step_count += 1
        self._fluid_forces(True, 0.5 * dt)  # momentum, closing kick, the next step's continuity factors
        t4 = _time.perf_counter()
        tm = self.timers
        tm["continuity"] += t1 - t0
        tm["neighbors"] += t2 - t1
        tm["walls"] += t3 - t2
        tm["momentum"] += t4 - t3
        v = w.vmax
        self.max_mach = max(self.max_mach, v / self.c0)
        self.max_courant = max(self.max_courant, v * dt / self.l0)
        return {}

    def check_courant(self, dt: float) -> None:
        """The shared blow-up guard, from the speed the step measured while the state is unchanged."""
        w = self._work
        if w.vmax_at is not None and w.vmax_at == (self.step_count, self.time):
            limit = getattr(self.case.time, "courant_limit", self.courant_limit)
            if w.vmax * dt / self.l0 <= limit:
                return
        super().check_courant(dt)

    def check(self) -> None:
        """The shared checks, then the density: a fluid density off by more than 30% means the
        weakly-compressible model has broken down (Mach far above 0.1, or an instability).
        One compiled scan looks for any of these; only when it finds one do the shared checks
        run (and say which)."""
        c = self._check_arrays
        if _state_ok(self.pos, self.vel, self.pressure, self.rho, self.fluid, self.lo, self.hi, self.period,
                     c.tank_lo, c.tank_hi, c.tank_hi_closed, c.obs_lo, c.obs_hi, 0.5 * self.l0, self.rho0,
                     self.n_fluid0):
            return
        super().check()
        r = self.rho[self.fluid] / self.rho0
        bad = ~np.isfinite(r) | (r < 0.7) | (r > 1.3)
        if bad.any():
            i = int(np.flatnonzero(self.fluid)[np.flatnonzero(bad)[0]])
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: fluid particle {self.ids[i]} has density "
                f"{self.rho[i]:.6g} ({self.rho[i] / self.rho0:.3f} rho0) at {self.pos[i].tolist()}; "
                "hint: raise solver.sph.sound_speed or lower solver.sph.cfl_acoustic")

    # ------------------------------------------------------------------ output
    def extra_fields(self):
        return {"density": self.rho}

    def summary(self):
        out = super().summary()
        f = self.fluid
        ratio = self.rho[f] / self.rho0
        bound = max(self.dt_counts, key=self.dt_counts.get) if self.dt_counts else "fixed (time.dt)"
        out.update({
            "sound_speed": self.c0,
            "max_speed_estimate": self.max_speed,
            "max_mach": self.max_mach,
            "smoothing_length": self.h,
            "kernel": self.sph.kernel,
            "dt_bound_by": bound,
            "dt_bound_counts": dict(self.dt_counts),
            "dt_limits_last_s": dict(self.dt_limits),
            "density_ratio_min": float(ratio.min()) if ratio.size else 1.0,
            "density_ratio_max": float(ratio.max()) if ratio.size else 1.0,
            "time_split_s": dict(self.timers),
        })
        return out
