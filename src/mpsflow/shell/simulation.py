"""ShellSimulation: the thin elastic body method behind ``[solver] method = "shell"``."""
from __future__ import annotations

import math
import time as _time

import numpy as np

from . import aero as _aero
from . import contact as _contact
from . import mesh as _mesh
from .config import ShellSection
from .integrator import FIXED, NORMAL, Constraints, advance, explicit_velocity, implicit_step
from .material import Material, make_operator

PROBE_KINDS = ("displacement", "position", "velocity", "kinetic_energy", "elastic_energy",
               "max_displacement")


def build_mesh(cfg) -> _mesh.ShellMesh:
    m = cfg
    if m.kind == "rectangle":
        return _mesh.rectangle(m.size, m.resolution, m.origin, m.axis_u, m.axis_v, m.diagonal, m.curvature)
    if m.kind == "strip":
        return _mesh.strip(m.size[0], m.size[1], m.resolution[0], m.origin, m.axis_u, m.axis_v)
    if m.kind == "petal":
        return _mesh.petal(m.size[0], m.size[1], m.resolution, m.origin, m.axis_u, m.axis_v, m.curvature,
                           m.diagonal)
    if m.kind == "wing":
        return _mesh.wing(m.size[0], m.size[1], m.resolution, m.origin, m.root_chord_fraction, m.sweep,
                          m.pair, m.diagonal)
    if m.kind == "file":
        return _mesh.from_file(m.path, m.scale, m.origin)
    raise ValueError(f"unknown mesh kind {m.kind!r}")


def material_from_config(c) -> Material:
    rho_a = c.areal_density if c.areal_density is not None else c.density * c.thickness
    return Material(young=c.young, poisson=c.poisson, thickness=c.thickness, areal_density=rho_a,
                    bending=c.bending, damping_mass=c.damping_mass, damping_membrane=c.damping_membrane,
                    damping_bending=c.damping_bending)


def rotation_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation matrices (..., 3, 3) about the unit ``axis`` by ``angle``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.asarray(angle, float)[..., None, None]
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * (Kx @ Kx)


def smooth_ramp(t: float, ramp: float) -> float:
    """0 -> 1 smoothstep over [0, ramp] (1 when ramp = 0)."""
    if ramp <= 0:
        return 1.0
    s = min(max(t / ramp, 0.0), 1.0)
    return s * s * (3 - 2 * s)


def clamp_hinge_correction(op, tris: np.ndarray, prescribed: np.ndarray) -> int:
    """Clamped edges: a hinge between a support triangle (all three vertices
    prescribed) and a free one represents only the plate side of its dual area, so
    k = D |e|^2 / (2 A_free) instead of D |e|^2 / (2 (A1 + A2)) (restores second-order
    convergence of the clamped cantilever). Returns the number of corrected hinges."""
    H = op.hinges
    if len(H) == 0 or not prescribed.any():
        return 0
    X = op.X
    area = lambda a, b, c: 0.5 * np.linalg.norm(np.cross(X[b] - X[a], X[c] - X[a]), axis=1)  # noqa: E731
    A1 = area(H[:, 0], H[:, 1], H[:, 2])
    A2 = area(H[:, 1], H[:, 0], H[:, 3])
    edge = prescribed[H[:, 0]] & prescribed[H[:, 1]]
    s1 = edge & prescribed[H[:, 2]] & ~prescribed[H[:, 3]]
    s2 = edge & prescribed[H[:, 3]] & ~prescribed[H[:, 2]]
    op.kh[s1] *= (A1[s1] + A2[s1]) / A2[s1]
    op.kh[s2] *= (A1[s2] + A2[s2]) / A1[s2]
    return int(s1.sum() + s2.sum())


def _g(obj, name, default=None):
    return getattr(obj, name, default) if obj is not None else default


class ShellSimulation:
    output_name = "shell"

    def __init__(self, case):
        self.case = case
        cfg = case.shell
        if isinstance(cfg, dict):
            cfg = ShellSection.model_validate(cfg)
        if cfg is None:
            cfg = ShellSection()
        self.cfg = cfg
        solver = _g(case, "solver")
        self.integrator = _g(solver, "integrator", None) or cfg.integrator
        if self.integrator not in ("implicit", "explicit"):
            self.integrator = cfg.integrator
        self.linear = _g(solver, "linear", None) or cfg.linear
        g = list(_g(case.physics, "gravity", [0.0, 0.0, -9.81]) or [0.0, 0.0, 0.0])
        self.gravity = np.zeros(3)
        self.gravity[: len(g)] = g[:3]
        self.mesh = build_mesh(cfg.mesh)
        self.material = material_from_config(cfg.material)
        self.op = make_operator(self.mesh, self.material, project=(cfg.hessian == "projected"))
        X = self.mesh.X
        n = len(X)
        self.X = X
        self.u = np.zeros((n, 3))
        self.v = np.zeros((n, 3))
        self.time = 0.0
        self.step_count = 0
        # constraints from the rest shape
        self.pinned = _mesh.select(self.mesh, cfg.pin) | _mesh.select_boxes(X, cfg.pin_box)
        self.motions = []
        for mo in cfg.motion:
            sel = _mesh.select(self.mesh, mo.select) | _mesh.select_boxes(X, mo.box)
            self.motions.append((mo, np.nonzero(sel)[0]))
        self.prescribed = self.pinned.copy()
        for _, idx in self.motions:
            self.prescribed[idx] = True
        clamp_hinge_correction(self.op, self.mesh.triangles, self.prescribed)
        self.point_load = np.zeros((n, 3))
        for ld in cfg.load:
            sel = _mesh.select(self.mesh, ld.select) | _mesh.select_boxes(X, ld.box)
            if sel.any():
                self.point_load[sel] += np.asarray(ld.force) / sel.sum()
        self.obstacles = [
            _contact.Obstacle(o.kind, np.asarray(o.center, float), np.asarray(o.normal, float), o.radius,
                              np.asarray(o.half_size, float), o.friction) for o in cfg.obstacle]
        # probes
        self.probes = []
        for p in list(_g(case, "probe", []) or []):
            kind = p.kind
            if kind not in PROBE_KINDS:
                raise ValueError(f"shell probe {p.name!r}: unknown kind {kind!r} (supported: {PROBE_KINDS})")
            at = _g(p, "at", None)
            idx = -1
            if at is not None:
                a = np.zeros(3)
                a[: len(at)] = at[:3]
                idx = int(np.argmin(np.linalg.norm(X - a, axis=1)))
            elif kind in ("displacement", "position", "velocity"):
                raise ValueError(f"shell probe {p.name!r}: kind {kind!r} needs 'at'")
            comp = _g(p, "component", None)
            if comp is None:
                comp = _g(p, "axis", None)
            self.probes.append((p.name, kind, idx, comp))
        # stats
        self.stats = dict(cg_iterations=0, cg_max=0, t_assemble=0.0, t_solve=0.0, t_step=0.0, contacts=0,
                          projected=0)
        self._omega_max = None
        self._dv_hist = []  # the last (up to three) dv, oldest first
        self._anchor = None
        self._released = np.zeros(n, bool)

    # ------------------------------------------------------------ helpers
    @property
    def x(self) -> np.ndarray:
        return self.X + self.u

    def prescribed_positions(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Target positions at time t for the prescribed vertices (indices, positions).
        Pins hold, and motions move, the positions the vertices had at the first step
        (the rest shape unless ``u`` was set before stepping)."""
        if self._anchor is None:
            self._anchor = self.x.copy()
        A = self._anchor
        tgt = A.copy()
        for mo, idx in self.motions:
            if mo.kind == "rotate":
                ang = math.radians(mo.amplitude) * math.sin(2 * math.pi * mo.frequency * t + math.radians(mo.phase))
                ang *= smooth_ramp(t, mo.ramp)
                o = np.asarray(mo.origin, float)
                angs = ang * (self.mesh.side[idx] if mo.mirror else np.ones(len(idx)))
                R = rotation_matrix(mo.axis, angs)
                tgt[idx] = o + np.einsum("nij,nj->ni", R, A[idx] - o)
            else:
                stop = math.inf if mo.stop is None else mo.stop
                s = min(max(t - mo.start, 0.0), stop - mo.start)
                tgt[idx] = A[idx] + s * np.asarray(mo.velocity, float)
        idx = np.nonzero(self.prescribed)[0]
        return idx, tgt[idx]

    def external_force(self, x, v, t) -> tuple[np.ndarray, np.ndarray | None]:
        """f[n+1]: gravity M g + point loads + aerodynamic face forces (evaluated at the
        step start). Returns (forces, drag damping blocks or None)."""
        f = self.op.mass[:, None] * self.gravity[None, :] + self.point_load
        D = None
        a = self.cfg.aero
        if a.enabled:
            wind = np.asarray(a.wind, float)
            if a.gust_amplitude:
                wind = wind * (1.0 + a.gust_amplitude * math.sin(2 * math.pi * a.gust_frequency * t))
            fa, D = _aero.aero_forces(x, v, self.mesh.triangles, a.air_density, a.drag, a.lift, wind)
            f = f + fa
            if not a.implicit_drag:
                D = None
        return f, D

    def constraints(self, x, v, tau, t_next) -> Constraints:
        n = len(x)
        cons = Constraints.free(n)
        idx, tgt = self.prescribed_positions(t_next)
        cons.kind[idx] = FIXED
        cons.z[idx] = (tgt - x[idx]) / tau - v[idx]
        if self.obstacles:
            act, nrm, target, _ = _contact.contact_constraints(self.obstacles, x, v, tau,
                                                               self.cfg.contact_thickness, ~self.prescribed,
                                                               self._released)
            if act.any():
                cons.kind[act] = NORMAL
                cons.normal[act] = nrm[act]
                vn = np.einsum("ij,ij->i", v[act], nrm[act])
                cons.z[act] = (target[act] - vn)[:, None] * nrm[act]
        return cons

    # ------------------------------------------------------------ API
    def omega_max(self) -> float:
        """Highest angular frequency sqrt(lambda_max(M^-1 dK/du)) of the free vertices
        at the current state (scipy eigsh on M^-1/2 K M^-1/2)."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        K = self.op.stiffness_matrix(self.x)
        free = np.repeat(~self.prescribed, 3)
        m = np.repeat(self.op.mass, 3)[free]
        s = sp.diags(1.0 / np.sqrt(m))
        A = s @ K[free][:, free] @ s
        if A.shape[0] <= 3:
            return float(np.sqrt(max(np.linalg.eigvalsh(A.toarray()).max(), 0.0)))
        lam = spla.eigsh(A, k=1, which="LA", tol=1e-6, return_eigenvectors=False, maxiter=5000)
        return float(np.sqrt(max(lam[0], 0.0)))

    def stable_dt(self) -> float:
        """dt for time.dt = "auto": implicit -> min(shell.dt_implicit, output interval,
        time.dt_max); explicit -> explicit_safety * 2 / omega_max."""
        caps = [self.cfg.dt_implicit]
        out = _g(_g(self.case, "output"), "interval", None)
        if isinstance(out, (int, float)) and out > 0:
            caps.append(float(out))
        dtmax = _g(_g(self.case, "time"), "dt_max", None)
        if isinstance(dtmax, (int, float)) and dtmax > 0:
            caps.append(float(dtmax))
        if self.integrator == "explicit":
            if self._omega_max is None:
                self._omega_max = self.omega_max()
            w = self._omega_max
            dt = self.cfg.explicit_safety * 2.0 / w if w > 0 else min(caps)
            return float(min(dt, *caps[1:])) if len(caps) > 1 else float(dt)
        return float(min(caps))

    def cg_guess(self) -> np.ndarray | None:
        """CG start: dv extrapolated quadratically from the last three steps
        (3 dv[n-1] - 3 dv[n-2] + dv[n-3]; linearly, 2 dv[n-1] - dv[n-2], after two
        steps, the last dv after one, none at the first). Only the start changes: CG
        still iterates to cg_tol (cloth_hanging: 11.4 -> 10.0 iterations against
        the linear extrapolation)."""
        h = self._dv_hist
        if not h:
            return None
        if len(h) == 1:
            return h[-1]
        if len(h) == 2:
            return 2.0 * h[-1] - h[-2]
        return 3.0 * (h[-1] - h[-2]) + h[-3]

    def step(self, dt: float) -> dict:
        t0 = _time.perf_counter()
        tau = float(dt)
        x = self.x
        v = self.v
        t1 = self.time + tau
        f, D = self.external_force(x, v, self.time)
        cons = self.constraints(x, v, tau, t1)
        stats = {}
        if self.integrator == "implicit":
            res = implicit_step(self.op, self.u, v, f, tau, cons, self.linear, self.cfg.cg_tol,
                                self.cfg.cg_max_iter, extra_damping=D, guess=self.cg_guess(),
                                preconditioner=self.cfg.cg_preconditioner)
            self._dv_hist = self._dv_hist[-2:] + [res.dv]
            u_new, v_new = advance(self.u, v, res.du, res.dv)
            impulse = res.reaction
            self.stats["cg_iterations"] += res.iterations
            self.stats["cg_max"] = max(self.stats["cg_max"], res.iterations)
            self.stats["t_assemble"] += res.t_assemble
            self.stats["t_solve"] += res.t_solve
            stats.update(cg_iterations=res.iterations, cg_residual=res.residual)
        else:
            v_new = explicit_velocity(self.op, self.u, v, f, tau, cons)
            u_new = self.u + tau * v_new
            impulse = self.op.mass[:, None] * (v_new - v)
        # friction on contact vertices, then hard non-penetration
        nc = int(np.sum(cons.kind == NORMAL))
        if self.obstacles:
            m = cons.kind == NORMAL
            self._released[:] = False
            if m.any():
                jn = np.einsum("ij,ij->i", impulse[m], cons.normal[m])
                # adhesive impulse: the vertex wants to lift off -> not constrained next step
                scale = np.abs(self.op.mass[m]) * (np.linalg.norm(self.gravity) + 1.0) * tau
                self._released[np.nonzero(m)[0][jn < -1e-6 * scale]] = True
                _, _, idx = _contact.closest_contact(self.obstacles, x[m])
                mu = np.array([self.obstacles[k].friction for k in idx])
                if np.any(mu > 0):
                    v_new[m] = _contact.coulomb_friction(v_new[m], cons.normal[m], np.maximum(jn, 0.0),
                                                         self.op.mass[m], mu)
                    u_new[m] = self.u[m] + tau * v_new[m]
            xn = self.X + u_new
            npj = _contact.project_out(self.obstacles, xn, v_new, self.cfg.contact_thickness, ~self.prescribed)
            u_new = xn - self.X
            self.stats["projected"] += npj
        self.stats["contacts"] = nc
        self.u, self.v = u_new, v_new
        self.time = t1
        self.step_count += 1
        dtw = _time.perf_counter() - t0
        self.stats["t_step"] += dtw
        stats.update(contacts=nc, wall_s=dtw)
        return stats

    def run(self, end: float, dt: float | None = None) -> None:
        """Advance to time ``end`` (convenience for tests and benchmarks)."""
        dt = self.stable_dt() if dt is None else dt
        while self.time < end - 1e-12:
            self.step(min(dt, end - self.time))

    # ------------------------------------------------------------ output
    def energies(self) -> dict:
        ev = self.op.evaluate(self.x, self.v, want_matrix=False)
        kin = 0.5 * float(np.sum(self.op.mass[:, None] * self.v**2))
        pot = -float(np.sum(self.op.mass[:, None] * self.gravity[None, :] * self.u))
        return dict(kinetic=kin, elastic=float(ev.energy), gravity=pot)

    def face_strain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per face: Green strain Frobenius norm, membrane energy density (J/m^2),
        von Mises membrane stress (Pa, S/t)."""
        x = self.x
        tri = self.mesh.triangles
        F = np.einsum("fia,fib->fab", x[tri], self.op.g)
        E = 0.5 * (np.einsum("fai,faj->fij", F, F) - np.eye(2))
        tr = E[:, 0, 0] + E[:, 1, 1]
        mu, lam = self.op.mu, self.op.lam
        psi = mu * np.einsum("fij,fij->f", E, E) + 0.5 * lam * tr**2
        S = 2 * mu * E + lam * tr[:, None, None] * np.eye(2)
        S = S / self.material.thickness
        vm = np.sqrt(S[:, 0, 0] ** 2 + S[:, 1, 1] ** 2 - S[:, 0, 0] * S[:, 1, 1] + 3 * S[:, 0, 1] ** 2)
        return np.sqrt(np.einsum("fij,fij->f", E, E)), psi, vm

    def frame(self) -> dict:
        strain, psi, vm = self.face_strain()
        return dict(points=self.x.copy(), triangles=self.mesh.triangles.copy(),
                    point_data=dict(velocity=self.v.copy(), displacement=self.u.copy(),
                                    pinned=self.prescribed.astype(np.float64)),
                    cell_data=dict(strain=strain, energy_density=psi, stress=vm))

    def probe_values(self) -> dict[str, float]:
        out = {}
        en = None
        for name, kind, idx, comp in self.probes:
            if kind in ("kinetic_energy", "elastic_energy"):
                en = en or self.energies()
                out[name] = en["kinetic" if kind == "kinetic_energy" else "elastic"]
                continue
            if kind == "max_displacement":
                out[name] = float(np.linalg.norm(self.u, axis=1).max())
                continue
            vec = {"displacement": self.u, "position": self.x, "velocity": self.v}[kind][idx]
            out[name] = float(np.linalg.norm(vec)) if comp is None else float(vec[int(comp)])
        return out

    def summary(self) -> dict:
        s = self.stats
        n = self.mesh.n_vertices
        steps = max(self.step_count, 1)
        return dict(vertices=n, faces=self.mesh.n_faces, hinges=int(len(self.op.hinges)),
                    integrator=self.integrator, linear=self.linear, hessian=self.cfg.hessian,
                    steps=self.step_count, cg_iterations_mean=s["cg_iterations"] / steps,
                    cg_iterations_max=s["cg_max"], time_assembly_s=s["t_assemble"], time_solve_s=s["t_solve"],
                    time_step_s=s["t_step"],
                    vertex_steps_per_s=(n * self.step_count / s["t_step"]) if s["t_step"] > 0 else 0.0,
                    contacts_last_step=s["contacts"], projected_vertices=s["projected"],
                    bending_stiffness=self.material.D, total_mass=float(self.op.mass.sum()))

    def check(self) -> None:
        if not (np.all(np.isfinite(self.u)) and np.all(np.isfinite(self.v))):
            bad = np.nonzero(~(np.isfinite(self.u).all(1) & np.isfinite(self.v).all(1)))[0]
            raise RuntimeError(
                f"shell: non-finite state at t={self.time:.6g} (step {self.step_count}) in {len(bad)} vertices "
                f"(first {bad[:5].tolist()}); reduce time.dt or use integrator='implicit'")

    def movie_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Side view: (horizontal, up) coordinates, colour = |displacement|."""
        up = -self.gravity / np.linalg.norm(self.gravity) if np.linalg.norm(self.gravity) > 0 else np.array([0, 0, 1.0])
        ext = np.ptp(self.X, axis=0)
        ext = ext - np.abs(up) * ext.max() * 2
        h = np.zeros(3)
        h[int(np.argmax(ext))] = 1.0
        h = h - up * (h @ up)
        h /= np.linalg.norm(h)
        x = self.x
        return np.stack([x @ h, x @ up], 1), np.linalg.norm(self.u, axis=1)
