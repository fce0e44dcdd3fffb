"""Strain-aware dynamic stabilisation (``solver.dynamic_stabilization_reference = "affine"``,
``operators.dynamic_stabilization_affine``) against its analytic references: silent in a linear
flow on an affinely strained lattice (the pairs' deficit is the flow's strain), the lattice
form's kick exactly where the velocity gradient vanishes, momentum conserved in between."""
import numpy as np
import pytest

from mpsflow.mps import operators as op
from mpsflow.neighbors import NeighborList

L0 = 0.01
DIST = 0.99 * L0
DT = 1e-3


def _lattice(m=13):
    g = (np.arange(m) + 0.5) * L0
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2).copy()


def _grad(pos, vel, nl, re):
    n0, _ = op.lattice_constants(2, re, L0)
    every = np.ones(len(pos), bool)
    G = np.zeros((len(pos), 2, 2))
    for a in range(2):
        G[:, a, :] = op.gradient_renormalised(pos, np.ascontiguousarray(vel[:, a]), *nl.full, re, 2 / n0, every,
                                              every, np.zeros(2))
    return G


def _nlist(pos, re):
    nl = NeighborList(pos.min(0) - 2 * re, pos.max(0) + 2 * re, re, 0.0)
    nl.build(pos)
    return nl


def _both(pos, vel, grad, nl):
    """(pos, vel, hits) after the lattice and after the affine form, every particle moving."""
    every = np.ones(len(pos), bool)
    out = []
    p, v = pos.copy(), vel.copy()
    h = op.dynamic_stabilization(p, v, *nl.full, DIST, every, ~every, DT, np.zeros(2), 0.3)
    out.append((p, v, h))
    p, v = pos.copy(), vel.copy()
    h, w = op.dynamic_stabilization_affine(p, v, grad, every, *nl.full, DIST, every, ~every, DT, np.zeros(2), 0.3,
                                          1.0, False, False)
    out.append((p, v, h, w))
    return out


@pytest.mark.parametrize("F", [[[1.06, 0.05], [0.0, 0.93]], [[0.95, 0.0], [0.0, 0.95]], [[1.0, 0.12], [0.0, 0.96]]])
def test_silent_in_a_linear_flow_on_a_strained_lattice(F):
    """x = F X (compressed by up to 7%, sheared by up to 12%: pairs at 0.93-0.95 l0) moving with
    v = G x + c: phi = 0, nothing moves, while the lattice form kicks the pairs (net at the
    patch's edge, where the neighbourhood is one-sided)."""
    F = np.array(F)
    G = np.array([[0.8, -1.7], [0.6, -0.8]])
    pos = _lattice() @ F.T
    vel = pos @ G.T + np.array([0.3, -0.2])
    re = 2.1 * L0
    nl = _nlist(pos, re)
    grad = _grad(pos, vel, nl, re)
    assert np.abs(grad - G).max() < 1e-9 * np.abs(G).max()  # renormalised: exact for linear v
    (pl, vl, hl), (pa, va, ha, wa) = _both(pos, vel, grad, nl)
    assert hl == ha > 100  # the same close pairs
    assert np.abs(vl - vel).max() > 0.01  # the lattice form kicks the edge: 0.3 (dist - r) / 2 dt ~ 0.05 m/s
    assert wa < 1e-9 * ha  # phi = 0 to rounding
    assert np.abs(va - vel).max() < 1e-9
    assert np.abs(pa - pos).max() < 1e-12


@pytest.mark.parametrize("moving_velocity", [False, True])
def test_like_the_lattice_form_where_the_velocity_gradient_vanishes(moving_velocity):
    """Still water: a perturbed square lattice at rest (v = 0: phi = 1 by definition) or with
    random velocities but G = 0 (phi = |v_ij| / |v_ij| = 1): the affine form is the lattice
    form bitwise."""
    rng = np.random.default_rng(7)
    pos = _lattice() + rng.uniform(-0.1, 0.1, (169, 2)) * L0
    vel = rng.normal(0, 0.01, pos.shape) if moving_velocity else np.zeros(pos.shape)
    nl = _nlist(pos, 2.1 * L0)
    (pl, vl, hl), (pa, va, ha, wa) = _both(pos, vel, np.zeros((len(pos), 2, 2)), nl)
    assert hl == ha > 50
    assert wa == ha
    assert np.array_equal(pl, pa) and np.array_equal(vl, va)
    assert np.abs(vl - vel).max() > 0.1


def test_weighted_by_the_non_affine_fraction_and_conserves_momentum():
    """A linear flow plus noise: 0 < phi < 1, each pair's kick is phi times the lattice form's, and
    the total momentum is unchanged (phi_ij = phi_ji)."""
    rng = np.random.default_rng(11)
    pos = _lattice() @ np.array([[1.0, 0.0], [0.0, 0.94]]).T + rng.uniform(-0.05, 0.05, (169, 2)) * L0
    G = np.array([[0.5, -1.0], [1.2, -0.5]])
    vel = pos @ G.T + rng.normal(0, 2e-4, pos.shape)
    re = 2.1 * L0
    nl = _nlist(pos, re)
    grad = _grad(pos, vel, nl, re)
    (pl, vl, hl), (pa, va, ha, wa) = _both(pos, vel, grad, nl)
    assert 0.0 < wa / ha < 0.5
    kick_l = np.abs(vl - vel).sum()
    kick_a = np.abs(va - vel).sum()
    assert 0.0 < kick_a < 0.5 * kick_l
    assert np.abs((va - vel).sum(0)).max() < 1e-12 * kick_a


def test_power_sharpens_and_approach_only_removes_the_non_affine_approach():
    """phi^power: the same pairs, a smaller kick for power 2; "affine_approach": a close pair
    approaching at 0.05 m/s on top of a linear flow loses exactly that approach (capped by the
    lattice kick), a pair at rest or moving affinely is not pushed."""
    pos = np.array([[0.0, 0.0], [0.8 * L0, 0.0]])
    every = np.ones(2, bool)
    nl = _nlist(pos, 2.1 * L0)
    G = np.array([[0.4, 0.1], [-0.3, -0.4]])
    grad = np.broadcast_to(G, (2, 2, 2)).copy()
    base = pos @ G.T
    for extra, want in [(np.zeros(2), 0.0), (np.array([-0.05, 0.0]), 0.05)]:
        vel = base.copy()
        vel[1] += extra
        p, v = pos.copy(), vel.copy()
        op.dynamic_stabilization_affine(p, v, grad, every, *nl.full, DIST, every, ~every, DT, np.zeros(2), 0.3,
                                        1.0, True, False)
        gained = (v[1] - v[0] - (vel[1] - vel[0]))[0]  # the rise of the relative velocity along e_ij = x
        assert abs(gained - min(want, 0.3 * (DIST - 0.8 * L0) / DT)) < 1e-12
        assert abs((v - vel).sum(0)).max() < 1e-15
    vel = base.copy()
    vel[1] += np.array([-0.05, 0.02])
    kicks = []
    for power in (1.0, 2.0):
        v = vel.copy()
        op.dynamic_stabilization_affine(pos.copy(), v, grad, every, *nl.full, DIST, every, ~every, DT, np.zeros(2),
                                        0.3, power, False, False)
        kicks.append(np.abs(v - vel).max())
    assert 0.0 < kicks[1] < kicks[0]


def test_solver_option_is_the_lattice_form_in_still_water():
    """``solver.dynamic_stabilization_reference = "affine"`` through MPSSimulation.stabilize, on the
    still tank (walls included) with its lattice perturbed and v = 0: the same step as "lattice"."""
    import mpsflow
    from mpsflow.runner import make_simulation

    out = []
    for ref in ("lattice", "affine"):
        sim = make_simulation(mpsflow.load_case("hydrostatic_2d", ["particles.spacing=0.02", "output.progress=false",
                                                                   f'solver.dynamic_stabilization_reference="{ref}"']))
        pos = sim.pos.copy()
        f = sim.fluid
        pos[f] += np.random.default_rng(5).uniform(-0.1, 0.1, (int(f.sum()), 2)) * sim.l0
        vel = np.zeros_like(pos)
        sim.stabilize(pos, vel, 1e-3, *sim._near(pos))
        out.append((pos, vel, sim.stats["ds_pairs"]))
    assert out[0][2] == out[1][2] > 100
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


def test_closing_part_spares_a_pair_that_separates():
    """``dynamic_stabilization_affine_part = "closing"``: a close pair whose non-affine motion sets
    it apart is not kicked; approaching, it gets a kick (of the approaching fraction)."""
    pos = np.array([[0.0, 0.0], [0.8 * L0, 0.0]])
    every = np.ones(2, bool)
    nl = _nlist(pos, 2.1 * L0)
    grad = np.zeros((2, 2, 2))
    grad[:] = [[0.4, 0.1], [-0.3, -0.4]]
    base = pos @ grad[0].T
    for sign, kicked in [(1.0, False), (-1.0, True)]:
        vel = base.copy()
        vel[1, 0] += sign * 0.05
        v = vel.copy()
        op.dynamic_stabilization_affine(pos.copy(), v, grad, every, *nl.full, DIST, every, ~every, DT, np.zeros(2), 0.3,
                                        1.0, False, True)
        assert (np.abs(v - vel).max() > 0) == kicked
