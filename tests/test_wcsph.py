"""WCSPH (solver.method = "wcsph") against references: the kernels' and walls' algebra,
hydrostatic pressure rho g H, Martin & Moyce's dam-break front, and runs without leaks.

The runs are coarse (l0 = 0.02 m still water, l0 = L/25 dam break) to keep `make test`
short; `python -m mpsflow.sph.study` runs the shipped spacings (docs/mps-vs-sph.md).
"""
import math

import numpy as np
import pytest

import mpsflow
from mpsflow.errors import CaseError
from mpsflow.sph import equations as eq
from mpsflow.sph.kernels import CUBIC_SPLINE, KERNELS, WENDLAND_C2, kernel_f, kernel_w, sigma
from mpsflow.validation import front_errors

QUIET = {"output.progress": False, "output.animation": False, "output.vtu": False, "output.plot": False,
         "solver.method": "wcsph"}


def _clean(res, guard=0):
    """Nothing lost or non-finite, no fluid beyond a wall face, and the shared wall guard (walls.py)
    needed at most ``guard`` times: it also acts on a particle that has settled into a pocket of the
    wall lattice, exactly on the face (measured: at most 0.005 l0 beyond it, at impacts)."""
    s = res.sim
    assert int(s.fluid.sum()) == s.n_fluid0
    assert np.isfinite(res.pos).all() and np.isfinite(res.vel).all() and np.isfinite(res.pressure).all()
    assert s.leaked().size == 0  # no fluid particle beyond a wall face
    assert res.summary["wall_reflections"] <= guard


# ----------------------------------------------------------------------------- algebra
@pytest.mark.parametrize("kernel", [WENDLAND_C2, CUBIC_SPLINE])
@pytest.mark.parametrize("dim", [2, 3])
def test_kernel_normalised_and_gradient_is_derivative(kernel, dim):
    h, l0 = 1.0, 0.25  # fine lattice: the lattice sum approximates the integral
    sig = sigma(kernel, dim, h)
    g = np.arange(-9, 10) * l0
    pts = np.stack(np.meshgrid(*([g] * dim), indexing="ij"), -1).reshape(-1, dim)
    r = np.sqrt((pts ** 2).sum(1))
    total = sum(kernel_w(kernel, x, 1 / h, sig) for x in r) * l0 ** dim
    assert abs(total - 1.0) < 1e-3
    for x in (0.1, 0.7, 1.0, 1.5, 1.9):  # F = (1/r) dW/dr against a central difference
        e = 1e-6
        dw = (kernel_w(kernel, x + e, 1 / h, sig) - kernel_w(kernel, x - e, 1 / h, sig)) / (2 * e)
        assert kernel_f(kernel, x, 1 / h, sig) == pytest.approx(dw / x, rel=1e-5)
    assert kernel_w(kernel, 2.0 * h, 1 / h, sig) == 0.0 and kernel_f(kernel, 2.0 * h, 1 / h, sig) == 0.0


def test_default_smoothing_ratio_gives_a_consistent_gradient_on_the_lattice():
    """sum_j V_j (x_j - x_i) (x) grad_i W_ij = -I on the start lattice within 0.5% at the default
    h/l0 (Wendland C2): the discrete pressure gradient then balances rho g without bias."""
    ratio = mpsflow.load_case("hydrostatic_2d").solver.sph.smoothing_ratio
    sig = sigma(WENDLAND_C2, 2, ratio)
    g = np.arange(-4, 5, dtype=float)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    r = np.hypot(x, y)
    keep = r > 0
    m_yy = sum(-kernel_f(WENDLAND_C2, rr, 1 / ratio, sig) * yy * yy for rr, yy in zip(r[keep], y[keep]))
    assert abs(m_yy - 1.0) < 0.005


def test_tait_equation_and_its_inverse():
    rho0, c0, gamma = 1000.0, 20.0, 7.0
    b = c0 * c0 * rho0 / gamma
    for p in (-500.0, 0.0, 1234.5, 40000.0):
        rho = eq.tait_density(p, rho0, b, gamma)
        assert eq.tait_pressure(rho, rho0, b, gamma) == pytest.approx(p, abs=1e-6)
    # small compressions: dp/drho = c0^2
    assert eq.tait_pressure(rho0 * (1 + 1e-6), rho0, b, gamma) == pytest.approx(c0 * c0 * rho0 * 1e-6, rel=1e-4)


def test_adami_wall_pressure_extrapolates_hydrostatics():
    """A wall particle below still water gets p_w = p_f + rho g (depth difference) (Adami et al. 2012, eq 27)."""
    l0, h = 0.01, 0.015
    rho0, c0, gamma = 1000.0, 30.0, 7.0
    b = c0 * c0 * rho0 / gamma
    g = np.array([0.0, -9.81])
    xs = np.arange(-5, 6) * l0
    fluid = np.array([(x, (k + 0.5) * l0) for x in xs for k in range(5)])
    H = 5 * l0
    pos = np.vstack([fluid, [[0.0, -0.5 * l0]]])
    kind = np.array([0] * len(fluid) + [1], np.int8)
    p = np.append(rho0 * 9.81 * (H - fluid[:, 1]), 0.0)
    rho = np.append(rho0 * (1 + p[:-1] / b) ** (1 / gamma), rho0)
    S = np.zeros((len(pos), eq.state_width(2)))
    eq.pack_state(S, pos, np.zeros_like(pos), rho, 1 / rho, p, kind)
    n = len(pos)
    ptr = np.zeros(n + 1, np.int64)
    ptr[-1] = len(fluid)
    idx = np.arange(len(fluid), dtype=np.int64)
    ptr[:-1] = 0  # only the wall particle (the last) has a list: all fluid particles
    sig = sigma(WENDLAND_C2, 2, h)
    vwall = np.zeros_like(pos)
    eq.adami_wall_state(S, kind, ptr, idx, WENDLAND_C2, h, sig, g, rho0, b, gamma, np.zeros(2), p, rho, vwall)
    # exact for a linear profile up to the density variation within the support (~1e-4)
    assert p[-1] == pytest.approx(rho0 * 9.81 * (H + 0.5 * l0), rel=2e-3)
    assert rho[-1] == pytest.approx(rho0 * (1 + p[-1] / b) ** (1 / gamma))


def _dense_rates(pos, vel, rho, p, kind, vghost, h, m, g, rho0, c0, nu, alpha, delta):
    """Continuity + Fourtakas diffusion and the momentum equation summed over all pairs with numpy
    (the formulas of equations.py's docstring, written out independently)."""
    sig = sigma(WENDLAND_C2, 2, h)
    fl = kind == 0
    x = pos[:, None, :] - pos[None, :, :]  # x_ij
    r = np.sqrt((x ** 2).sum(-1))
    F = np.vectorize(lambda rr: kernel_f(WENDLAND_C2, rr, 1 / h, sig))(r)
    F[(r == 0) | (r >= 2 * h)] = 0.0
    vj = np.where(fl[:, None], vel, 0.0)  # walls at rest
    vij = vel[:, None, :] - vj[None, :, :]
    vx = (vij * x).sum(-1)
    V = np.where(fl, m / rho, m / rho0)  # a wall particle's volume is its lattice cell
    drho = rho * (V[None, :] * F * vx).sum(1)
    dji = rho[None, :] - rho[:, None] + rho0 * (x @ g) / c0 ** 2
    drho += 2 * delta * h * c0 * (-(dji * V[None, :] * F) * fl[None, :]).sum(1)
    pi = np.where(fl[None, :], p[:, None], np.maximum(p[:, None], 0.0))  # fluid-wall: never attract
    cg = -(pi + p[None, :]) * V[None, :] / rho[:, None]
    mu = h * vx / (r ** 2 + 0.01 * h * h)
    cg += np.where(vx < 0, m * alpha * c0 * mu / (0.5 * (rho[:, None] + rho[None, :])), 0.0)
    acc = ((cg * F)[..., None] * x).sum(1)
    vvisc = np.where(fl[:, None], vel, vghost)
    cv = m * nu * (1 / rho[:, None] + 1 / np.where(fl, rho, rho0)[None, :]) * F  # walls: 1/rho0 as their volume
    acc += (cv[..., None] * (vel[:, None, :] - vvisc[None, :, :])).sum(1) + g
    return drho[fl], acc[fl]


def _random_wall_and_fluid_state():
    """A jittered 12 x 12 lattice (bottom three rows wall), random velocities, densities within
    1% of rho0, Tait pressures and random wall ghost velocities: the state both rate tests use."""
    rng = np.random.default_rng(3)
    l0 = 0.01
    h = 1.5 * l0
    grid = np.array([(i, j) for i in range(12) for j in range(12)], float) * l0
    pos = grid + rng.uniform(-0.2, 0.2, grid.shape) * l0
    kind = np.where(grid[:, 1] < 3 * l0, 1, 0).astype(np.int8)  # bottom three rows: wall
    n = len(pos)
    fl = kind == 0
    rho0, c0 = 1000.0, 20.0
    b = c0 * c0 * rho0 / 7
    vel = np.where(fl[:, None], rng.normal(0, 0.3, (n, 2)), 0.0)
    rho = rho0 * (1 + rng.uniform(-0.01, 0.01, n))
    p = b * ((rho / rho0) ** 7 - 1)
    vghost = np.where(fl[:, None], 0.0, rng.normal(0, 0.2, (n, 2)))
    g = np.array([0.0, -9.81])
    m, nu, alpha, delta = rho0 * l0 ** 2, 1e-3, 0.1, 0.1
    return l0, h, pos, kind, n, fl, rho0, c0, b, vel, rho, p, vghost, g, m, nu, alpha, delta


def test_rates_match_a_dense_evaluation_of_the_same_equations():
    """The neighbour-list passes equal an all-pairs sum of the same formulas."""
    from mpsflow.neighbors import NeighborList

    (l0, h, pos, kind, n, fl, rho0, c0, b, vel, rho, p, vghost, g, m, nu, alpha,
     delta) = _random_wall_and_fluid_state()
    nl = NeighborList(pos.min(0) - l0, pos.max(0) + l0, 2 * h, 0.3 * l0)
    nl.build(pos, active=np.ones(n, np.bool_))
    S = np.zeros((n, eq.state_width(2)))
    eq.pack_state(S, pos, vel, rho, 1 / rho, p, kind)
    S[~fl, 2:4] = vghost[~fl]
    S[~fl, 4], S[~fl, 5], S[~fl, 6] = rho[~fl], 1 / rho0, p[~fl]  # walls: volume m / rho0
    drho, acc = np.zeros(n), np.zeros((n, 2))
    sig = sigma(WENDLAND_C2, 2, h)
    per = np.zeros(2)
    eq.continuity_rate(S, kind, nl.ptr, nl.idx, WENDLAND_C2, h, sig, m, g, rho0, c0, delta, True, per, drho)
    eq.momentum_rate(S, kind, nl.ptr, nl.idx, WENDLAND_C2, h, sig, m, g, c0, nu, alpha, True, per, acc)
    d_ref, a_ref = _dense_rates(pos, vel, rho, p, kind, vghost, h, m, g, rho0, c0, nu, alpha, delta)
    np.testing.assert_allclose(drho[fl], d_ref, rtol=1e-9, atol=1e-9 * np.abs(d_ref).max())
    np.testing.assert_allclose(acc[fl], a_ref, rtol=1e-9, atol=1e-9 * np.abs(a_ref).max())


def test_fused_passes_match_a_dense_evaluation_of_the_same_equations():
    """The simulation's passes (equations.fluid_forces: momentum and the continuity factors in one
    pass; equations.start_step: the continuity from those factors) over fixed-row lists
    (neighbors.FixedNeighborList, walls listing fluid only) equal the all-pairs sums."""
    from mpsflow.neighbors import FixedNeighborList

    (l0, h, pos, kind, n, fl, rho0, c0, b, vel, rho, p, vghost, g, m, nu, alpha,
     delta) = _random_wall_and_fluid_state()
    nl = FixedNeighborList(pos.min(0) - l0, pos.max(0) + l0, 2 * h, 0.3 * l0, capacity=4)  # grows
    nl.build(pos, full=fl)
    assert nl.nbr.shape[1] >= nl.cnt.max() and all(fl[nl.nbr[i, :nl.cnt[i]]].all() for i in np.flatnonzero(~fl))
    S = np.zeros((n, eq.state_width(2)))
    eq.pack_state(S, pos, vel, rho, 1 / rho, p, kind)
    S[~fl, 2:4] = vghost[~fl]
    S[~fl, 4], S[~fl, 5], S[~fl, 6] = rho[~fl], 1 / rho0, p[~fl]
    fidx = np.flatnonzero(fl)
    nf, cap = len(fidx), nl.nbr.shape[1]
    cj, cw, cc = np.zeros((nf, cap), np.int32), np.zeros((nf, cap, 2)), np.zeros(nf, np.int32)
    gw, dd, a2, v2 = np.zeros((nf, 2)), np.zeros(nf), np.zeros(nf), np.zeros(nf)
    acc = np.zeros((n, 2))
    v = vel.copy()
    sig = sigma(WENDLAND_C2, 2, h)
    per = np.zeros(2)
    one_run = np.array([0, nf], np.int64)
    eq.fluid_forces(S, fidx, nl.nbr, nl.cnt, WENDLAND_C2, h, sig, m, g, rho0, c0, nu, alpha, True, delta, True, per,
                    True, 0.0, acc, v, cj, cw, cc, gw, dd, a2, v2, one_run)
    d_ref, a_ref = _dense_rates(pos, vel, rho, p, kind, vghost, h, m, g, rho0, c0, nu, alpha, delta)
    np.testing.assert_allclose(acc[fl], a_ref, rtol=1e-9, atol=1e-9 * np.abs(a_ref).max())
    np.testing.assert_allclose(a2, (a_ref ** 2).sum(1), rtol=1e-9)
    # start_step with dt = 0 and no kick: drho is the continuity rate at (x, v); nothing moves
    drho = np.zeros(n)
    x, r, inv, pp = pos.copy(), rho.copy(), 1 / rho, p.copy()
    inf = np.full(2, np.inf)
    count = eq.start_step(S, fidx, cj, cw, cc, gw, dd, x, vel.copy(), acc, r, drho, inv, pp, 0.0, 0.0, rho0, b,
                          7.0, fl, -inf, inf, np.ones(2, np.bool_), np.zeros((0, 2)), np.zeros((0, 2)), 0.5, one_run)
    np.testing.assert_allclose(drho[fl], d_ref, rtol=1e-9, atol=1e-9 * np.abs(d_ref).max())
    assert count == 0 and np.array_equal(x, pos) and np.array_equal(r, rho)


def test_passes_do_not_depend_on_the_split_into_runs_nor_on_the_wall_row_shortcut():
    """fluid_forces and start_step give the same bits whatever the rows' split into per-thread runs
    (equations.balanced_chunks), and the wall pass over the rows that list fluid (the others keep
    their constants) equals the pass over all solid rows."""
    from mpsflow.runner import make_simulation

    case = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": 0.146 / 20, "time.end": 0.1})
    sim = make_simulation(case)
    for _ in range(40):
        sim.step(sim.stable_dt())
    S, p, rho, vw = sim.S.copy(), sim.pressure.copy(), sim.rho.copy(), sim.vwall.copy()
    sim._wall_state(full=True)
    for a, b in ((S, sim.S), (p, sim.pressure), (rho, sim.rho), (vw, sim.vwall)):
        assert np.array_equal(a, b)
    assert 0 < len(sim._work.wall_rows) < len(sim.sidx)
    s, nl, w = sim.sph, sim.nlist, sim._work_arrays()
    outs = []
    for nchunk in (None, 1, 2, 3, 7):  # None: every row a run of its own
        bounds = np.arange(len(sim.fidx) + 1) if nchunk is None else eq.balanced_chunks(sim.fidx, nl.cnt, nchunk)
        assert bounds[0] == 0 and bounds[-1] == len(sim.fidx) and np.all(np.diff(bounds) >= 0)
        acc, vel = np.zeros_like(sim.acc), sim.vel.copy()
        cj, cw, cc = np.zeros_like(w.cj), np.zeros_like(w.cw), np.zeros_like(w.cc)
        gw, dd, a2, v2 = np.zeros_like(w.gw), np.zeros_like(w.dd), np.zeros_like(w.a2), np.zeros_like(w.v2)
        eq.fluid_forces(sim.S, sim.fidx, nl.nbr, nl.cnt, sim.kernel, sim.h, sim.sig, sim.mass, sim.gravity, sim.rho0,
                        sim.c0, sim.nu, s.artificial_viscosity, True, s.delta, True, sim.period, True, 1e-4, acc, vel,
                        cj, cw, cc, gw, dd, a2, v2, bounds)
        S2, pos, r, pp = sim.S.copy(), sim.pos.copy(), sim.rho.copy(), sim.pressure.copy()
        drho, inv = np.zeros(sim.n), sim.inv_rho.copy()
        g = sim.walls
        count = eq.start_step(S2, sim.fidx, cj, cw, cc, gw, dd, pos, vel, acc, r, drho, inv, pp, 1e-4, 2e-4,
                              sim.rho0, sim.B, sim.gamma, sim.fluid, g.lo, g.hi, g.closed_hi, g.obs_lo, g.obs_hi,
                              g.restitution, bounds)
        rows = [np.concatenate([cw[k, :cc[k]].ravel() for k in range(len(cc))])]
        outs.append([acc, vel, cc, gw, dd, a2, v2, S2, pos, r, drho, pp, np.array([count])] + rows)
    for o in outs[1:]:
        for a, b in zip(outs[0], o):
            assert np.array_equal(a, b)


def test_fixed_neighbor_rows_equal_the_shared_list():
    """FixedNeighborList finds the same neighbours as NeighborList (2D, 3D, periodic axes), with
    rows of the non-``full`` particles filtered to the ``full`` ones."""
    from mpsflow.neighbors import FixedNeighborList, NeighborList

    rng = np.random.default_rng(0)
    for dim, per in [(2, None), (3, None), (2, [1.0, 0.0]), (2, [0.0, 1.0]), (3, [1.0, 0.0, 1.0])]:
        n = 1500
        pos = rng.uniform(0, 1, (n, dim))
        pos[:10] += 0.3  # some outside the box: clamped into the edge cells
        full = rng.uniform(size=n) < 0.6
        a = NeighborList(np.zeros(dim), np.ones(dim), 0.08, 0.01, per)
        a.build(pos, np.ones(n, np.bool_))
        b = FixedNeighborList(np.zeros(dim), np.ones(dim), 0.08, 0.01, per, capacity=4)
        b.build(pos, full)
        for i in range(n):
            want = {j for j in a.idx[a.ptr[i]:a.ptr[i + 1]].tolist() if full[i] or full[j]}
            got = b.nbr[i, :b.cnt[i]].tolist()
            assert set(got) == want and len(got) == len(want), (dim, per, i)


def test_case_keys_and_errors():
    c = mpsflow.load_case("dam_break_2d", {"solver.method": "wcsph", "solver.sph.kernel": "cubic_spline"})
    assert c.solver.sph.kernel in KERNELS and c.solver.sph.mach == 0.1
    with pytest.raises(CaseError, match="solver.sph.mach"):
        mpsflow.load_case("dam_break_2d", {"solver.sph.mach": 0.3})
    with pytest.raises(CaseError, match="solver.sph.sound_speed"):
        mpsflow.load_case("dam_break_2d", {"solver.sph.sound_speed": -1.0})
    too_wide = mpsflow.load_case("hydrostatic_2d", {**QUIET, "solver.sph.smoothing_ratio": 2.2,
                                                    "particles.spacing": 0.05, "time.end": 0.01})
    with pytest.raises(CaseError, match="smoothing_ratio"):
        mpsflow.run(too_wide)


# ----------------------------------------------------------------------------- physics
@pytest.fixture(scope="module")
def hydrostatic():
    case = mpsflow.load_case("hydrostatic_2d", {**QUIET, "particles.spacing": 0.02, "time.end": 1.0})
    return case, mpsflow.run(case)


def test_hydrostatic_bottom_pressure_is_rho_g_h(hydrostatic):
    case, res = hydrostatic
    rho, g, H = case.fluid.density, 9.81, 0.5
    t = res.probes["time"]
    settled = t >= 0.3
    p = res.probes["bottom"][settled] / (rho * g * H)
    mid = res.probes["mid_depth"][settled] / (rho * g * (H - 0.25))
    s = res.summary
    print(f"\nhydrostatic_2d WCSPH l0 = 0.02: bottom p mean {p.mean():.4f} rho g H, std {100 * p.std():.2f}%; "
          f"mid-depth {mid.mean():.4f}; c0 {s['sound_speed']:.1f} m/s, dt bound by {s['dt_bound_by']}, "
          f"{s['particle_steps_per_s']:.3g} particle-steps/s")
    assert abs(p.mean() - 1.0) <= 0.01  # the target is 2%; measured 1.004 (2026-12-12)
    assert p.std() <= 0.01
    assert abs(mid.mean() - 1.0) <= 0.01
    # the water stays still: spurious speeds far below sqrt(g H)
    speed = np.sqrt((res.vel[res.kind == 0] ** 2).sum(1)).max()
    assert speed < 0.01 * math.sqrt(g * H)
    _clean(res)


def test_summary_reports_sound_speed_and_time_step_limit(hydrostatic):
    case, res = hydrostatic
    s = res.summary
    assert s["method"] == "wcsph"
    assert s["sound_speed"] == pytest.approx(10 * math.sqrt(2 * 9.81 * 0.5))  # 10 x sqrt(2 g H)
    assert s["dt_bound_by"] == "acoustic"
    h = case.solver.sph.smoothing_ratio * case.particles.spacing
    assert s["dt_max"] == pytest.approx(0.25 * h / s["sound_speed"])
    assert 0.998 < s["density_ratio_min"] <= s["density_ratio_max"] < 1.01


@pytest.fixture(scope="module")
def dam_break():
    L = 0.146
    case = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": L / 25, "time.end": 0.27})
    return case, mpsflow.run(case)


def test_dam_break_front_against_martin_moyce(dam_break):
    case, res = dam_break
    base, best, shift = front_errors(res.probes["time"], res.probes["front"], 0.146)
    s = res.summary
    print(f"\ndam_break_2d WCSPH l0 = L/25: RMS {100 * base:.2f}% unshifted, {100 * best:.2f}% with shift "
          f"{shift:+.3f}; max Mach {s['max_mach']:.3f}; {s['particle_steps_per_s']:.3g} particle-steps/s")
    assert best <= 0.05
    assert 0.0 <= shift <= 0.5  # like MPS, ahead of the experiment (whose gate opens in finite time)
    _clean(res, guard=3)


def test_dam_break_density_stays_weakly_compressible(dam_break):
    _, res = dam_break
    s = res.summary
    assert 0.95 < s["density_ratio_min"] and s["density_ratio_max"] < 1.05
    assert s["max_mach"] < 0.25


@pytest.mark.parametrize("overrides", [
    {"solver.sph.kernel": "cubic_spline", "solver.sph.smoothing_ratio": 1.3},
    {"solver.sph.density_diffusion": "molteni", "solver.sph.wall": "free_slip", "solver.sph.artificial_viscosity": 0.0},
])
def test_dam_break_options_run_clean(overrides):
    case = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": 0.146 / 20, "time.end": 0.1, **overrides})
    res = mpsflow.run(case)
    _clean(res, guard=3)
    assert res.probes["front"][-1] > 0.146 + 0.02  # the column has started to collapse


def test_dam_break_3d_runs_clean():
    case = mpsflow.load_case("dam_break_3d", {**QUIET, "particles.spacing": 0.03, "time.end": 0.08})
    res = mpsflow.run(case)
    _clean(res, guard=3)
    assert res.probes["front"][-1] > 0.2 + 0.03
    assert res.summary["dim"] == 3 and res.summary["steps"] > 10


def test_checkpoint_restore_continues_bit_identically(tmp_path):
    """The generic checkpoint (io/checkpoint.py) carries the whole WCSPH state: density, packed
    state, the rates that start the next step."""
    ck = pytest.importorskip("mpsflow.io.checkpoint")
    from mpsflow.runner import make_simulation

    case = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": 0.146 / 20, "time.end": 0.1})
    a = make_simulation(case)
    for _ in range(9):
        a.step(a.stable_dt())
    path = ck.write_checkpoint(tmp_path / "c.h5", a, {"frame_no": 1}, "")
    b = make_simulation(case)
    ck.restore_simulation(b, ck.read_checkpoint(path))
    for _ in range(25):
        dt = a.stable_dt()
        assert b.stable_dt() == dt
        a.step(dt)
        b.step(dt)
    for name in ("pos", "vel", "rho", "pressure", "acc"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
