"""The seventh session's boundary-layer options (docs/pressure-study.md, "Seventh session"):
dynamic stabilisation only next to walls and free surfaces, and a separate shifting coefficient
there. Both are off by default; the checks are against analytic fields (the Taylor-Green velocity,
still water at rest, the uniform shift of a linear number-density gradient)."""
import math

import numpy as np

import mpsflow
from mpsflow.runner import make_simulation


def _taylor_green_velocity(pos):
    x, y = pos[:, 0], pos[:, 1]
    return np.c_[-np.cos(2 * math.pi * x) * np.sin(2 * math.pi * y), np.sin(2 * math.pi * x) * np.cos(2 * math.pi * y)]


def test_stabilisation_layer_leaves_a_periodic_flow_without_boundaries_alone():
    """Taylor-Green (no wall, no free surface), particles 0.05 l0 off the lattice: with
    ``dynamic_stabilization_layer`` set the stabilisation has no particle to act on, so even at
    1.2 l0 (every neighbour pair closer than that) the velocity stays the exact field and no
    particle moves; everywhere-DS changes them."""
    out = {}
    for layer in (None, 1.0):
        extra = ["particles.spacing=0.04", "solver.dynamic_stabilization=1.2"]
        if layer is not None:
            extra.append(f"solver.dynamic_stabilization_layer={layer}")
        sim = make_simulation(mpsflow.load_case("taylor_green_2d", extra))
        f = sim.fluid
        pos = sim.pos.copy()
        pos[f] += np.random.default_rng(1).normal(0, 0.05 * 0.04, (int(f.sum()), 2))  # off the lattice
        vel = sim.vel.copy()
        vel[f] = _taylor_green_velocity(pos[f])
        p0 = pos.copy()
        ptr, end, idx = sim._near(pos)
        sim.stabilize(pos, vel, 1e-3, ptr, end, idx, np.zeros(sim.n, bool))
        # the stabilised velocity against the exact field at the (possibly moved) positions
        out[layer] = max(np.abs(vel[f] - _taylor_green_velocity(p0[f])).max(), np.abs(pos - p0).max())
    assert out[1.0] < 1e-12
    assert out[None] > 0.1  # kicks of 0.3 (1.2 l0 - r) / dt between the perturbed neighbours


def test_stabilisation_layer_acts_only_within_its_distance_of_a_wall():
    """Still water at rest, fluid rows moved 0.3 l0 down onto the bottom wall row: the layer
    stabilisation pushes the fluid near the wall apart and leaves the fluid farther than the
    layer distance from every wall and surface particle exactly at rest."""
    l0, layer = 0.02, 2.0
    sim = make_simulation(mpsflow.load_case("hydrostatic_2d", [f"particles.spacing={l0}",
                                                                 f"solver.dynamic_stabilization_layer={layer}"]))
    pos, vel = sim.pos.copy(), sim.vel.copy()
    f = sim.fluid
    pos[f, 1] -= 0.3 * l0
    ptr, end, idx = sim._near(pos)
    surface = np.zeros(sim.n, bool)
    sim.stabilize(pos, vel, 1e-3, ptr, end, idx, surface)
    bound = sim.wall | sim.dummy
    d = np.sqrt(((pos[f][:, None, :] - pos[bound][None, :, :]) ** 2).sum(-1)).min(1)
    moved = np.abs(vel[f]).max(1) > 0
    assert moved[d < 0.75 * l0].all()  # the bottom fluid row, 0.7 l0 above the wall row
    assert not moved[d > (layer + 0.01) * l0].any()


def test_shifting_near_boundary_scales_the_shift_in_the_layer_only():
    """Fluid particle lattice with one particle displaced: the shift of every interior particle
    is the uniform-coefficient shift, and of every particle within re_laplacian of a wall it is
    shifting_near_boundary / shifting of it (the shift is linear in its coefficient below the
    0.2 l0 cap)."""
    l0 = 0.02
    base = ["particles.spacing=0.02", "solver.shifting=0.2"]
    res = {}
    for snb in (None, 0.02):
        extra = base + ([f"solver.shifting_near_boundary={snb}"] if snb is not None else [])
        sim = make_simulation(mpsflow.load_case("hydrostatic_2d", extra))
        pos, vel = sim.pos.copy(), sim.vel.copy()
        f = np.flatnonzero(sim.fluid)
        rng = np.random.default_rng(3)
        pos[f] += rng.normal(0, 0.005 * l0, (f.size, 2))  # small: no interior particle below beta n0
        p0 = pos.copy()
        sim.shift(pos, vel)
        res[snb] = (pos - p0, p0, sim)
    dr_all, p0, sim = res[None]
    dr_lay = res[0.02][0]
    f = sim.fluid
    bound = sim.wall | sim.dummy
    d = np.sqrt(((p0[f][:, None, :] - p0[bound][None, :, :]) ** 2).sum(-1)).min(1)
    top = p0[f, 1] > 0.5 - 5.0 * l0  # the free-surface layer (surface rows and within re_l of them)
    inner = (d > 3.2 * l0) & ~top
    near = d < 3.0 * l0
    assert inner.sum() > 100 and near.sum() > 100
    np.testing.assert_allclose(dr_lay[f][inner], dr_all[f][inner], rtol=0, atol=1e-15)
    np.testing.assert_allclose(dr_lay[f][near], 0.1 * dr_all[f][near], rtol=1e-9, atol=1e-15)


def test_strain_of_a_linear_flow_is_exact_off_the_lattice():
    """``strain`` (tau |S|_F, shifting_strain's measure) of the pure strain u = (a x, -a y) plus a
    rotation w (-y, x) is tau sqrt(2) a at every particle off the free-surface rows, on an
    arrangement 0.1 l0 off the lattice: the renormalised gradient is exact for a linear field and
    the rotation has no symmetric part."""
    l0, a, w, dt = 0.02, 3.0, 5.0, 1e-3
    sim = make_simulation(mpsflow.load_case("hydrostatic_2d", [f"particles.spacing={l0}", "solver.shifting_strain=3.0"]))
    pos = sim.pos.copy()
    f = sim.fluid
    pos[f] += np.random.default_rng(2).normal(0, 0.1 * l0, (int(f.sum()), 2))
    x, y = pos[:, 0] - 0.25, pos[:, 1] - 0.25
    vel = np.c_[a * x - w * y, -a * y + w * x]
    e = sim.strain(pos, vel, dt)
    inner = f & (pos[:, 1] < 0.5 - 4 * l0)
    assert inner.sum() > 400
    np.testing.assert_allclose(e[inner], dt * math.sqrt(2) * a, rtol=1e-9)


def test_neumann_wall_rows_hold_still_water():
    """solver.wall_pressure = "neumann" (wall rows dP/dn = rho0 g.n) with the default equation-of-
    state form: the bottom probe reads rho g H. (Its kernel had lost its weight function, and the
    state form's diagonal pulled the wall pressure to 0.37 rho g H: ninth session.)"""
    case = mpsflow.load_case("hydrostatic_2d", ["particles.spacing=0.02", "time.end=0.4", 'solver.wall_pressure="neumann"',
                                                "output.progress=false", "output.vtu=false", "output.animation=false"])
    sim = make_simulation(case)
    reads = []
    while sim.time < 0.4 - 1e-9:
        sim.step(sim.stable_dt())
        if sim.time > 0.2:
            reads.append(sim.probe_values()["bottom"] / (1000.0 * 9.81 * 0.5))
    reads = np.array(reads)
    print(f"\nneumann wall rows: bottom {reads.mean():.4f} +- {100 * reads.std():.2f}% rho g H (0.2-0.4 s)")
    assert abs(reads.mean() - 1.0) < 0.03
    assert reads.std() < 0.03
