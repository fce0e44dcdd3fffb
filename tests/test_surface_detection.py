"""Free-surface detection at a wall: a submerged wall particle is not a free surface.

The inner-layer wall particle's number density has one fluid row of weight in it; when the fluid
stands off the wall by a tenth of l0 (as it does in a dam-break corner, held off by the wall
pressure and the dynamic stabilisation) n* falls under beta n0 = 0.97 n0 and the n* criterion
makes the whole wet bottom a P = 0 (Dirichlet) boundary. The neighbour-count test on the wall
particles ("count_wall") keeps them unknowns and leaves the fluid's flags as they were.
"""
import numpy as np
import pytest

import mpsflow
from mpsflow.mps import operators as op
from mpsflow.runner import make_simulation


def _flags(criterion, lift):
    case = mpsflow.load_case("hydrostatic_2d", ["output.progress=false", "particles.spacing=0.02",
                                                f'solver.surface_detection="{criterion}"'])
    sim = make_simulation(case)
    pos = sim.pos.copy()
    pos[sim.fluid, 1] += lift * sim.l0  # the whole fluid lifted off the bottom by lift l0
    sim.nlist.update(pos)
    n = op.number_density(pos, *sim.nlist.full, sim.re_n, sim.period)
    surface = sim.detect_surface(pos, n)
    x, y = pos[:, 0], pos[:, 1]
    lo, hi = case.tank.min[0], case.tank.max[0]
    wet_bottom = sim.wall & (y < 0) & (y > -sim.l0) & (x > lo + 3 * sim.l0) & (x < hi - 3 * sim.l0)
    assert wet_bottom.sum() > 10
    return int((surface & wet_bottom).sum()), int(wet_bottom.sum()), surface[sim.fluid]


def test_wall_particles_under_the_fluid_stay_unknowns():
    assert _flags("number_density", 0.0)[0] == 0  # on the lattice neither criterion flags them
    flagged, total, fluid_nd = _flags("number_density", 0.1)
    assert flagged == total  # n* alone: a 0.1 l0 stand-off turns the whole wet bottom into P = 0
    flagged, total, fluid_cw = _flags("count_wall", 0.1)
    assert flagged == 0
    assert (fluid_nd == fluid_cw).all()  # the fluid's own flags are unchanged


@pytest.mark.parametrize("lift", [0.2, 0.3])
def test_count_wall_holds_for_a_wider_gap(lift):
    assert _flags("count_wall", lift)[0] == 0


def _onset(onset, move):
    """Flags after one step of the still tank (l0 = 0.02, count test) with ``move(sim, pos)`` applied
    to the positions first; returns (sim, pos, surface)."""
    case = mpsflow.load_case("hydrostatic_2d", ["output.progress=false", "particles.spacing=0.02",
                                                'solver.surface_detection="count"',
                                                f'solver.surface_onset="{onset}"'])
    sim = make_simulation(case)
    sim.step(1e-3)
    pos = sim.pos.copy()
    move(sim, pos)
    sim.nlist.update(pos)
    n = op.number_density(pos, *sim.nlist.full, sim.re_n, sim.period)
    return sim, pos, sim.detect_surface(pos, n)


def _vacancy(sim, pos):
    """Two neighbours of the bottom-row particle at the centre taken away (a one-step vacancy:
    the neighbour on its left at l0 and the one two l0 to its right), parked above the tank."""
    f = sim.fluid
    i = int(np.argmin(np.where(f, (pos[:, 0] - 0.25) ** 2 + pos[:, 1] ** 2, np.inf)))
    for dx in (-1.0, 2.0):
        j = int(np.argmin(np.where(f, ((pos - pos[i] - [dx * sim.l0, 0.0]) ** 2).sum(1), np.inf)))
        pos[j] = [0.05 + 0.04 * dx, 0.59]
    sim._test_i = i


@pytest.mark.parametrize("onset", ["adjacent", "adjacent_or_zero"])
def test_adjacent_onset_ignores_a_vacancy_deep_in_the_water(onset):
    """A bottom-row particle beside a one-step vacancy meets the count test (n* = 0.82 n0, 10 of 12
    neighbours); the free surface is 0.5 m above it, so "adjacent" keeps it an unknown. Elsewhere
    (away from the vacancy and the parked particles) the flags are those of the test alone."""
    sim, pos, s_any = _onset("anywhere", _vacancy)
    i = sim._test_i
    assert s_any[i]
    sim2, pos2, s_adj = _onset(onset, _vacancy)
    assert not s_adj[i]
    hole = ((pos - pos[i]) ** 2).sum(1) < (3 * sim.l0) ** 2  # the particle and the rest of the vacancy's rim
    assert s_adj[hole & sim._carries_pressure].sum() == 0
    away = (pos[:, 1] < 0.55) & ~hole
    assert (s_any[away] == s_adj[away]).all()
    assert s_adj[sim.fluid & (pos[:, 1] > 0.48) & away].all()  # the top row is still the surface


def test_adjacent_onset_follows_a_falling_surface():
    """The top row lifted by 0.9 l0 (the surface moving at the Courant limit): the row under it,
    next to the last step's surface, becomes surface under "adjacent" as under the test alone."""
    def lift(sim, pos):
        top = sim.fluid & sim.free_surface & (pos[:, 1] > 0.45)
        assert top.sum() > 10
        pos[top, 1] += 0.9 * sim.l0
        sim._test_second = sim.fluid & ~top & (pos[:, 1] > 0.46) & (pos[:, 0] > 0.05) & (pos[:, 0] < 0.45)
    sim, _, s_any = _onset("anywhere", lift)
    sim2, _, s_adj = _onset("adjacent", lift)
    second = sim._test_second
    assert second.sum() > 10
    assert s_any[second].all() and s_adj[second].all()
    assert (s_any == s_adj).all()


def test_adjacent_or_zero_lets_a_void_open_where_the_pressure_is_zero():
    """The same vacancy where the last step's pressure fell to zero (a tensile region, P >= 0
    enforced): the water may part there, so "adjacent_or_zero" flags the particle again."""
    def zero_then_vacancy(sim, pos):
        _vacancy(sim, pos)
        near = ((pos - pos[sim._test_i]) ** 2).sum(1) < (3 * sim.l0) ** 2
        sim.pressure[near & sim._carries_pressure] = 0.0
    sim, _, s_zero = _onset("adjacent_or_zero", zero_then_vacancy)
    assert s_zero[sim._test_i]
    sim2, _, s_adj = _onset("adjacent", zero_then_vacancy)
    assert not s_adj[sim2._test_i]
