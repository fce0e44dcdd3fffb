"""Pressure Poisson solve (seed eq 41): every preconditioner on real PPE matrices."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import mpsflow
from mpsflow.jit import unsigned
from mpsflow.mps import ppe
from mpsflow.mps import solver as mps_solver
from mpsflow.runner import make_simulation
from mpsflow.studies.pressure import MIXED

# the solvers are tested on the hard systems: eq 41 of the incompressible (absorbing 0.45e-9 1/Pa)
# scheme, whose matrix is a pure Poisson operator. The default's equation of state adds alpha rho0
# to the diagonal (a matrix ~5x better conditioned: mic 6-7 iterations a step on dam_break_2d), and
# its real-pressure and rest-start solves go through solve_spd too
HARD = [*MIXED, "solver.real_pressure=false"]

COMPILED = ("jacobi", "ssor", "dic", "mic", "ic0")
ALL = COMPILED + ("amg", "multigrid")


def _capture(case, steps, overrides=(), with_positions=False):
    """(A, diag_pos, b, x0) of the pressure solves of the first ``steps`` steps of a case
    (and the unknowns' positions and l0 ``with_positions``)."""
    c = mpsflow.load_case(case, ["output.animation=false", *HARD, *overrides])
    got = []
    real = mps_solver.solve_spd

    def spy(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi", pos=None, spacing=None, rows=None, **kw):
        if rows is not None:  # x0 and pos given for every particle: the unknowns' own
            x0, pos = x0[rows], (None if pos is None else pos[rows])
        sys_ = (A.copy(), diag_pos.copy(), np.array(b), np.array(x0))
        got.append(sys_ + (np.array(pos), spacing) if with_positions else sys_)
        return real(A, diag_pos, b, x0, rtol, maxiter, "mic")  # fast; the trajectory agrees to rtol

    mps_solver.solve_spd = spy
    try:
        s = make_simulation(c)
        for _ in range(steps):
            s.step(5e-4)
    finally:
        mps_solver.solve_spd = real
    return got


@pytest.fixture(scope="module")
def systems():
    out = {}
    for name, steps in (("hydrostatic_2d", 2), ("dam_break_2d", 2)):
        A, dp, b, x0 = _capture(name, steps)[-1]  # warm start: the previous step's pressure
        out[name] = (A, dp, b, x0, spla.spsolve(A.tocsc(), b))
    return out


@pytest.mark.parametrize("pc", ALL)
@pytest.mark.parametrize("name", ["hydrostatic_2d", "dam_break_2d"])
@pytest.mark.parametrize("warm", [False, True])
def test_reaches_tolerance_and_matches_direct_solve(systems, name, pc, warm):
    A, dp, b, x0, xd = systems[name]
    guess = x0 if warm else np.zeros_like(b)
    x, it, res = ppe.solve_spd(A, dp, b, guess, 1e-8, 5000, pc)
    true = np.linalg.norm(b - A @ x) / np.linalg.norm(b)
    assert 0 < it < 5000
    assert true <= 1e-8 * (1 + 1e-6)
    assert res == pytest.approx(true, rel=1e-3, abs=1e-12)
    assert np.linalg.norm(x - xd) / np.linalg.norm(xd) < 1e-6


def test_triangular_preconditioners_beat_jacobi(systems):
    A, dp, b, x0, _ = systems["dam_break_2d"]
    its = {pc: ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc)[1] for pc in COMPILED}
    assert its["mic"] * 3 < its["jacobi"], its
    assert its["ssor"] * 2 < its["jacobi"], its
    assert its["ic0"] * 2 < its["jacobi"], its


@pytest.mark.parametrize("pc", COMPILED + ("multigrid",))
def test_identical_run_to_run(systems, pc):
    A, dp, b, x0, _ = systems["dam_break_2d"]
    x1, it1, r1 = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc)
    x2, it2, r2 = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc)
    assert it1 == it2 and r1 == r2
    assert np.array_equal(x1, x2)


@pytest.mark.parametrize("pc", COMPILED)
def test_unordered_rows_and_no_reordering(systems, pc, monkeypatch):
    """Row entries in any order; the particle (unpermuted) order also converges."""
    A, dp, b, x0, xd = systems["hydrostatic_2d"]
    monkeypatch.setattr(ppe, "REORDER", False)
    x, it, res = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc)
    assert np.linalg.norm(b - A @ x) / np.linalg.norm(b) <= 1e-8 * (1 + 1e-6)
    assert np.linalg.norm(x - xd) / np.linalg.norm(xd) < 1e-6


def test_input_not_modified_and_zero_rhs(systems):
    A, dp, b, x0, _ = systems["hydrostatic_2d"]
    data, ind, b0, g0 = A.data.copy(), A.indices.copy(), b.copy(), x0.copy()
    for pc in ALL:
        ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc)
        x, it, res = ppe.solve_spd(A, dp, np.zeros_like(b), x0, 1e-8, 5000, pc)
        assert it == 0 and res == 0.0 and not x.any()
    assert np.array_equal(A.data, data) and np.array_equal(A.indices, ind)
    assert np.array_equal(b, b0) and np.array_equal(x0, g0)


def test_unknown_preconditioner(systems):
    A, dp, b, x0, _ = systems["hydrostatic_2d"]
    with pytest.raises(ValueError, match="unknown preconditioner"):
        ppe.solve_spd(A, dp, b, x0, 1e-8, 10, "ilu")


def _lattice(nx, ny, l0, x0=0.0):
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    return g * l0 + [x0, 0.0]


@pytest.mark.parametrize("seed", range(4))
def test_reach_from_anchors_is_the_union_of_the_anchored_components(seed):
    """The rows reached from the anchored ones are exactly the connected components that hold an
    anchor (scipy's connected_components as the reference), for chains that the sweeps cross in
    either direction, isolated rows, several components and no anchor at all."""
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    m = 400
    # components: a few random chains and clusters, numbered in a shuffled order
    perm = rng.permutation(m)
    cut = np.sort(rng.choice(np.arange(1, m), 12, replace=False))
    rows, cols = [], []
    for part in np.split(perm, cut):
        for a, b in zip(part[:-1], part[1:]):  # a path through the part
            rows += [a, b]
            cols += [b, a]
        for _ in range(len(part) // 3):  # and a few chords
            a, b = rng.choice(part, 2)
            rows += [a, b]
            cols += [b, a]
    rows += list(range(m))  # the diagonal
    cols += list(range(m))
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, m))
    A.sum_duplicates()
    _, label = connected_components(A, directed=False)
    for frac in (0.0, 0.003, 0.05, 0.5):
        anchored = rng.random(m) < frac
        want = np.isin(label, label[anchored])
        # as anchor_floating_clusters calls it (unsigned views: one compiled specialisation)
        got = ppe._reach_from_anchors(unsigned(A.indptr.astype(np.int32)), unsigned(A.indices.astype(np.int32)), anchored)
        assert (got == want).all(), frac


def test_floating_cluster_is_anchored_and_solvable():
    """A second block of particles with no free-surface particle: singular until anchored."""
    l0, re = 0.01, 3.1 * 0.01
    main = _lattice(12, 10, l0)
    drop = _lattice(5, 4, l0, x0=0.5)  # far from everything: no Dirichlet neighbour
    pos = np.vstack([main, drop])
    n = len(pos)
    surface = np.zeros(n, bool)
    surface[:120][main[:, 1] == main[:, 1].max()] = True  # top row of the main block
    unknown = np.full(n, -1, np.int64)
    m = int((~surface).sum())
    unknown[~surface] = np.arange(m)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    nb = (d2 < re * re) & ~np.eye(n, dtype=bool)
    # the neighbour list's types (NeighborList.full: uint64 pointers, uint32 indices)
    ptr = unsigned(np.concatenate([[0], np.cumsum(nb.sum(1))]).astype(np.int64))
    idx = unsigned(np.nonzero(nb)[1].astype(np.int32))
    coef = 1e-3
    A, dp, anchored = ppe.assemble_ppe(pos, ptr, ptr[1:], idx, re, unknown, surface, np.zeros(2), coef, 0.0, m)
    assert abs(A - A.T).max() == 0.0
    key = np.arange(m, dtype=float)
    assert ppe.anchor_floating_clusters(A, dp, anchored, key, coef * (re / l0 - 1.0)) == 1
    rng = np.random.default_rng(0)
    b = rng.standard_normal(m)
    xd = spla.spsolve(A.tocsc(), b)
    for pc in ALL:
        x, it, res = ppe.solve_spd(A, dp, b, np.zeros(m), 1e-10, 5000, pc)
        assert np.linalg.norm(b - A @ x) / np.linalg.norm(b) <= 1e-10 * (1 + 1e-6), pc
        assert np.linalg.norm(x - xd) / np.linalg.norm(xd) < 1e-6, pc


def test_solver_accepts_new_names():
    """The simulation passes ``solver.preconditioner`` straight to solve_spd."""
    for pc in ppe.PRECONDITIONERS:
        A = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
        x, it, res = ppe.solve_spd(A, np.array([0, 3]), np.array([1.0, 0.0]), np.zeros(2), 1e-12, 10, pc)
        assert np.allclose(x, [2 / 3, 1 / 3])


# ---------------------------------------------------------------- multigrid (issue 6)

from mpsflow.mps import multigrid as mg  # noqa: E402


@pytest.fixture(scope="module")
def dam_break_sizes():
    """dam_break_2d's eq 41 system at step 2, as shipped (~5.5 k unknowns) and at l0 / 2 (~21 k)."""
    out = {}
    l0 = mpsflow.load_case("dam_break_2d", ["output.animation=false"]).particles.spacing
    for f in (1.0, 0.5):
        c = mpsflow.load_case("dam_break_2d", ["output.animation=false", *HARD, f"particles.spacing={l0 * f}"])
        got = []
        real = mps_solver.solve_spd

        def spy(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi", pos=None, spacing=None, rows=None,
                **kw):
            if rows is not None:
                x0, pos = x0[rows], pos[rows]
            got.append((A.copy(), diag_pos.copy(), np.array(b), np.array(x0), np.array(pos), spacing))
            return real(A, diag_pos, b, x0, rtol, maxiter, "mic")

        mps_solver.solve_spd = spy
        try:
            s = make_simulation(c)
            for _ in range(2):
                s.step(s.stable_dt())
        finally:
            mps_solver.solve_spd = real
        out[f] = got[-1]
    return out


@pytest.mark.parametrize("warm", [False, True])
def test_multigrid_with_positions_matches_mic_and_direct(dam_break_sizes, warm):
    """Cell aggregation (positions given): eq 41 solved to 1e-8, the same solution as mic and
    the direct solve, in far fewer iterations."""
    A, dp, b, x0, pos, l0 = dam_break_sizes[1.0]
    guess = x0 if warm else np.zeros_like(b)
    xd = spla.spsolve(A.tocsc(), b)
    x, it, res = ppe.solve_spd(A, dp, b, guess, 1e-8, 5000, "multigrid", pos=pos, spacing=l0)
    xm, it_mic, _ = ppe.solve_spd(A, dp, b, guess, 1e-8, 5000, "mic")
    true = np.linalg.norm(b - A @ x) / np.linalg.norm(b)
    assert true <= 1e-8 * (1 + 1e-6) and res == pytest.approx(true, rel=1e-6)
    assert np.linalg.norm(x - xd) / np.linalg.norm(xd) < 1e-6
    assert np.linalg.norm(x - xm) / np.linalg.norm(xd) < 1e-6
    assert 0 < it <= 20 and 2 * it < it_mic, (it, it_mic)


def test_multigrid_iterations_do_not_grow(dam_break_sizes):
    """N x 4 (l0 / 2): multigrid iterations grow by at most 30%; mic's by more than 50%."""
    its, its_mic = [], []
    for f in (1.0, 0.5):
        A, dp, b, x0, pos, l0 = dam_break_sizes[f]
        x, it, res = ppe.solve_spd(A, dp, b, np.zeros_like(b), 1e-8, 5000, "multigrid", pos=pos, spacing=l0)
        assert res <= 1e-8
        its.append(it)
        its_mic.append(ppe.solve_spd(A, dp, b, np.zeros_like(b), 1e-8, 5000, "mic")[1])
    assert dam_break_sizes[0.5][0].shape[0] > 3.5 * dam_break_sizes[1.0][0].shape[0]
    assert its[1] <= 1.3 * its[0], its
    assert its_mic[1] > 1.5 * its_mic[0], its_mic


def _small_system():
    """eq 41 on a 30 x 20 lattice block with its top row free surface (~570 unknowns)."""
    l0, re = 0.01, 3.1 * 0.01
    pos = _lattice(30, 20, l0) + np.random.default_rng(1).uniform(-0.1, 0.1, (600, 2)) * l0
    surface = np.isclose(_lattice(30, 20, l0)[:, 1], 19 * l0)
    n = len(pos)
    unknown = np.full(n, -1, np.int64)
    m = int((~surface).sum())
    unknown[~surface] = np.arange(m)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    nbr = (d2 < re * re) & ~np.eye(n, dtype=bool)
    ptr = unsigned(np.concatenate([[0], np.cumsum(nbr.sum(1))]).astype(np.int64))  # NeighborList.full's types
    idx = unsigned(np.nonzero(nbr)[1].astype(np.int32))
    A, dp, _ = ppe.assemble_ppe(pos, ptr, ptr[1:], idx, re, unknown, surface, np.zeros(2), 1e-3, 1e-6, m)
    return A, dp, pos[~surface], l0


@pytest.mark.parametrize("with_positions,blocked", [(True, False), (False, False), (True, True)])
def test_multigrid_hierarchy_is_galerkin_and_preconditioner_spd(with_positions, blocked):
    """blocked: every level sweeps in multigrid.SWEEP_BLOCKS blocks side by side (block Gauss-Seidel,
    the backward sweep the forward one's adjoint): the cycle stays symmetric positive definite."""
    A, dp, pos, l0 = _small_system()
    kw = {"coarse_size": 40, "block_sweeps_from": 0 if blocked else mg.BLOCK_SWEEPS_FROM}
    H = mg.Hierarchy(A, pos, l0, **kw) if with_positions else mg.Hierarchy(A, **kw)
    assert H.levels >= 3
    for l in range(H.levels - 1):  # A_{l+1} = P^T A_l P, exactly the sums
        P = H.prolongation(l)
        assert abs(H.matrix(l + 1) - (P.T @ H.matrix(l) @ P)).max() <= 1e-12 * abs(H.matrix(l)).max()
    assert abs(H.matrix(0) - A).max() == 0.0
    m = A.shape[0]
    Minv = np.column_stack([H.apply(e) for e in np.eye(m)])
    assert abs(Minv - Minv.T).max() <= 1e-10 * abs(Minv).max()
    ev = np.linalg.eigvalsh(0.5 * (Minv + Minv.T))
    assert ev.min() > 0
    # the preconditioned spectrum is well clustered: M^-1 A's condition number is small
    ev_pa = np.sort(np.linalg.eigvals(Minv @ A.toarray()).real)
    assert ev_pa[0] > 0 and ev_pa[-1] / ev_pa[0] < 10


def test_multigrid_takes_the_assembled_rows_from_their_diagonal_positions():
    """solve_spd(partitioned=True): the hierarchy takes eq 41's assembled rows ([j < i, i, j > i])
    from diag_pos without checking them, and is the same as the one that checks them."""
    A, dp, pos, l0 = _small_system()
    checked, given = mg.Hierarchy(A, pos, l0, coarse_size=40), mg.Hierarchy(A, pos, l0, coarse_size=40, diagonal=dp)
    assert given.idx0 is A.indices  # no copy of the finest level
    for name in ("ptr", "mid", "dinv", "idx", "val", "agg"):
        assert np.array_equal(getattr(checked, name), getattr(given, name)), name
    b = np.random.default_rng(2).standard_normal(A.shape[0])
    x, it, res = ppe.solve_spd(A, dp, b, np.zeros_like(b), 1e-8, 5000, "multigrid", pos=pos, spacing=l0,
                               partitioned=True)
    assert res <= 1e-8 and np.linalg.norm(b - A @ x) <= 1.01e-8 * np.linalg.norm(b)


def test_block_sweeps_solve_eq41_in_as_few_iterations_and_the_same_bits_on_one_and_two_threads(dam_break_sizes):
    """Every level's sweeps in blocks side by side (block_sweeps_from = 0, the path of systems from
    multigrid.BLOCK_SWEEPS_FROM unknowns on): eq 41 solved to 1e-8, the direct solution, at most one
    iteration more than the serial sweeps, and the same bits on one and two numba threads (the
    block count is fixed; the other blocks' unknowns are read from a copy, not while they change)."""
    import numba

    A, dp, b, x0, pos, l0 = dam_break_sizes[0.5]
    xd = spla.spsolve(A.tocsc(), b)
    serial = mg.Hierarchy(A, pos, l0)
    xs = np.zeros_like(b)
    it_serial, _ = serial.pcg(A, b, xs, 1e-8, 5000)
    out = []
    for threads in (1, 2) if numba.config.NUMBA_NUM_THREADS >= 2 else (1,):
        numba.set_num_threads(threads)
        H = mg.Hierarchy(A, pos, l0, block_sweeps_from=0)
        x = np.zeros_like(b)
        it, res = H.pcg(A, b, x, 1e-8, 5000)
        out.append((x, it, res))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    x, it, res = out[0]
    assert np.linalg.norm(b - A @ x) / np.linalg.norm(b) <= 1e-8 * (1 + 1e-6)
    assert np.linalg.norm(x - xd) / np.linalg.norm(xd) < 1e-6
    assert it <= it_serial + 1, (it, it_serial)
    assert not np.array_equal(x, xs)  # the blocked path did run
    for x2, it2, res2 in out[1:]:
        assert np.array_equal(x, x2) and (it, res) == (it2, res2)


def test_simulation_runs_with_multigrid():
    """solver.preconditioner = "multigrid" through the step (positions passed by solve_poisson):
    the same pressures as mic to the solver tolerance's order."""
    out = {}
    for pc in ("mic", "multigrid"):
        c = mpsflow.load_case("dam_break_2d", ["output.animation=false", *HARD, f'solver.preconditioner="{pc}"'])
        s = make_simulation(c)
        for _ in range(3):
            s.step(5e-4)
        out[pc] = (s.pressure.copy(), s.stats["ppe_iterations"])
    p_mic, p_mg = out["mic"][0], out["multigrid"][0]
    assert np.abs(p_mg - p_mic).max() <= 1e-6 * np.abs(p_mic).max()
    assert max(out["multigrid"][1]) < min(out["mic"][1])


def test_auto_picks_by_size(dam_break_sizes, monkeypatch):
    A, dp, b, x0, pos, l0 = dam_break_sizes[1.0]
    it_mic = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "mic", pos=pos, spacing=l0)[1]
    it_mg = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "multigrid", pos=pos, spacing=l0)[1]
    assert ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "auto", pos=pos, spacing=l0)[1] == it_mic
    monkeypatch.setattr(ppe, "AUTO_MULTIGRID_FROM", {2: 1000, 3: 1000})
    assert ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "auto", pos=pos, spacing=l0)[1] == it_mg


@pytest.mark.parametrize("pc", ["jacobi", "mic", "multigrid"])
def test_rows_take_the_unknowns_start_and_positions_from_every_particles(dam_break_sizes, pc):
    """``rows``: the start and the positions given for every particle (the unknowns among others)
    solve exactly as the unknowns' own arrays do."""
    A, dp, b, x0, pos, l0 = dam_break_sizes[1.0]
    m = len(b)
    rng = np.random.default_rng(3)
    rows = np.zeros(m + 700, bool)
    rows[np.sort(rng.choice(m + 700, m, replace=False))] = True
    x0_all = rng.random(m + 700)
    pos_all = rng.random((m + 700, pos.shape[1]))
    x0_all[rows], pos_all[rows] = x0, pos
    want = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, pc, pos=pos, spacing=l0, partitioned=True)
    got = ppe.solve_spd(A, dp, b, x0_all, 1e-8, 5000, pc, pos=pos_all, spacing=l0, partitioned=True, rows=rows)
    assert np.array_equal(got[0], want[0]) and got[1:] == want[1:]
    assert np.array_equal(x0_all[rows], x0)  # the start is not written


@pytest.mark.parametrize("f", [1.0, 0.5])
def test_domain_split_separates_and_the_split_sweeps_solve(dam_break_sizes, f, monkeypatch):
    """The two domains of domain_split share no entry of A; the split MIC (two threads' sweeps)
    reaches the tolerance and the direct solution, and gives the same bits on every thread
    count from two on."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs two numba threads")
    A, dp, b, x0, pos, l0 = dam_break_sizes[f]
    perm, bounds = ppe.domain_split(A, pos, l0)
    m = A.shape[0]
    assert sorted(perm.tolist()) == list(range(m))
    label = np.empty(m, int)
    for k in range(3):
        label[perm[bounds[k]:bounds[k + 1]]] = k
    C = A.tocoo()
    assert not np.any((label[C.row] == 0) & (label[C.col] == 1))
    assert bounds[2] - bounds[1] > 0.4 * m and bounds[1] > 0.4 * m  # balanced, small separator
    exact = spla.spsolve(A.tocsc(), b)
    runs = []
    for threads in (2, 1, 2):
        numba.set_num_threads(threads)
        monkeypatch.setattr(ppe, "SPLIT_FROM", 2_000 if threads == 2 else 10**9)
        x, it, res = ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "mic", pos=pos, spacing=l0)
        assert res <= 1e-8
        assert np.abs(x - exact).max() <= 1e-6 * np.abs(exact).max()
        runs.append((x, it))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    assert np.array_equal(runs[0][0], runs[2][0])
    assert runs[0][1] <= 1.25 * runs[1][1]  # the split costs few iterations


def test_auto_takes_jacobi_or_mic_for_the_equation_of_state_matrix():
    """preconditioner "auto": Jacobi (at any size) when eq 41's
    compressibility term is a sizable part of the diagonal (the default's state form: the
    condition number is bounded independently of N), else ppe.solve_spd's size rule (the nearly
    incompressible matrix); the first step's solve Jacobi below multigrid's size."""
    from mpsflow.mps.ppe import AUTO_MULTIGRID_FROM
    from mpsflow.mps.solver import AUTO_JACOBI_DIAGONAL, AUTO_MIC_DIAGONAL

    for extra, want in (([], "jacobi"), (HARD, "auto")):
        sim = make_simulation(mpsflow.load_case("dam_break_2d", ["particles.spacing=0.01"] + extra))
        # the first step's solve (alpha = 0 in the state form): Jacobi below multigrid's size
        assert sim.preconditioner_for(0.0, 1.0, 5_000) == "jacobi"
        assert sim.preconditioner_for(0.0, 1.0, AUTO_MULTIGRID_FROM[2]) == "auto"
        sim.step(sim.stable_dt())
        dt = sim.stable_dt()
        diag_add, coef = sim.compressibility(dt) * sim.rho0, dt * dt * sim.lap_coef
        frac = diag_add / (coef * sim.n0_l)
        assert (frac >= AUTO_MIC_DIAGONAL) == (want == "jacobi"), frac
        assert frac >= AUTO_JACOBI_DIAGONAL or want != "jacobi", frac
        assert sim.preconditioner_for(diag_add, coef, 5_000) == want
        assert sim.preconditioner_for(diag_add, coef, 2_000_000) == want
        if want == "jacobi":  # between AUTO_MIC_DIAGONAL and AUTO_JACOBI_DIAGONAL: MIC
            lattice = coef * sim.n0_l
            assert sim.preconditioner_for(0.5 * (AUTO_MIC_DIAGONAL + AUTO_JACOBI_DIAGONAL) * lattice, coef, 5_000) == "mic"
    forced = make_simulation(mpsflow.load_case("dam_break_2d", ["particles.spacing=0.01", 'solver.preconditioner="multigrid"']))
    assert forced.preconditioner_for(1.0, 1e-9) == "multigrid"  # a named preconditioner is kept


def test_block_summed_solves_give_the_same_bits_on_one_and_two_threads(systems):
    """Jacobi-CG (eq 41) and the real pressure's damped least squares sum their dot products over
    fixed blocks in block order, and multigrid's PCG forms its products row by row in the serial
    order: one and two numba threads give the same bits."""
    import numba

    from mpsflow.mps.operators import gradient_block_storage
    from mpsflow.mps.ppe import BlockRows, solve_damped_least_squares

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs two numba threads")
    A, dp, b, x0, xd = systems["dam_break_2d"]
    rng = np.random.default_rng(5)
    m, nr = A.shape[0], A.shape[0] // 2
    start = np.arange(0, 9 * (nr + 1), 9).astype(np.int64)
    col, val = gradient_block_storage(int(start[-1]), 2)
    col[:] = rng.integers(0, m, len(col))
    val[:] = rng.standard_normal(val.shape)
    G = BlockRows(col, val, start, start[:-1] + 8, m)
    tgt, ref = rng.standard_normal((nr, 2)), rng.standard_normal(m)
    out = []
    for threads in (1, 2):
        numba.set_num_threads(threads)
        out.append((ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "jacobi"),
                    solve_damped_least_squares(G, tgt, ref, 0.1, 1e-8, 5000),
                    ppe.solve_spd(A, dp, b, x0, 1e-8, 5000, "multigrid")))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    (j1, l1, g1), (j2, l2, g2) = out
    assert np.linalg.norm(j1[0] - xd) / np.linalg.norm(xd) < 1e-6
    assert np.linalg.norm(g1[0] - xd) / np.linalg.norm(xd) < 1e-6
    assert np.array_equal(j1[0], j2[0]) and j1[1:] == j2[1:]
    assert np.array_equal(l1[0], l2[0]) and l1[1:] == l2[1:]
    assert np.array_equal(g1[0], g2[0]) and g1[1:] == g2[1:]
