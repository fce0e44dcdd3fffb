"""Acceptance: an inextensible-limit hanging strip (span D = 1, length S = 1.2) settles
to the catenary y = a [cosh(x/a) - cosh(D/2a)] (reference: analytic_catenary.csv)."""
import numpy as np

from conftest import make_case, read_csv_rows
from mpsflow.shell import ShellSimulation


def catenary_reference(D, S):
    for r in read_csv_rows("analytic_catenary.csv"):
        if r[0] == "D_m":
            continue
        if abs(float(r[0]) - D) < 1e-12 and abs(float(r[1]) - S) < 1e-12:
            return float(r[2]), float(r[3])
    raise KeyError((D, S))


def settle_strip(D=1.0, S=1.2, segments=60, dt=0.02, steps=150, linear="direct"):
    shell = dict(
        mesh=dict(kind="strip", size=[S, 0.02], resolution=[segments, 1], origin=[-S / 2, -0.01, 0.0],
                  axis_u=[1.0, 0.0, 0.0], axis_v=[0.0, 1.0, 0.0]),
        # E t = 1e5 N/m: stretch ~ 1e-4 (inextensible limit); bending negligible
        material=dict(areal_density=1.0, young=1e8, thickness=1e-3, poisson=0.0, bending=1e-9,
                      damping_mass=2.0, damping_membrane=1e-3),
        pin="edge:left+edge:right", linear=linear)
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -9.81)))
    # start uniformly compressed between the supports at +-D/2
    sim.u[:, 0] = sim.X[:, 0] * (D / S - 1.0)
    for _ in range(steps):
        sim.step(dt)
    sim.check()
    return sim


def test_catenary_shape():
    D, S = 1.0, 1.2
    a, sag = catenary_reference(D, S)
    sim = settle_strip(D, S)
    x = sim.x
    y_ref = a * (np.cosh(x[:, 0] / a) - np.cosh(D / (2 * a)))
    err = np.abs(x[:, 2] - y_ref).max()
    assert np.abs(sim.v).max() < 1e-3  # settled
    assert -x[:, 2].min() > 0.99 * sag
    assert err <= 0.01 * sag, f"max catenary error {err:.3e} m = {err / sag:.2%} of sag"
