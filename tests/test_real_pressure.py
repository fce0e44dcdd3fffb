"""Real pressure P[n+1] (seed sections 25-26), least-squares form: on still water it must be
the hydrostatic rho g (H - y), like P*."""
import numpy as np

import mpsflow
from mpsflow.runner import make_simulation


def test_least_squares_real_pressure_is_hydrostatic():
    case = mpsflow.load_case("hydrostatic_2d", ["solver.real_pressure=true", "solver.real_pressure_form=least_squares",
                                                "particles.spacing=0.02"])
    sim = make_simulation(case)
    for _ in range(200):
        sim.step(1e-3)
    f = sim.fluid
    y = sim.pos[f, 1]
    A = np.column_stack([-y, np.ones_like(y)])
    rho_g, H = 1000.0 * 9.81, 0.5
    (a, c), *_ = np.linalg.lstsq(A, sim.pressure[f], rcond=None)
    resid = np.std(sim.pressure[f] - (c - a * y)) / (rho_g * H)
    print(f"\nP[n+1] (least squares): slope {a / rho_g:.4f} rho g, zero at {c / a:.4f} m, scatter {100 * resid:.2f}%")
    assert abs(a / rho_g - 1.0) < 0.02
    assert abs(c / a - H) < 0.02
    assert resid < 0.03
    assert not np.allclose(sim.pressure, sim.pressure_temporal)  # it is a different field from P*
    from mpsflow.mps.operators import weighted_average

    bottom = weighted_average(np.array([[0.25, 0.0]]), sim.pos, sim.pressure, sim.probe_re, sim.fluid | sim.wall,
                              sim.period)[0] / (rho_g * H)
    print(f"bottom probe P[n+1] = {bottom:.4f} rho g H")
    assert abs(bottom - 1.0) < 0.02  # the wall particles too (they were left at 0 when anchored at P[n])


def test_least_squares_is_the_default_form():
    assert mpsflow.load_case("hydrostatic_2d", []).solver.real_pressure_form == "least_squares"


def test_least_squares_real_pressure_is_the_taylor_green_pressure():
    """Periodic Taylor-Green vortex (Re = 100): early on, P[n+1] is the analytic
    p = -rho U^2 e^{2bt} (cos 4 pi x + cos 4 pi y)/4 (mean removed) to a few per cent of its peak."""
    from mpsflow.studies.pressure import MIXED
    from mpsflow.validation import taylor_green_pressure_error

    # on the incompressible previous default: the default's sound speed (c = 5.83 U0 here) adds a
    # compressibility error of its own (L1 0.161 for P* and P[n+1] alike at this time; see
    # docs/pressure-study.md, eighth session), which is not the least-squares solve's to test
    case = mpsflow.load_case("taylor_green_2d", MIXED + ["solver.real_pressure=true", "solver.real_pressure_anchor=1e-3",
                                                         "solver.real_pressure_form=least_squares",
                                                         "particles.spacing=0.04"])
    sim = make_simulation(case)
    while sim.time < 0.05:
        sim.step(sim.stable_dt())
    f = sim.fluid

    def l1(p):
        return taylor_green_pressure_error(sim.pos[f], p, sim.time)

    print(f"\nTaylor-Green at t = {sim.time:.3f}: L1 P[n+1] {l1(sim.pressure[f]):.4f}, "
          f"P* {l1(sim.pressure_temporal[f]):.4f} of max |p_e|")
    assert l1(sim.pressure[f]) < 0.15  # measured 0.098 (l0 = 0.04, t = 0.058)
    assert l1(sim.pressure[f]) < 1.1 * l1(sim.pressure_temporal[f])
    assert sim.stats["real_pressure_iterations"][-1] < 200


def test_gradient_rows_sized_by_the_neighbour_count_hold_every_entry():
    """G's rows sized by the particles within re_n (number_density_and_count) instead of the short
    list: every row fits its room, and the matrix is entry for entry the one with the list's room
    (its products the same bits), on a dam break after the flow has disordered the particles."""
    QUIET = {"output.progress": False, "output.animation": False, "output.plot": False, "output.vtu": False}
    sim = make_simulation(mpsflow.load_case("dam_break_2d", QUIET))
    for _ in range(120):
        sim.step(sim.stable_dt())
    pos = sim.pos
    n, cnt = mpsflow.mps.operators.number_density_and_count(pos, *sim._near(pos), sim.re_n, sim.period)
    surface = sim.detect_surface(pos, n)
    _, unknown, m = sim.number_unknowns(surface)
    tight = sim.gradient_matrix(pos, unknown, m, surface, cnt)
    loose = sim.gradient_matrix(pos, unknown, m, surface)
    assert np.all(tight.stop <= tight.start[1:]) and tight.start[-1] < 0.8 * loose.start[-1]
    lens = (tight.stop - tight.start[:-1]).astype(np.int64)
    assert np.array_equal(lens, (loose.stop - loose.start[:-1]).astype(np.int64))
    assert (cnt[sim.fluid] + 1 - lens).min() >= 0
    x = np.random.default_rng(1).standard_normal(m)
    assert np.array_equal(tight @ x, loose @ x)
    y = np.random.default_rng(2).standard_normal((int(sim.fluid.sum()), sim.dim))
    assert np.array_equal(tight.rmatvec(y), loose.rmatvec(y))
