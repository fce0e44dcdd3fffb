"""Acceptance: stability of the implicit resolvent step (seed eq 7) far above the
explicit limit 2/omega_max, divergence of the explicit symplectic Euler just above
it, static equilibrium independent of the step, and the per-step energy ratio
1/(1 + omega^2 tau^2) of a linear mode (integrator_stability_limits.csv)."""
import numpy as np
import pytest
import scipy.linalg as sla

from conftest import make_case, read_csv_rows
from mpsflow.shell import ShellSimulation
from mpsflow.shell.integrator import mode_energy_ratio


def sheet(integrator="implicit", linear="direct", damping=0.0, gravity=(0.0, 0.0, 0.0), res=(8, 6)):
    shell = dict(mesh=dict(kind="rectangle", size=[0.4, 0.3], resolution=list(res)),
                 material=dict(areal_density=0.2, young=1e6, thickness=5e-4, poisson=0.3,
                               damping_mass=damping),
                 pin="edge:left", integrator=integrator, linear=linear)
    return ShellSimulation(make_case(shell, gravity=gravity))


def total_energy(sim):
    e = sim.energies()
    return e["kinetic"] + e["elastic"]


def run_energy(sim, dt, steps, amp, rng):
    free = ~sim.prescribed
    sim.u[free] = amp * rng.standard_normal((free.sum(), 3))
    E0 = total_energy(sim)
    Emax = E0
    for _ in range(steps):
        sim.step(dt)
        if not np.all(np.isfinite(sim.u)):
            return E0, np.inf
        Emax = max(Emax, total_energy(sim))
        if Emax > 1e8 * E0:
            break
    return E0, Emax


def test_csv_states_limits():
    rows = read_csv_rows("integrator_stability_limits.csv")
    names = {r[0]: r for r in rows}
    assert "w h <= 2" in names["symplectic (semi-implicit) Euler"][1]
    assert "1/(1+w^2h^2)" in names["backward (implicit) Euler (Baraff-Witkin 1998)"][2]


def test_explicit_limit_and_implicit_stability(rng):
    probe = sheet()
    w = probe.omega_max()
    h_lim = 2.0 / w
    # cross-check omega_max with a dense generalized eigen-solve
    K = probe.op.stiffness_matrix(probe.x).toarray()
    free = np.repeat(~probe.prescribed, 3)
    m = np.repeat(probe.op.mass, 3)[free]
    lam = sla.eigh(K[np.ix_(free, free)], np.diag(m), eigvals_only=True)
    assert abs(np.sqrt(lam.max()) - w) / w < 1e-6
    amp = 1e-7
    E0, Emax = run_energy(sheet("explicit"), 0.95 * h_lim, 400, amp, rng)
    assert Emax < 100 * E0  # bounded just below the limit
    E0, Emax = run_energy(sheet("explicit"), 1.05 * h_lim, 400, amp, rng)
    assert Emax > 1e6 * E0  # diverges just above it
    for factor in (10.0, 100.0):
        sim = sheet("implicit")
        E0, Emax = run_energy(sim, factor * h_lim, 200, amp, rng)
        assert Emax <= E0 * (1 + 1e-6)
        assert total_energy(sim) < E0
        sim.check()


def test_static_equilibrium_independent_of_step():
    probe = sheet(gravity=(0.0, 0.0, -9.81))
    tau = 10 * 2.0 / probe.omega_max()
    shapes = []
    for dt, steps in ((tau, 1500), (10 * tau, 150)):
        sim = sheet(damping=5.0, gravity=(0.0, 0.0, -9.81))
        for _ in range(steps):
            sim.step(dt)
        assert np.abs(sim.v).max() < 1e-6
        shapes.append(sim.u.copy())
    d0 = np.linalg.norm(shapes[0], axis=1).max()
    assert np.abs(shapes[1] - shapes[0]).max() <= 0.005 * d0


@pytest.mark.parametrize("which", ["low", "high"])
def test_mode_energy_ratio(which):
    """Start in one eigenmode of the linearisation at rest (M^-1 dK/du phi = omega^2 phi);
    each backward-Euler step must multiply the energy by 1/(1 + omega^2 tau^2)."""
    sim0 = sheet()
    K = sim0.op.stiffness_matrix(sim0.x).toarray()
    free = np.repeat(~sim0.prescribed, 3)
    m = np.repeat(sim0.op.mass, 3)[free]
    lam, vec = sla.eigh(K[np.ix_(free, free)], np.diag(m))
    # (the sheet pinned along one line can swing about it: skip that zero mode)
    k = int(np.argmax(lam > 1e-9 * lam.max())) if which == "low" else len(lam) - 1
    omega = np.sqrt(lam[k])
    for wt in (0.3, 1.0, 5.0):
        tau = wt / omega
        sim = sheet()
        phi = np.zeros(3 * sim.op.n)
        phi[free] = vec[:, k]
        sim.u[:] = 1e-7 * phi.reshape(-1, 3) / np.abs(phi).max()
        E = [total_energy(sim)]
        for _ in range(5):
            sim.step(tau)
            E.append(total_energy(sim))
        ratios = np.array(E[1:]) / np.array(E[:-1])
        assert np.allclose(ratios, mode_energy_ratio(omega, tau), rtol=0.01), (which, wt, ratios)
