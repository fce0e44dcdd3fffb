"""Contact (no penetration, Coulomb friction) and aerodynamic drag against analytic results."""
import numpy as np
import pytest

from conftest import make_case
from mpsflow.shell import ShellSimulation
from mpsflow.shell.contact import closest_contact

G = 9.81


def test_friction_sliding_distance():
    """A sheet sliding on the ground with mu stops after v0^2 / (2 mu g)."""
    mu, v0, h = 0.3, 1.0, 1e-3
    shell = dict(mesh=dict(kind="rectangle", size=[0.1, 0.1], resolution=[4, 4], origin=[0.0, 0.0, h]),
                 material=dict(areal_density=0.1, young=1e5, thickness=1e-3, bending=1e-6),
                 obstacle=[dict(kind="plane", center=[0.0, 0.0, 0.0], normal=[0.0, 0.0, 1.0], friction=mu)],
                 contact_thickness=h, linear="cg")
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -G)))
    sim.v[:, 0] = v0
    for _ in range(500):
        sim.step(1e-3)
    dist = sim.u[:, 0].mean()
    ref = v0**2 / (2 * mu * G)
    assert abs(dist - ref) / ref < 0.02, (dist, ref)
    assert np.abs(sim.v).max() < 1e-6
    assert abs(sim.x[:, 2] - h).max() < 1e-6


@pytest.mark.parametrize("obstacle", [
    dict(kind="sphere", center=[0.0, 0.0, 0.0], radius=0.15, friction=0.2),
    dict(kind="box", center=[0.0, 0.0, 0.0], half_size=[0.1, 0.1, 0.1], friction=0.2)])
def test_drape_no_penetration(obstacle):
    h = 2e-3
    shell = dict(mesh=dict(kind="rectangle", size=[0.5, 0.5], resolution=[14, 14], origin=[-0.25, -0.25, 0.2]),
                 material=dict(areal_density=0.15, young=2e5, thickness=5e-4, bending=1e-6, damping_membrane=2e-3),
                 obstacle=[obstacle, dict(kind="plane", center=[0.0, 0.0, -0.3], normal=[0.0, 0.0, 1.0])],
                 contact_thickness=h)
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -G)))
    obs = sim.obstacles
    worst = np.inf
    touched = 0
    for _ in range(100):
        sim.step(5e-3)
        phi, _, _ = closest_contact(obs, sim.x)
        worst = min(worst, phi.min())
        touched = max(touched, sim.stats["contacts"])
    sim.check()
    assert touched > 0
    assert worst >= h - 1e-9  # no vertex ever inside the obstacles
    top = 0.15 if obstacle["kind"] == "sphere" else 0.1
    centre = np.argmin(np.linalg.norm(sim.X[:, :2], axis=1))
    assert abs(sim.x[centre, 2] - (top + h)) < 2e-3  # resting on top


def test_drag_terminal_velocity():
    """A horizontal plate falling face-on reaches v_t = sqrt(2 sigma g / (rho C_D))."""
    sigma, rho, cd = 0.05, 1.2, 1.2
    shell = dict(mesh=dict(kind="rectangle", size=[0.2, 0.2], resolution=[6, 6]),
                 material=dict(areal_density=sigma, young=1e5, thickness=1e-3, bending=1e-4),
                 aero=dict(enabled=True, air_density=rho, drag=cd))
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -G)))
    for _ in range(200):
        sim.step(5e-3)
    vt = np.sqrt(2 * sigma * G / (rho * cd))
    assert abs(-sim.v[:, 2].mean() - vt) / vt < 0.01
    # relative wind: the same plate at rest in an upward wind of v_t hovers (zero net force)
    shell["aero"]["wind"] = [0.0, 0.0, float(vt)]
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -G)))
    for _ in range(50):
        sim.step(5e-3)
    assert np.abs(sim.v[:, 2]).max() < 1e-3 * vt


def test_lift_perpendicular_to_relative_velocity():
    from mpsflow.shell.aero import face_lift

    n = np.array([[0.0, 0.0, 1.0]])
    w = np.array([[np.cos(0.3), 0.0, -np.sin(0.3)]]) * 5.0  # 0.3 rad angle of attack
    f = face_lift(1.2, 1.0, np.array([0.1]), n, w)
    assert abs(f[0] @ w[0]) < 1e-12
    # magnitude 1/2 rho C_L A |w|^2 sin(a) cos(a)
    assert np.isclose(np.linalg.norm(f), 0.5 * 1.2 * 0.1 * 25 * np.sin(0.3) * np.cos(0.3))
    assert f[0, 2] > 0  # lifts


def test_lift_off_is_not_sticky():
    """A sheet resting on the ground, pulled up at one corner, leaves the ground near
    that corner (adhesive contact impulses release the constraint) and never penetrates."""
    h = 1e-3
    shell = dict(mesh=dict(kind="rectangle", size=[0.3, 0.3], resolution=[10, 10], origin=[0.0, 0.0, h]),
                 material=dict(areal_density=0.1, young=1e5, thickness=1e-3, bending=1e-5, damping_membrane=1e-3),
                 obstacle=[dict(kind="plane", center=[0.0, 0.0, 0.0], normal=[0.0, 0.0, 1.0], friction=0.3)],
                 motion=[dict(kind="translate", select="corner:top-right", velocity=[0.0, 0.0, 0.5])],
                 contact_thickness=h)
    sim = ShellSimulation(make_case(shell, gravity=(0.0, 0.0, -G)))
    for _ in range(100):
        sim.step(2e-3)
        assert sim.x[:, 2].min() >= h - 1e-9
    near = np.linalg.norm(sim.X[:, :2] - [0.3, 0.3], axis=1) < 0.08
    far = np.linalg.norm(sim.X[:, :2] - [0.0, 0.0], axis=1) < 0.05
    assert sim.x[near, 2].min() > 10 * h
    assert np.abs(sim.x[far, 2] - h).max() < 1e-6
