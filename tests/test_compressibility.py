"""The equation-of-state compressibility form (solver.compressibility_form = "state") and its
opt-in start and damping options (docs/pressure-study.md, sixth session)."""
import numpy as np
import pytest

import mpsflow
from mpsflow.errors import CaseError
from mpsflow.runner import make_simulation
from mpsflow.studies.pressure import MIXED

# the state form's pieces one at a time, on the previous default (MIXED: absorbing form,
# shifting 0.02, ...) and reading P* (real_pressure off); the default scheme as a whole is
# tested at the end
STATE = MIXED + ["solver.real_pressure=false", "particles.spacing=0.02", "solver.compressibility=3e-6", "solver.compressibility_form=state",
         "solver.mixed_relaxation=0", "solver.surface_detection=count"]
RHO_G_H = 1000.0 * 9.81 * 0.5


def _bottom(sim):
    from mpsflow.mps.operators import weighted_average

    return weighted_average(np.array([[0.25, 0.0]]), sim.pos, sim.pressure, sim.probe_re, sim.fluid | sim.wall,
                            sim.period)[0] / RHO_G_H


def test_rest_start_is_hydrostatic_where_the_incompressible_start_is_not():
    """The first incompressible solve of the divergence source reads ~0.90 rho g H at the bottom
    of the still tank; the "rest" start's least-squares pressure holds the column (within 2%)."""
    out = {}
    for start in ("incompressible", "rest"):
        sim = make_simulation(mpsflow.load_case("hydrostatic_2d", STATE + [f"solver.compressibility_start={start}"]))
        sim.step(1e-3)
        out[start] = _bottom(sim)
    print(f"\nbottom after the first step: {out}")
    assert abs(out["rest"] - 1.0) < 0.02
    assert out["incompressible"] < 0.95


def test_rest_start_keeps_still_water_still():
    sim = make_simulation(mpsflow.load_case("hydrostatic_2d", STATE + ["solver.compressibility_start=rest"]))
    p = []
    for _ in range(300):
        sim.step(1e-3)
        p.append(_bottom(sim))
    p = np.array(p[100:])
    print(f"\nbottom 0.1-0.3 s: {p.mean():.4f} +- {100 * p.std():.2f}%")
    assert abs(p.mean() - 1.0) < 0.02 and p.std() < 0.02


def test_bulk_viscosity_damps_the_tank_mode():
    """From the incompressible start the still tank rings at c / 4H (9 Hz); a bulk viscosity damps
    it (implicitly: the same dt), and with mu_b = 0 the elastic pressure is the pressure."""
    std = {}
    for mu in (0.0, 2000.0):
        sim = make_simulation(mpsflow.load_case("hydrostatic_2d", STATE + [f"solver.bulk_viscosity={mu}"]))
        p = []
        for _ in range(250):
            sim.step(1e-3)
            p.append(_bottom(sim))
        std[mu] = np.std(p[100:])
        if mu == 0.0:
            assert np.array_equal(sim.pressure_elastic, sim.pressure)
        else:
            assert sim.compressibility(1e-3) < 3e-6 / 5
    print(f"\nbottom std 0.1-0.25 s: {std}")
    assert std[2000.0] < 0.7 * std[0.0]


def test_stabilisation_before_the_pressure_equation_keeps_still_water():
    sim = make_simulation(mpsflow.load_case("hydrostatic_2d", STATE + ["solver.compressibility_start=rest",
                                                                       "solver.dynamic_stabilization_stage=before_ppe"]))
    p = []
    for _ in range(300):
        sim.step(1e-3)
        p.append(_bottom(sim))
    assert sim.stats["ds_pairs"] > 0
    assert abs(np.mean(p[100:]) - 1.0) < 0.02 and np.std(p[100:]) < 0.02


def test_options_are_validated():
    for bad in ["solver.compressibility_start=later", "solver.bulk_viscosity=-1",
                "solver.dynamic_stabilization_stage=never", "solver.surface_onset=later"]:
        with pytest.raises(CaseError):
            mpsflow.load_case("hydrostatic_2d", [bad])


def test_default_scheme_keeps_the_still_column_in_place():
    """The default scheme (damped equation of state at the tank's sound speed, real pressure
    P[n+1]) in still water (l0 = 0.02, 0.5 s): no particle deeper than 4 l0 is ever flagged free
    surface (P = 0 inside the water), the column neither rises nor sinks (mean fluid height
    within 0.5% of the start; with shifting, the seventh session measured +2.3% in 2 s at
    l0 = 0.01) and the bottom pressure is rho g H within the wall layer's 3%, std under 1%."""
    sim = make_simulation(mpsflow.load_case("hydrostatic_2d", ["output.progress=false", "particles.spacing=0.02"]))
    assert sim.case.solver.real_pressure and sim.case.solver.compressibility == "sound_speed"
    deep = sim._carries_pressure & (sim.pos[:, 1] < 0.5 - 4 * sim.l0)
    y0 = sim.pos[sim.fluid, 1].mean()
    p, flagged = [], 0
    for _ in range(500):
        sim.step(1e-3)
        flagged += int((sim.free_surface & deep[sim.ids]).sum())  # deep by particle number (sort_every)
        p.append(_bottom(sim))
    p = np.array(p[200:])
    dy = sim.pos[sim.fluid, 1].mean() / y0 - 1.0
    print(f"\ndefault still water 0.2-0.5 s: {p.mean():.4f} +- {100 * p.std():.2f}%, "
          f"mean height {100 * dy:+.2f}%, deep flags {flagged}")
    assert flagged == 0
    assert abs(dy) < 0.005
    assert abs(p.mean() - 1.0) < 0.03 and p.std() < 0.01


def test_sound_speed_rule_scales_with_the_tank():
    """compressibility = bulk_viscosity = "sound_speed": c = 5.83 sqrt(g H) (10 m/s in Lobovsky's
    0.3 m tank, the measured Lobovsky setting alpha 1e-5, mu_b 100 Pa s at l0 0.006), alpha =
    1/(rho0 c^2), mu_b = 1.67 rho0 c l0; without gravity the initial speed sets c."""
    sim = make_simulation(mpsflow.load_case("dam_break_lobovsky_2d", ["particles.spacing=0.006"]))
    c = 5.83 * np.sqrt(9.81 * 0.3)
    assert sim.sound_speed == pytest.approx(c, rel=1e-12)
    assert sim.alpha == pytest.approx(1.0 / (1000.0 * c * c), rel=1e-12)
    assert sim.mu_b == pytest.approx(1.67 * 1000.0 * c * 0.006, rel=1e-12)
    assert sim.alpha == pytest.approx(1e-5, rel=1e-3) and sim.mu_b == pytest.approx(100.0, rel=3e-3)
    tg = make_simulation(mpsflow.load_case("taylor_green_2d", ["particles.spacing=0.05", 'solver.scheme="free_surface"']))
    umax = np.sqrt((tg.vel[tg.fluid] ** 2).sum(1)).max()
    assert tg.sound_speed == pytest.approx(5.83 * umax, rel=1e-12)
    fixed = make_simulation(mpsflow.load_case("hydrostatic_2d", ["particles.spacing=0.05", "solver.compressibility=4e-6",
                                                                  "solver.bulk_viscosity=50"]))
    assert (fixed.alpha, fixed.mu_b) == (4e-6, 50.0) and fixed.sound_speed == pytest.approx(1 / np.sqrt(4e-3))


def test_sound_speed_rule_needs_a_speed():
    case = mpsflow.load_case("hydrostatic_2d", ["particles.spacing=0.05", "physics.gravity=[0.0, 0.0]"])
    with pytest.raises(CaseError, match="solver.compressibility"):
        make_simulation(case)
    for bad in ["solver.compressibility=-1e-6", "solver.bulk_viscosity=inf", 'solver.compressibility="fast"']:
        with pytest.raises(CaseError, match=bad.split("=")[0]):
            mpsflow.load_case("hydrostatic_2d", [bad])
