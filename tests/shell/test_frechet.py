"""Acceptance: every Fréchet derivative (seed eqs 3-6) equals a central finite
difference of its force to 1e-6 relative, on random deformed states."""
import numpy as np
import pytest

from mpsflow.shell import mesh as M
from mpsflow.shell.material import Material, make_operator

H = 1e-6
TOL = 1e-6


def fd_jacobian(fun, z):
    z = z.ravel().copy()
    cols = []
    for j in range(z.size):
        zp = z.copy()
        zp[j] += H
        zm = z.copy()
        zm[j] -= H
        cols.append((fun(zp.reshape(-1, 3)) - fun(zm.reshape(-1, 3))).ravel() / (2 * H))
    return np.array(cols).T


def rel_err(A, B):
    return np.abs(A - B).max() / np.abs(B).max()


def operator(kind, curved=False):
    m = M.rectangle((1.0, 0.8), (3, 2), curvature=(1.5, -2.0) if curved else (0.0, 0.0))
    if kind == "membrane":
        mat = Material(young=1e5, poisson=0.3, thickness=1e-2, areal_density=1.0, bending=0.0,
                       damping_membrane=0.05)
    elif kind == "bending":
        mat = Material(young=1e-12, poisson=0.3, thickness=1e-2, areal_density=1.0, bending=2.0,
                       damping_bending=0.1)
    else:
        mat = Material(young=1e5, poisson=0.3, thickness=1e-2, areal_density=1.0, bending=2.0,
                       damping_membrane=0.05, damping_bending=0.1, damping_mass=0.7)
    return m, make_operator(m, mat, project=False)


def deformed(X, rng, kind):
    if kind == "stretch":
        x = X @ np.diag([1.25, 0.85, 1.0])
    elif kind == "shear":
        S = np.eye(3)
        S[0, 1] = 0.4
        x = X @ S.T
    else:
        x = X.copy()
    return x + 0.05 * rng.standard_normal(X.shape) + np.array([0, 0, 0.2]) * rng.standard_normal((len(X), 1))


@pytest.mark.parametrize("state", ["stretch", "shear", "random"])
def test_membrane_stiffness_derivative(rng, state):
    m, op = operator("membrane")
    x = deformed(m.X, rng, state)
    v = rng.standard_normal(x.shape)
    Kmat = op.stiffness_matrix(x).toarray()
    FD = fd_jacobian(lambda y: op.evaluate(y, v, want_matrix=False).K, x)
    assert rel_err(Kmat, FD) < TOL
    assert np.abs(Kmat - Kmat.T).max() < 1e-9 * np.abs(Kmat).max()


@pytest.mark.parametrize("curved", [False, True])
def test_bending_stiffness_derivative(rng, curved):
    m, op = operator("bending", curved)
    x = m.X + 0.08 * rng.standard_normal(m.X.shape)
    v = rng.standard_normal(x.shape)
    Kmat = op.stiffness_matrix(x).toarray()
    FD = fd_jacobian(lambda y: op.evaluate(y, v, want_matrix=False).K, x)
    assert rel_err(Kmat, FD) < TOL


def test_force_is_energy_gradient(rng):
    m, op = operator("all", curved=True)
    x = m.X + 0.05 * rng.standard_normal(m.X.shape)
    K = op.evaluate(x, np.zeros_like(x), want_matrix=False).K.ravel()
    z = x.ravel()
    g = np.empty_like(z)
    for j in range(z.size):
        zp = z.copy()
        zp[j] += H
        zm = z.copy()
        zm[j] -= H
        g[j] = (op.evaluate(zp.reshape(-1, 3), np.zeros_like(x), want_matrix=False).energy
                - op.evaluate(zm.reshape(-1, 3), np.zeros_like(x), want_matrix=False).energy) / (2 * H)
    assert rel_err(K, g) < TOL


@pytest.mark.parametrize("kind", ["membrane", "bending", "all"])
def test_damping_derivative(rng, kind):
    m, op = operator(kind)
    x = m.X + 0.08 * rng.standard_normal(m.X.shape)
    v = rng.standard_normal(x.shape)
    D = op.damping_matrix(x).toarray()
    FD = fd_jacobian(lambda w: op.evaluate(x, w, want_matrix=False).L, v)
    assert rel_err(D, FD) < TOL
    # damping dissipates: dL/dv symmetric positive semi-definite
    assert np.linalg.eigvalsh(0.5 * (D + D.T)).min() > -1e-9 * np.abs(D).max()


def test_projected_linearisation_is_definite(rng):
    """The definite variant (PSD stress, Gauss-Newton hinges) is positive semi-definite
    on compressed states and equals the exact derivative at the unstressed rest state."""
    m, op = operator("all")
    x = 0.8 * m.X + 0.05 * rng.standard_normal(m.X.shape)
    Kp = op.stiffness_matrix(x, project=True).toarray()
    assert np.linalg.eigvalsh(Kp).min() > -1e-9 * np.abs(Kp).max()
    K0e = op.stiffness_matrix(m.X, project=False).toarray()
    K0p = op.stiffness_matrix(m.X, project=True).toarray()
    assert np.abs(K0e - K0p).max() < 1e-12 * np.abs(K0e).max()


def test_dihedral_gradient_matches_dihedral_angle():
    """The scalar gradient-only hinge kernel (Gauss-Newton assembly) = dihedral_angle."""
    from mpsflow.shell.forces import dihedral_angle, dihedral_gradient
    from numba import njit

    @njit
    def grad_only(x, g):
        return dihedral_gradient(x, 0, 1, 2, 3, g)

    rng = np.random.default_rng(7)
    for _ in range(20):
        x = rng.standard_normal((4, 3))
        g1, g2 = np.empty(12), np.empty(12)
        t1 = dihedral_angle(x[0], x[1], x[2], x[3], False, g1, np.zeros((12, 12)), np.empty((4, 9, 9)))
        t2 = grad_only(x, g2)
        assert abs(t1 - t2) <= 1e-14 and np.abs(g1 - g2).max() <= 1e-12 * np.abs(g1).max()
