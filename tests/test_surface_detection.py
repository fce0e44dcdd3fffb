"""Free-surface detection at a wall: a submerged wall particle is not a free surface.

The inner-layer wall particle's number density has one fluid row of weight in it; when the fluid
stands off the wall by a tenth of l0 (as it does in a dam-break corner, held off by the wall
pressure and the dynamic stabilisation) n* falls under beta n0 = 0.97 n0 and the n* criterion
makes the whole wet bottom a P = 0 (Dirichlet) boundary. The neighbour-count test on the wall
particles ("count_wall") keeps them unknowns and leaves the fluid's flags as they were.
"""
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
