"""Aggregation multigrid preconditioner of the shell PCG: the coarse sparse Cholesky
is exact, the V-cycle is a symmetric positive definite operator (with pins and
contact filtering), and multigrid PCG gives the same steps as sparse LU."""
import numpy as np

from conftest import make_case
from mpsflow.shell import ShellSimulation
from mpsflow.shell.integrator import FIXED, NORMAL, Constraints, _filter, pcg_filtered, pcg_multigrid
from mpsflow.shell.material import Material, make_operator
from mpsflow.shell.mesh import rectangle
from mpsflow.shell.multigrid import Multigrid, SparseCholesky


def _operator(res=10):
    m = rectangle((0.5, 0.5), (res, res))
    op = make_operator(m, Material(young=5e5, poisson=0.3, thickness=1e-3, areal_density=0.2, bending=5e-6,
                                   damping_membrane=2e-3))
    rng = np.random.default_rng(3)
    x = m.X + 0.01 * rng.standard_normal(m.X.shape)
    tau = 5e-3
    ev = op.evaluate(x, np.zeros_like(x), 1.0, tau, tau * tau, True)
    return op, ev.matrix, rng


def _constraints(n, rng):
    cons = Constraints.free(n)
    cons.kind[:5] = FIXED
    cons.kind[10:14] = NORMAL
    nrm = rng.standard_normal((4, 3))
    cons.normal[10:14] = nrm / np.linalg.norm(nrm, axis=1)[:, None]
    return cons


def test_sparse_cholesky_solves():
    op, A, rng = _operator()
    ch = SparseCholesky(op.pattern.vptr, op.pattern.vcols, op.n)
    assert ch.factor(A.data.ravel())
    b = rng.standard_normal(A.shape[0])
    x = ch.solve(b, np.empty_like(b))
    assert np.linalg.norm(A @ x - b) <= 1e-10 * np.linalg.norm(b)


def test_vcycle_is_spd_on_the_filtered_system():
    op, A, rng = _operator(res=14)
    n = op.n
    cons = _constraints(n, rng)
    mg = Multigrid(op.pattern, coarse_max=10)
    assert len(mg.levels) >= 2  # three levels at least
    mg.update(A.data.ravel(), cons.kind, cons.normal)
    B = np.empty((3 * n, 3 * n))
    e = np.zeros(3 * n)
    for j in range(3 * n):
        e[:] = 0.0
        e[j] = 1.0
        B[:, j] = mg.apply(e, np.empty(3 * n))
    assert np.abs(B - B.T).max() <= 1e-10 * np.abs(B).max()
    # positive definite on the free subspace of the filter
    S = np.eye(3 * n)
    for j in range(3 * n):
        _filter(cons.kind, cons.normal, S[:, j])
    w = np.linalg.eigvalsh(S @ B @ S + (np.eye(3 * n) - S))
    assert w.min() > 0.0


def test_multigrid_pcg_matches_jacobi_pcg_with_constraints():
    op, A, rng = _operator(res=24)
    n = op.n
    cons = _constraints(n, rng)
    cons.z[:5] = 1e-3 * rng.standard_normal((5, 3))
    cons.z[10:14] = 1e-3 * cons.normal[10:14]
    b = rng.standard_normal(3 * n) * 1e-4
    p = op.pattern
    args = (p.vptr, p.vcols, A.data.ravel(), b, cons.z.ravel().copy(), cons.kind, cons.normal, p.diag_base,
            1e-10, 5000, np.zeros(3 * n))
    xj, itj, _ = pcg_filtered(*args)
    mg = Multigrid(op.pattern, coarse_max=100)
    xm, itm, res = pcg_multigrid(mg, *args)
    assert res <= 1e-10
    assert itm < itj / 3
    assert np.abs(xm - xj).max() <= 1e-7 * np.abs(xj).max()
    # constraints exact: fixed dv = z, normal component = z.n
    dv = xm.reshape(-1, 3)
    assert np.allclose(dv[:5], cons.z[:5], atol=1e-14)
    assert np.allclose(np.einsum("ij,ij->i", dv[10:14], cons.normal[10:14]), 1e-3, atol=1e-14)


def test_multigrid_cg_equals_direct_cloth_on_sphere():
    out = []
    for linear in ("cg", "direct"):
        shell = dict(mesh=dict(kind="rectangle", size=[0.4, 0.4], resolution=[24, 24], origin=[-0.2, -0.2, 0.05]),
                     material=dict(areal_density=0.2, young=2e5, thickness=1e-3, bending=1e-5,
                                   damping_membrane=1e-3, damping_mass=0.1),
                     pin="corner:top-left", linear=linear, cg_tol=1e-11, cg_preconditioner="multigrid",
                     obstacle=[dict(kind="sphere", center=[0.0, 0.0, -0.1], radius=0.14, friction=0.2)],
                     contact_thickness=2e-3)
        sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -9.81)))
        contacts = 0
        for _ in range(40):
            contacts = max(contacts, sim.step(4e-3)["contacts"])
        if linear == "cg":
            assert len(sim.op.multigrid().levels) >= 1
            assert sim.stats["cg_max"] < 100  # block Jacobi: up to 236 iterations here
        out.append((sim.x.copy(), contacts))
    assert out[0][1] > 0
    assert np.abs(out[0][0] - out[1][0]).max() < 1e-8
