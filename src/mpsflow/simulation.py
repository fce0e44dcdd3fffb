"""What every particle method shares: the model built from a case, the state, probes, frames.

A method is a subclass of :class:`ParticleSimulation` that implements ``step(dt)``
(its integrator, mapping one state to the next), ``stable_dt()`` and optionally
``extra_fields()``. Geometry, neighbour search, probes, checks and output are here.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .errors import SimulationError
from .geometry import DUMMY, FLUID, WALL, build_particles, domain_bounds, initial_velocity, period_lengths
from .mps.operators import weighted_average
from .neighbors import NeighborList
from .walls import BoxWalls


@nb.njit(cache=True)
def fastest(vel, mask):
    """(|v| largest over the ``mask`` particles, its index; 0.0, -1 with none): the Courant
    number's speed, three times a step, in one compiled pass instead of numpy's masked copies."""
    best = -1.0
    k = -1
    for i in range(vel.shape[0]):
        if not mask[i]:
            continue
        s = 0.0
        for a in range(vel.shape[1]):
            s += vel[i, a] * vel[i, a]
        if s > best:
            best = s
            k = i
    return (np.sqrt(best), k) if k >= 0 else (0.0, -1)


@nb.njit(cache=True)
def first_invalid(pos, vel, pressure, lo, hi, period):
    """(0, i): particle i has a non-finite position, velocity or pressure; (1, i): particle i is
    outside [lo, hi] along a non-periodic axis; (-1, -1): neither (the first such i)."""
    n, dim = pos.shape
    for i in range(n):
        ok = np.isfinite(pressure[i])
        for a in range(dim):
            ok = ok and np.isfinite(pos[i, a]) and np.isfinite(vel[i, a])
        if not ok:
            return 0, i
    for i in range(n):
        for a in range(dim):
            if period[a] == 0 and (pos[i, a] < lo[a] or pos[i, a] > hi[a]):
                return 1, i
    return -1, -1


class ParticleSimulation:
    output_name = "particles"
    # blow-up guard: stop when a fluid particle moves more than this many spacings in one step
    courant_limit = 1.0
    # the state's per-particle arrays, renumbered together by ``renumber`` (a method adds its
    # own); the kinds are not among them: only the fluid is renumbered, within the fluid's slots
    particle_fields = ("pos", "vel", "pressure", "ids")
    sorts = 0  # times the state was renumbered (``renumber``: by ``sort_particles`` in cell order)

    def __init__(self, case, cutoff: float, period=None, short_cutoff: float | None = None):
        self.case = case
        self.dim = case.dim
        ps = build_particles(case)
        self.l0 = ps.spacing
        # static model
        self.kind = ps.kind
        self.fluid = ps.kind == FLUID
        self.wall = ps.kind == WALL
        self.dummy = ps.kind == DUMMY
        self.ids = np.arange(len(ps.kind), dtype=np.int64)
        self.lo, self.hi = domain_bounds(case)
        self.period = period_lengths(case) if period is None else np.asarray(period, float)
        self.gravity = np.asarray(case.physics.gravity, float)
        self.rho0 = case.fluid.density
        self.nu = case.fluid.viscosity
        # time-varying state
        self.pos = ps.pos
        self.vel = np.zeros_like(ps.pos)
        self.vel[self.fluid] = initial_velocity(case, ps.pos[self.fluid])
        self.pressure = np.zeros(len(ps.kind))
        self.time = 0.0
        self.step_count = 0
        self.n_fluid0 = int(self.fluid.sum())
        self.nlist = NeighborList(self.lo, self.hi, cutoff, case.solver.neighbor_skin * self.l0, self.period,
                                  short_cutoff)
        self.nlist.build(self.pos, active=~self.dummy)  # dummy particles need no list of their own
        self.max_courant = 0.0
        self.courant_exceeded = 0
        self.walls = BoxWalls(case, self.period)
        self._probe_setup()

    def initial_fluid_height(self) -> float:
        """Height of the case's fluid along gravity: top of the highest block minus bottom of the
        lowest (blocks' vertical axis = the last one)."""
        blocks = self.case.fluid.block
        return max(b.max[-1] for b in blocks) - min(b.min[-1] for b in blocks)

    # ------------------------------------------------------------------ counts
    @property
    def n(self) -> int:
        return self.pos.shape[0]

    def counts(self) -> dict:
        return {"fluid": int(self.fluid.sum()), "wall": int(self.wall.sum()), "dummy": int(self.dummy.sum())}

    # ------------------------------------------------------------------ time step
    def courant_dt(self) -> float:
        """dt = min(dt_max, C l0 / v_max), v_max over fluid particles (Courant condition)."""
        t = self.case.time
        v = fastest(self.vel, self.fluid)[0]
        dt = t.dt_max if v == 0 else min(t.dt_max, t.courant * self.l0 / v)
        return dt

    def stable_dt(self) -> float:
        return self.courant_dt()

    def note_courant(self, dt: float) -> None:
        v = fastest(self.vel, self.fluid)[0]
        self.max_courant = max(self.max_courant, v * dt / self.l0)

    # ------------------------------------------------------------------ particle order
    def keep_sorted(self) -> None:
        """Renumber the fluid in cell order every ``solver.sort_every`` steps (0: never), before the
        step: the fluid mixes as it moves, and its neighbours' data drift apart in memory (2D 20 k
        after 1 s of the dam break: 0.86x the step time once sorted; docs/performance.md)."""
        k = self.case.solver.sort_every
        if k and self.step_count and self.step_count % k == 0:
            self.sort_particles()

    def sort_particles(self) -> None:
        """Renumber the fluid particles in the order of cells l0 wide (``neighbors.cell_order``) among
        the fluid's own slots, taking every array of ``particle_fields`` along (``ids`` keeps each
        particle's number for output and messages); walls and dummies do not move and keep theirs.
        The neighbour list is built again (``renumbered``). The physics is unchanged; sums over
        neighbours run in another order, so results differ in the last bits."""
        slots = np.flatnonzero(self.fluid)
        order = self.nlist.cell_order(self.pos, self.l0)
        perm = np.arange(self.n)
        perm[slots] = order.compress(self.fluid[order])  # the fluid in cell order
        self.renumber(perm)

    def renumber(self, perm: np.ndarray) -> None:
        """Renumber the state: the particle now at ``perm[k]`` becomes particle slot k, in every array
        of ``particle_fields``; then ``renumbered``. ``perm`` is a permutation of 0..n-1 that maps
        fluid slots onto fluid slots (the kinds stay where they are)."""
        perm = np.asarray(perm)
        ok = perm.shape == (self.n,) and np.issubdtype(perm.dtype, np.integer) and (
            self.n == 0 or (perm.min() >= 0 and perm.max() < self.n))
        if ok:  # each slot taken once (O(n): this runs every sort_every steps)
            seen = np.zeros(self.n, np.bool_)
            seen[perm] = True
            ok = bool(seen.all()) and np.array_equal(self.fluid[perm], self.fluid)
        if not ok:
            raise ValueError(f"perm: not a permutation of the {self.n} particles that keeps the fluid in the fluid's slots")
        done = {}  # one array under two names (P and P* with the real pressure off) stays one
        for name in self.particle_fields:
            a = getattr(self, name)
            if a is not None:
                if id(a) not in done:
                    done[id(a)] = np.take(a, perm, axis=0)
                setattr(self, name, done[id(a)])
        self.sorts += 1
        self.renumbered()

    def renumbered(self) -> None:
        """What ``renumber`` leaves a method to redo: here the neighbour list."""
        self.nlist.build(self.pos)

    def id_order(self) -> np.ndarray | None:
        """The state's index of each particle number (``ids`` inverted: particle ``id`` k is at
        ``id_order()[k]``), None while the state is numbered as built (``ids`` = 0..n-1)."""
        if not self.sorts:
            return None
        at = np.empty_like(self.ids)
        at[self.ids] = np.arange(self.n)
        return at

    # ------------------------------------------------------------------ probes
    def _probe_setup(self) -> None:
        self.probes = list(self.case.probe)
        self._pressure_pts = np.array([p.at for p in self.probes if p.kind == "pressure"], float).reshape(-1, self.dim)
        self.probe_re = self.case.solver.re_gradient * self.l0

    def probe_values(self) -> dict[str, float]:
        out: dict[str, float] = {}
        pv = iter(())
        if len(self._pressure_pts):
            src = self.fluid | self.wall
            pv = iter(weighted_average(self._pressure_pts, self.pos, self.pressure, self.probe_re, src, self.period))
        fp = self.pos.compress(self.fluid, axis=0)  # = pos[fluid]; 2D boolean indexing is ~7x slower
        half = 0.5 * self.l0
        for p in self.probes:
            if p.kind == "pressure":
                out[p.name] = float(next(pv))
            elif p.kind == "height":
                h = np.asarray(p.at, float)
                near = np.all(np.abs(fp[:, :-1] - h) <= self.l0, axis=1) if self.dim == 2 else (
                    np.sqrt(((fp[:, :-1] - h) ** 2).sum(axis=1)) <= self.l0)
                out[p.name] = float(fp[near, -1].max() + half) if near.any() else float(self.case.tank.min[-1])
            elif p.kind == "max_speed":
                out[p.name] = float(np.sqrt((self.vel.compress(self.fluid, axis=0) ** 2).sum(axis=1)).max())
            elif p.kind == "kinetic_energy":  # per unit depth in 2D: sum m |v|^2 / 2, m = rho0 l0^d
                out[p.name] = float(0.5 * self.rho0 * self.l0 ** self.dim * (self.vel.compress(self.fluid, axis=0) ** 2).sum())
            elif p.kind == "front":
                ax = 0 if p.axis is None else p.axis
                out[p.name] = float(fp[:, ax].max() + half)
        return out

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        """Stop with a clear message on NaN/Inf, a particle out of the domain, or lost fluid."""
        what, i = first_invalid(self.pos, self.vel, np.ascontiguousarray(self.pressure, dtype=np.float64),
                                np.asarray(self.lo, np.float64), np.asarray(self.hi, np.float64),
                                np.asarray(self.period, np.float64))
        if what == 0:
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: non-finite value at particle {self.ids[i]} "
                f"(position {self.pos[i].tolist()}); hint: reduce time.courant or time.dt_max")
        if what == 1:
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: particle {self.ids[i]} left the domain "
                f"at {self.pos[i].tolist()} (domain {self.lo.tolist()}..{self.hi.tolist()}); hint: reduce time.courant")
        if int(self.fluid.sum()) != self.n_fluid0:
            raise SimulationError(f"step {self.step_count}: fluid particle count changed")
        leak = self.leaked()
        if leak.size:
            i = int(leak[0])
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: fluid particle {self.ids[i]} crossed a wall "
                f"at {self.pos[i].tolist()}; hint: reduce time.courant or time.dt_max")

    def check_courant(self, dt: float) -> None:
        """Stop when the Courant number |v| dt / l0 of a fluid particle after the step is above
        ``courant_limit`` (the step moved it further than the neighbour search and the collision
        model can follow)."""
        if not self.n_fluid0:
            return
        v, i = fastest(self.vel, self.fluid)
        c = float(v) * dt / self.l0
        limit = getattr(self.case.time, "courant_limit", self.courant_limit)
        if c > limit and getattr(self.case.time, "on_courant", "stop") == "warn":
            if not self.courant_exceeded:
                import sys

                print(f"mpsflow: warning: step {self.step_count}, t = {self.time:.6g} s: Courant number "
                      f"{c:.3g} above time.courant_limit = {limit:g} (on_courant = 'warn': counted, run goes on)",
                      file=sys.stderr)
            self.courant_exceeded += 1
            return
        if c > limit:
            raise SimulationError(
                f"step {self.step_count}, t = {self.time:.6g} s: Courant number {c:.3g} above the limit "
                f"{limit:g} at fluid particle {self.ids[i]} (position {self.pos[i].tolist()}, "
                f"speed {v:.3g} m/s, dt = {dt:.3g} s); hint: reduce time.courant, time.dt_max or time.dt")

    def leaked(self) -> np.ndarray:
        """Fluid particles more than l0/2 beyond a tank wall's inner face or inside an obstacle."""
        t = self.case.tank
        tol = 0.5 * self.l0
        fp = self.pos
        bad = np.zeros(self.n, bool)
        for a in range(self.dim):
            if self.period[a] > 0:
                continue
            bad |= fp[:, a] < t.min[a] - tol
            if not (t.open_top and a == self.dim - 1):
                bad |= fp[:, a] > t.max[a] + tol
        for ob in self.case.obstacle:
            bad |= np.all((fp > np.asarray(ob.min) + tol) & (fp < np.asarray(ob.max) - tol), axis=1)
        return np.flatnonzero(bad & self.fluid)

    # ------------------------------------------------------------------ output
    def extra_fields(self) -> dict[str, np.ndarray]:
        return {}

    def frame(self) -> dict:
        data = {
            "velocity": self.vel,
            "pressure": self.pressure,
            "kind": self.kind.astype(np.int32),
            "id": self.ids.astype(np.int64),
        }
        data.update(self.extra_fields())
        points = self.wrapped_positions()
        at = self.id_order()
        if at is not None:  # point k of every frame is particle id k, however the state is numbered
            points = np.take(points, at, axis=0)
            data = {k: np.take(v, at, axis=0) for k, v in data.items()}
        return {"points": points, "point_data": data}

    def wrapped_positions(self) -> np.ndarray:
        """Positions with periodic axes wrapped into [tank.min, tank.max) (the state keeps them
        unwrapped; every kernel uses minimum images)."""
        if not (self.period > 0).any():
            return self.pos
        lo = np.asarray(self.case.tank.min, float)
        per = np.where(self.period > 0, self.period, 1.0)
        w = lo + np.mod(self.pos - lo, per)
        return np.where(self.period > 0, w, self.pos)

    def movie_frame(self):
        """Fluid and wall particles in the vertical plane (x, vertical) and their pressure."""
        show = ~self.dummy
        pts = self.wrapped_positions()[show]
        if self.dim == 3:
            pts = pts[:, [0, 2]]
        return pts.copy(), self.pressure[show].copy(), self.kind[show].copy()

    def movie_frame_from_frame(self, points: np.ndarray, point_data: dict):
        """:meth:`movie_frame` of a frame read back from its VTU file (resume rebuilds the animation)."""
        kind = np.asarray(point_data["kind"]).astype(self.kind.dtype)
        show = kind != DUMMY
        pts = np.asarray(points)[show][:, [0, 2] if self.dim == 3 else [0, 1]]
        return pts.copy(), np.asarray(point_data["pressure"], np.float64)[show].copy(), kind[show].copy()

    def summary(self) -> dict:
        return {"max_courant": self.max_courant, "courant_exceeded": self.courant_exceeded,
                "neighbor_builds": self.nlist.builds, "wall_reflections": self.walls.count,
                "particle_sorts": self.sorts}
