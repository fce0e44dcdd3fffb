"""Slab-parallel assembly (src/mpsflow/shell/assemble.py): the element schedule is
conflict-free and the assembled system does not depend on it."""
import numpy as np

from mpsflow.shell.assemble import assemble_kernel
from mpsflow.shell.material import Material, make_operator
from mpsflow.shell.mesh import rectangle


def _operator():
    m = rectangle((0.5, 0.4), (20, 16))
    return m, make_operator(m, Material(young=5e5, poisson=0.3, thickness=1e-3, areal_density=0.2, bending=5e-6,
                                        damping_membrane=2e-3, damping_bending=2e-2, damping_mass=0.1))


def test_slab_schedule_is_conflict_free():
    m, op = _operator()
    p = op.pattern
    for nthreads in (1, 2, 3, 4):
        tri_order, tri_ptr, hinge_order, hinge_ptr = p.slabs(nthreads)
        nslab = len(tri_ptr) - 1
        assert nslab == 2 * nthreads
        width = -(-p.n // nslab)
        for elems, order, ptr in ((op.tris, tri_order, tri_ptr), (op.hinges, hinge_order, hinge_ptr)):
            assert np.array_equal(np.sort(order), np.arange(len(elems)))  # every element once
            for s in range(nslab):
                e = elems[order[ptr[s]:ptr[s + 1]]]
                if len(e):  # slab s writes rows [s w, (s + 2) w) only: even (odd) slabs never overlap
                    assert e.min() >= s * width and e.max() < (s + 2) * width


def test_assembly_independent_of_schedule():
    m, op = _operator()
    rng = np.random.default_rng(5)
    x = m.X + 0.01 * rng.standard_normal(m.X.shape)
    v = rng.standard_normal(m.X.shape)
    p = op.pattern
    out = []
    for nthreads in (1, 4):
        data, fK, fL, Kv = np.zeros(p.nnz), np.zeros((op.n, 3)), np.zeros((op.n, 3)), np.zeros((op.n, 3))
        W = assemble_kernel(x, v, op.tris, op.g, op.area, op.mu, op.lam, op.beta_m, op.hinges, op.kh, op.theta0,
                            op.beta_b, op.mass, op.alpha, 1.0, 5e-3, 2.5e-5, True, True, p.vptr, p.tri_base,
                            p.hinge_base, p.diag_base, *p.slabs(nthreads), data, fK, fL, Kv)
        out.append((W, data, fK, fL, Kv))
    for a, b in zip(out[0], out[1]):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(a).max())
