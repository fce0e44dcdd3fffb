"""Acceptance: cantilever strip against structural_reference_cases.csv.

small load: tip deflection within 3 % of q L^4/(8EI) (uniform) and P L^3/(3EI) (tip);
large deflection P L^2/EI = 3 (Bisshopp & Drucker): tip transverse within 5 % of 0.6 L.
The strip (one cell wide, nu = 0, D b = EI) is clamped by pinning the two vertex
columns at x = -dx and x = 0; the static state is reached by implicit steps with
a time step far above the explicit limit.
"""
import re

import numpy as np
import pytest

from conftest import make_case, read_csv_rows
from mpsflow.shell import ShellSimulation


def reference(case_name):
    for r in read_csv_rows("structural_reference_cases.csv"):
        if r[0] == case_name:
            setup = r[2]
            num = lambda key: float(eval(re.search(key + r"\s*=\s*([0-9./eE+-]+)", setup).group(1)))  # noqa: E731
            vals = [float(s) for s in r[4].split(";")]
            return setup, num, vals
    raise KeyError(case_name)


def cantilever(L, EI, q=0.0, P=0.0, segments=40, width=None, dt=10.0, steps=40, hessian="exact",
               linear="direct"):
    dx = L / segments
    b = 0.1 * dx if width is None else width  # narrow: one-cell strips bend softly along diagonals otherwise
    g = 9.81
    rho_a = q / (b * g) if q else 1e-3 * EI / L**3  # uniform load by gravity, else a light strip
    D = EI / b
    young = 1e4 * EI / (b * L**2)  # membrane E t b L^2 / EI = 1e4: practically inextensible
    shell = dict(
        mesh=dict(kind="strip", size=[L + dx, b], resolution=[segments + 1, 1], origin=[-dx, 0.0, 0.0],
                  axis_u=[1.0, 0.0, 0.0], axis_v=[0.0, 1.0, 0.0]),
        material=dict(areal_density=rho_a, young=young, thickness=1.0, poisson=0.0, bending=D,
                      damping_mass=0.5),
        pin="edge:left:2", linear=linear, hessian=hessian,
        load=[dict(select="edge:right", force=[0.0, 0.0, -P])] if P else [])
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -g) if q else (0.0, 0.0, 0.0)))
    for _ in range(steps):
        sim.step(dt)
    sim.check()
    tip = sim.mesh.uv[:, 0] >= sim.mesh.uv[:, 0].max() - 1e-12
    return sim, -sim.u[tip, 2].mean(), sim.u[tip, 0].mean()


def test_uniform_load_small_deflection():
    setup, num, (ref,) = reference("albany_cantilever_uniform")
    L, E, I, q = num("L"), num("E"), num("I"), num("q")
    assert abs(ref - q * L**4 / (8 * E * I)) < 1e-9
    _, d, _ = cantilever(L, E * I, q=q)
    assert abs(d - ref) / ref < 0.03, (d, ref)


def test_tip_load_small_deflection():
    setup, num, (ref,) = reference("albany_cantilever_tip_force")
    L, E, I, P = num("L"), num("E"), num("I"), num("P")
    assert abs(ref - P * L**3 / (3 * E * I)) < 1e-9
    _, d, _ = cantilever(L, E * I, P=P)
    assert abs(d - ref) / ref < 0.03, (d, ref)


@pytest.mark.parametrize("hessian", ["exact", "projected"])
def test_large_deflection_elastica(hessian):
    setup, num, (transverse, axial) = reference("moose_shell_cantilever_large")
    L, E = num("L"), num("E")
    I = 1.0 / 12.0  # 1 m x 1 m section
    P = float(re.search(r"total tip load ([0-9.]+)", setup).group(1))
    assert abs(P * L**2 / (E * I) - 3.0) < 1e-9
    _, d, ux = cantilever(L, E * I, P=P, steps=40 if hessian == "exact" else 100, hessian=hessian)
    assert abs(d - transverse) / transverse < 0.05, (d, transverse)
    # the CSV's axial value "0.76 L" is rounded; compare with the elastica BVP itself
    d_el, ux_el = elastica_tip(L, E * I, P)
    assert abs(d - d_el) / d_el < 0.01, (d, d_el)
    assert abs(ux - ux_el) / abs(ux_el) < 0.01, (ux, ux_el)
    assert abs(ux - axial) / abs(axial) < 0.07, (ux, axial)


def elastica_tip(L, EI, P):
    """Inextensible elastica of a cantilever with a vertical dead tip load:
    theta' = kappa, kappa' = -(P/EI) cos(theta), x' = cos, y' = sin; theta(0) = 0, kappa(L) = 0."""
    from scipy.integrate import solve_bvp

    def f(s, y):
        return np.vstack([y[1], -(P / EI) * np.cos(y[0]), np.cos(y[0]), np.sin(y[0])])

    def bc(ya, yb):
        return np.array([ya[0], yb[1], ya[2], ya[3]])

    s = np.linspace(0, L, 200)
    y0 = np.zeros((4, s.size))
    y0[2] = s
    sol = solve_bvp(f, bc, s, y0, tol=1e-8)
    assert sol.success
    th, _, x, y = sol.sol(L)
    return abs(y), x - L
