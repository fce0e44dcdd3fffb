"""Pieces of the pressure work (issue 3) checked against exact answers."""
import math

import numpy as np

import mpsflow
from mpsflow.mps import operators as op
from mpsflow.neighbors import NeighborList
from mpsflow.validation import impact_metrics


def _cloud(dim, l0=0.1, n=9, jitter=0.15, seed=1):
    rng = np.random.default_rng(seed)
    g = (np.arange(n) + 0.5) * l0
    pts = np.stack(np.meshgrid(*([g] * dim), indexing="ij"), -1).reshape(-1, dim)
    return pts + rng.uniform(-jitter, jitter, pts.shape) * l0


def test_deformation_jacobian_is_exact_for_affine_motion():
    """Seed eq 28: det(dU*/dU) from the least-squares fit equals det A for U* = A U + c."""
    for dim, A in ((2, np.array([[1.02, 0.01], [-0.03, 0.97]])),
                   (3, np.array([[1.01, 0.02, 0.0], [0.0, 0.98, 0.01], [0.01, 0.0, 1.03]]))):
        pos = _cloud(dim, n=7 if dim == 3 else 9)
        new = pos @ A.T + 0.05
        nl = NeighborList(pos.min(0) - 0.1, pos.max(0) + 0.1, 0.21, 0.0)
        nl.build(pos, active=np.ones(len(pos), bool))
        every = np.ones(len(pos), bool)
        jac = op.deformation_jacobian(pos, new, *nl.full, 0.21, every, every, np.zeros(dim))
        assert np.allclose(jac, np.linalg.det(A), rtol=0, atol=1e-12)


def test_number_density_gradient_is_the_derivative_of_the_number_density():
    pos = _cloud(2)
    re = 0.21
    nl = NeighborList(pos.min(0) - 0.1, pos.max(0) + 0.1, re, 0.0)
    nl.build(pos, active=np.ones(len(pos), bool))
    every = np.ones(len(pos), bool)
    nd, g = op.number_density_with_gradient(pos, *nl.full, re, every, every, np.zeros(2))
    n_ref = op.number_density(pos, *nl.full, re, np.zeros(2))
    assert np.abs(nd - n_ref).max() <= 1e-14 * n_ref.max()  # the same terms, summed in another order
    i, h = 40, 1e-7
    for a in range(2):
        p1, p2 = pos.copy(), pos.copy()
        p1[i, a] += h
        p2[i, a] -= h
        n1 = op.number_density(p1, *nl.full, re, np.zeros(2))[i]
        n2 = op.number_density(p2, *nl.full, re, np.zeros(2))[i]
        assert math.isclose(g[i, a], (n1 - n2) / (2 * h), rel_tol=1e-5, abs_tol=1e-5)


def test_impact_metrics_recover_a_known_trace():
    """A step to 0.7 at T = 2.4 with a 1.2 peak and a 400 Hz ripple of rms 0.035: the metrics must
    return those numbers (arrival, first peak, plateau mean, noise/mean = 5%)."""
    ts = math.sqrt(0.3 / 9.81)
    T = np.arange(0, 7, 2e-4 / ts)
    p = np.where(T >= 2.4, 0.7, 0.0)
    p = p + np.where((T >= 2.4) & (T < 2.5), 0.5, 0.0)
    ripple = 0.035 * math.sqrt(2) * np.sin(2 * np.pi * 400 * T * ts)
    p = p + np.where(T >= 3.0, ripple, 0.0)
    m = impact_metrics(T, p, ts)
    assert abs(m["arrival_T"] - 2.4) < 2e-3
    assert abs(m["first_peak"] - 1.2) < 1e-9
    assert abs(m["plateau_mean"] - 0.7) < 2e-3
    assert abs(m["noise_fraction"] - 0.05) < 0.005


def test_periodic_taylor_green_box_has_no_walls_and_the_exact_initial_field():
    case = mpsflow.load_case("taylor_green_2d", ["particles.spacing=0.05", "output.progress=false"])
    from mpsflow.runner import make_simulation

    sim = make_simulation(case)
    assert sim.counts() == {"fluid": 400, "wall": 0, "dummy": 0}
    assert np.allclose(sim.period, [1.0, 1.0])
    x, y = sim.pos[:, 0], sim.pos[:, 1]
    assert np.allclose(sim.vel[:, 0], -np.cos(2 * np.pi * x) * np.sin(2 * np.pi * y))
    # every particle sees a full periodic neighbourhood
    assert np.allclose(sim.number_density, sim.n0)
