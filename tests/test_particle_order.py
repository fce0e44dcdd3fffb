"""Renumbering the fluid in cell order (solver.sort_every): the same physics, neighbours close in
memory, frames in particle-number order, and no per-particle array left behind."""
import numpy as np
import pytest

import mpsflow
from mpsflow.runner import make_simulation

SMALL = {"output.progress": False, "output.animation": False, "output.vtu": False, "output.plot": False,
         "particles.spacing": 0.006}
METHODS = {"mps": {}, "wcsph": {"solver.method": "wcsph"}}


def _sim(method, sort_every, **extra):
    return make_simulation(mpsflow.load_case("dam_break_2d", {**SMALL, **METHODS[method],
                                                              "solver.sort_every": sort_every, **extra}))


def _run(sim, steps):
    for _ in range(steps):
        sim.step(sim.stable_dt())
    return sim


def _median_gap(sim):
    """The median index distance |i - j| over the fluid's neighbour pairs (within the search's radius)."""
    nl = sim.nlist
    if hasattr(nl, "nbr"):  # the fixed-row list of WCSPH
        rows = np.repeat(np.arange(sim.n), nl.cnt)
        cols = np.concatenate([nl.nbr[i, :c] for i, c in enumerate(nl.cnt)])
    else:
        ptr = nl.ptr.astype(np.int64)
        rows, cols = np.repeat(np.arange(sim.n), np.diff(ptr)), nl.idx.astype(np.int64)
    both = sim.fluid[rows] & sim.fluid[cols]
    return float(np.median(np.abs(rows - cols)[both]))


def _shuffle(sim, seed):
    """Number the fluid at random among its slots (the limit of a long, mixing run)."""
    slots = np.flatnonzero(sim.fluid)
    perm = np.arange(sim.n)
    perm[slots] = np.random.default_rng(seed).permutation(slots)
    sim.renumber(perm)  # counted as a sort: frames by particle number from here on
    return sim


def test_a_renumbering_that_moves_a_wall_is_refused():
    """renumber keeps the kinds in place: a permutation that swaps a fluid and a wall particle, or is
    not a permutation, is refused with a message naming perm, and the state is left as it was."""
    sim = _sim("mps", 0)
    pos = sim.pos.copy()
    perm = np.arange(sim.n)
    f, w = np.flatnonzero(sim.fluid)[0], np.flatnonzero(sim.wall)[0]
    perm[[f, w]] = perm[[w, f]]
    for bad in (perm, np.zeros(sim.n, np.int64), np.arange(sim.n - 1)):
        with pytest.raises(ValueError, match="perm"):
            sim.renumber(bad)
    assert sim.sorts == 0 and np.array_equal(sim.pos, pos)


@pytest.mark.parametrize("method", ["mps", "wcsph"])
def test_renumbering_changes_no_physics(method):
    """The same dam break numbered as built and never sorted, and numbered at random then sorted
    every 10 steps: the frames (written by particle number) agree to rounding. MPS to its solvers'
    tolerances (CG sums in another order), WCSPH (explicit) to a few ulps."""
    steps = 35 if method == "mps" else 120
    a = _run(_sim(method, 0), steps)
    b = _shuffle(_sim(method, 10), 5)
    shuffled = b.ids.copy()
    _run(b, steps)
    assert a.sorts == 0 and b.sorts == 1 + (steps - 1) // 10  # the shuffle, then before steps 10, 20, ...
    assert not np.array_equal(b.ids, shuffled)  # the state really was renumbered
    fa, fb = a.frame(), b.frame()
    assert np.array_equal(fb["point_data"]["id"], np.arange(b.n))
    assert np.array_equal(fb["point_data"]["kind"], fa["point_data"]["kind"])
    tol_x, tol_p = (1e-6, 1e-5) if method == "mps" else (1e-10, 1e-10)
    assert np.abs(fa["points"] - a.pos[0]).max() > 0
    assert np.abs(fa["points"] - fb["points"]).max() <= tol_x * a.l0
    p, q = fa["point_data"]["pressure"], fb["point_data"]["pressure"]
    assert np.abs(p - q).max() <= tol_p * np.ptp(p)
    assert np.abs(fa["point_data"]["velocity"] - fb["point_data"]["velocity"]).max() <= \
        tol_p * np.abs(fa["point_data"]["velocity"]).max()


@pytest.mark.parametrize("method", ["mps", "wcsph"])
def test_sorting_brings_neighbours_together(method):
    """A fluid numbered at random (the limit of a long, mixing run) has its neighbours spread over
    the whole array; one sort brings them back within a few lattice columns."""
    sim = _sim(method, 0)
    lattice = _median_gap(sim)
    shuffled = _median_gap(_shuffle(sim, 3))
    assert shuffled > 0.25 * sim.fluid.sum()  # about a third for a random order
    sim.sort_particles()
    assert _median_gap(sim) <= lattice < 0.2 * shuffled
    _run(sim, 3)  # and the renumbered state steps on
    assert sim.check() is None


@pytest.mark.parametrize("method,extra", [("mps", {}), ("mps", {"solver.real_pressure": False}),
                                          ("mps", {"solver.shifting": 0.01}), ("wcsph", {})])
def test_every_per_particle_array_is_renumbered(method, extra):
    """Each array of the state with one entry per particle is either renumbered (particle_fields) or
    the same for every fluid particle (the kinds), so that renumbering the fluid leaves it valid."""
    sim = _run(_sim(method, 4, **extra), 9)
    assert sim.sorts == 2
    left = []
    for name, a in vars(sim).items():
        if isinstance(a, np.ndarray) and a.shape[:1] == (sim.n,) and name not in sim.particle_fields:
            f = a[sim.fluid]
            if not (f == f[:1]).all():
                left.append(name)
    assert left == []
