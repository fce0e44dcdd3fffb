"""Pressure Poisson solve (seed eq 41): every preconditioner on real PPE matrices."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import mpsflow
from mpsflow.mps import ppe
from mpsflow.mps import solver as mps_solver
from mpsflow.runner import make_simulation

COMPILED = ("jacobi", "ssor", "dic", "mic", "ic0")
ALL = COMPILED + ("amg",)


def _capture(case, steps, overrides=()):
    """(A, diag_pos, b, x0) of the pressure solves of the first ``steps`` steps of a case."""
    c = mpsflow.load_case(case, ["output.animation=false", *overrides])
    got = []
    real = mps_solver.solve_spd

    def spy(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi"):
        got.append((A.copy(), diag_pos.copy(), np.array(b), np.array(x0)))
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


@pytest.mark.parametrize("pc", COMPILED)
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
    ptr = np.concatenate([[0], np.cumsum(nb.sum(1))]).astype(np.int64)
    idx = np.nonzero(nb)[1].astype(np.int64)
    coef = 1e-3
    A, dp, anchored = ppe.assemble_ppe(pos, ptr, idx, re, unknown, surface, np.zeros(2), coef, 0.0, m)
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
