"""The two linear solvers of the resolvent step (PCG with constraint filtering and
sparse LU) give the same step, with pins, prescribed motion and contact constraints."""
import numpy as np

from conftest import make_case
from mpsflow.shell import ShellSimulation


def test_cg_equals_direct_with_constraints():
    out = []
    for linear in ("cg", "direct"):
        shell = dict(mesh=dict(kind="rectangle", size=[0.4, 0.4], resolution=[10, 10], origin=[-0.2, -0.2, 0.05]),
                     material=dict(areal_density=0.2, young=2e5, thickness=1e-3, bending=1e-5,
                                   damping_membrane=1e-3, damping_mass=0.1),
                     pin="corner:top-left", linear=linear, cg_tol=1e-11,
                     motion=[dict(kind="translate", select="corner:top-right", velocity=[0.2, 0.0, 0.0])],
                     obstacle=[dict(kind="sphere", center=[0.0, 0.0, -0.1], radius=0.14, friction=0.2)],
                     contact_thickness=2e-3)
        sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -9.81)))
        contacts = 0
        for _ in range(60):
            contacts = max(contacts, sim.step(4e-3)["contacts"])
        out.append((sim.x.copy(), contacts))
        # the pulled corner follows its prescribed path exactly
        c = np.nonzero(sim.prescribed)[0]
        moved = np.abs(sim.u[c, 0]).max()
        assert np.isclose(moved, 0.2 * sim.time)
    assert out[0][1] > 0
    assert np.abs(out[0][0] - out[1][0]).max() < 1e-8
