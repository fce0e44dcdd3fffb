"""solver.scheme: the family of defaults the [solver] keys take. "auto" gives the confined
family to a fluid that fills a tank periodic along every axis (no free surface, no wall) and the
free-surface family otherwise; a key the case sets wins over the family. On the confined
family's flow, the periodic Taylor-Green vortex, the default pressure P[n+1] must converge to
the analytic one (issue 3)."""
import pytest

import mpsflow
from mpsflow.case import CONFINED_SCHEME, Solver
from mpsflow.runner import make_simulation
from mpsflow.validation import taylor_green_pressure_error


def test_auto_scheme_follows_the_free_surface():
    assert mpsflow.load_case("taylor_green_2d").solver.scheme == "confined"
    for name in ("dam_break_2d", "hydrostatic_2d", "dam_break_lobovsky_2d", "dam_break_3d"):
        assert mpsflow.load_case(name).solver.scheme == "free_surface", name
    # a fluid filling a box with walls keeps the free-surface family (the confined one blew up
    # there, case.Solver.scheme); so does a periodic box the fluid does not fill
    full = mpsflow.load_case("hydrostatic_2d", ["tank.max=[0.5, 0.5]", "tank.open_top=false"])
    assert full.solver.scheme == "free_surface"
    channel = mpsflow.load_case("taylor_green_2d", ["tank.periodic=[true, false]"])
    assert channel.solver.scheme == "free_surface"
    half = mpsflow.load_case("taylor_green_2d", ["fluid.block=[{min = [0.0, 0.0], max = [1.0, 0.5]}]"])
    assert half.solver.scheme == "free_surface"


def test_confined_family_fills_only_the_unset_keys():
    tg = mpsflow.load_case("taylor_green_2d", ["solver.shifting=0.1"]).solver
    assert tg.shifting == 0.1  # the case's own value wins
    assert tg.surface_threshold == 0.5  # set by the case file
    for key, value in CONFINED_SCHEME.items():
        if key != "shifting":
            assert getattr(tg, key) == value, key
    free = mpsflow.load_case("taylor_green_2d", ['solver.scheme="free_surface"']).solver
    for key in CONFINED_SCHEME:
        assert getattr(free, key) == Solver.model_fields[key].default, key
    with pytest.raises(mpsflow.CaseError, match="solver.scheme"):
        mpsflow.load_case("taylor_green_2d", ['solver.scheme="smooth"'])


def _taylor_green_l1(l0):
    case = mpsflow.load_case("taylor_green_2d", [f"particles.spacing={l0}", "output.progress=false"])
    sim = make_simulation(case)
    while sim.time < 0.3 - 1e-12:
        sim.step(min(sim.stable_dt(), 0.3 - sim.time))
    f = sim.fluid
    return (taylor_green_pressure_error(sim.pos[f], sim.pressure[f], sim.time),
            taylor_green_pressure_error(sim.pos[f], sim.pressure_temporal[f], sim.time))


def test_default_taylor_green_pressure_converges():
    """The default on the periodic vortex at t = 0.3, l0 0.05 and 0.025: P[n+1]'s L1 error against
    the analytic pressure is a few per cent of its peak and falls with l0 (the study's t = 1 run
    reads 0.0202 / 0.0142 / 0.0092 at l0 0.04 / 0.02 / 0.01)."""
    coarse, coarse_star = _taylor_green_l1(0.05)
    fine, fine_star = _taylor_green_l1(0.025)
    print(f"\nTaylor-Green t = 0.3: L1 P[n+1] {coarse:.4f} -> {fine:.4f}, P* {coarse_star:.4f} -> {fine_star:.4f}")
    assert coarse < 0.05
    assert fine < 0.8 * coarse
    assert fine < 1.05 * fine_star  # the real pressure is no worse than P*
