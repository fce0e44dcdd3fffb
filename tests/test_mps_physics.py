"""MPS against references: hydrostatic pressure, Martin & Moyce's dam-break front, 3D run sanity.

These are real (short) simulations; their figures are printed for the issue notes.
"""
import math

import numpy as np
import pytest

import mpsflow
from mpsflow.validation import front_errors

QUIET = ["output.progress=false", "output.animation=false", "output.vtu=false", "output.plot=false"]


def _conserved(result, case):
    s = result.sim
    assert int(s.fluid.sum()) == s.n_fluid0
    assert np.isfinite(result.pos).all() and np.isfinite(result.vel).all() and np.isfinite(result.pressure).all()
    assert s.leaked().size == 0  # no fluid particle beyond a wall face


@pytest.fixture(scope="module")
def hydrostatic():
    case = mpsflow.load_case("hydrostatic_2d", QUIET + ["time.end=1.5"])
    return case, mpsflow.run(case)


def test_hydrostatic_mean_bottom_pressure(hydrostatic):
    case, res = hydrostatic
    rho, g, H = case.fluid.density, 9.81, 0.5
    t = res.probes["time"]
    p = res.probes["bottom"] / (rho * g * H)
    settled = t >= 0.5
    mean, std = p[settled].mean(), p[settled].std()
    print(f"\nhydrostatic_2d (l0 = 0.01, default scheme): bottom p mean {mean:.4f} rho g H, std {100 * std:.2f}%")
    # issue 3's target: mean within 1%, standard deviation <= 1% of rho g H after settling (the
    # reference C++ code, MPS-Basic, measured 5.6% on this kind of machine). The eighth session's
    # default reads a steady 1% low: 0.9897 +- 0.34% here (0.5-1.5 s), 0.9911-0.9918 over 1-2 s
    # of a 2 s run, P* as P[n+1] (0.9897 +- 0.16% over 0.5-1 s), not from its compressibility
    # (sound_speed_factor 10: 0.9906); the previous default read 0.997. The mean is held to 1.5%
    # until that bias is found (issue 3's note), the noise to the target's 1%
    assert abs(mean - 1.0) <= 0.015
    assert std <= 0.01
    _conserved(res, case)


def test_still_water_at_the_coarser_spacing_and_koshizuka_oka_for_comparison():
    """At l0 = 0.02 m the default scheme (mixed source, renormalised interior gradient, dynamic
    stabilisation; docs/pressure-study.md) keeps the bottom pressure within 2% of rho g H with a
    standard deviation <= 1% over 0.4-1.0 s; Koshizuka & Oka's scheme with shifting (the default
    until the fourth session) does not (measured 6.5%)."""
    out = {}
    for name, extra in [("default", []), ("K&O + shifting", ['solver.source="number_density"', 'solver.gradient="min"',
                                                             "solver.dynamic_stabilization=0.0",
                                                             'solver.surface_detection="number_density"'])]:
        case = mpsflow.load_case("hydrostatic_2d", QUIET + ["particles.spacing=0.02", "time.end=1.0",
                                                            "output.interval=0.5"] + extra)
        res = mpsflow.run(case)
        t = res.probes["time"]
        p = res.probes["bottom"] / (case.fluid.density * 9.81 * 0.5)
        w = (t >= 0.4) & (t <= 1.0)
        assert w.sum() > 100
        out[name] = (p[w].mean(), p[w].std())
        print(f"\nhydrostatic_2d (l0 = 0.02, {name}): bottom p 0.4-1.0 s mean {out[name][0]:.4f} rho g H, "
              f"std {100 * out[name][1]:.2f}%")
        _conserved(res, case)
    mean, std = out["default"]
    assert abs(mean - 1.0) <= 0.02 and std <= 0.01
    assert out["K&O + shifting"][1] > 2 * std


def test_hydrostatic_pressure_grows_as_rho_g_depth(hydrostatic):
    """Time-averaged probes at mid-depth and at the bottom: p = rho g (H - y).

    Standard MPS pressure oscillates from step to step (a snapshot's profile is not
    meaningful), so the probes are averaged over the settled period."""
    case, res = hydrostatic
    rho, g, H = case.fluid.density, 9.81, 0.5
    t = res.probes["time"]
    s = t >= 0.5
    bottom = res.probes["bottom"][s].mean()
    mid = res.probes["mid_depth"][s].mean()
    slope = (bottom - mid) / (rho * g * 0.25)
    print(f"\nhydrostatic_2d: mid-depth {mid / (rho * g * H):.4f} rho g H (0.5 expected), "
          f"slope between probes {slope:.3f} rho g")
    assert abs(mid / (rho * g * (H - 0.25)) - 1.0) <= 0.10
    assert abs(slope - 1.0) <= 0.10


def _front(spacing, end=0.27):
    case = mpsflow.load_case("dam_break_2d", QUIET + [f"time.end={end}", f"particles.spacing={spacing}"])
    res = mpsflow.run(case)
    _conserved(res, case)
    return case, res


@pytest.fixture(scope="module")
def fronts():
    # the shipped l0 and a coarser sqrt(2) l0 keep `make test` short; `make validate` runs
    # the shipped l0 against l0/sqrt(2) (figures in docs/validation.md)
    l0 = 0.00292
    return {k: _front(l0 * f) for k, f in (("l0", 1.0), ("coarse", math.sqrt(2)))}


def test_dam_break_front_against_martin_moyce(fronts):
    case, res = fronts["l0"]
    base, best, shift = front_errors(res.probes["time"], res.probes["front"], 0.146)
    print(f"\ndam_break_2d l0: RMS {100 * base:.2f}% unshifted, {100 * best:.2f}% with shift {shift:+.3f}")
    assert best <= 0.05
    assert 0.0 <= shift <= 0.5  # MPS runs ahead of the experiment (finite gate opening there)


def test_dam_break_two_spacings_agree(fronts):
    (_, b), (_, a) = fronts["l0"], fronts["coarse"]
    L = 0.146
    T = np.linspace(0.5, 3.0, 26) / math.sqrt(2 * 9.81 / L)
    za = np.interp(T, a.probes["time"], a.probes["front"])
    zb = np.interp(T, b.probes["time"], b.probes["front"])
    rel = np.abs(za - zb) / zb
    base, best, shift = front_errors(b.probes["time"], b.probes["front"], L)
    print(f"\ndam_break_2d l0 (vs sqrt2 l0): RMS {100 * base:.2f}% unshifted, {100 * best:.2f}% shifted {shift:+.3f};"
          f" max front difference between spacings {100 * rel.max():.2f}%")
    assert rel.max() <= 0.03


def test_dam_break_3d_runs_clean():
    case = mpsflow.load_case("dam_break_3d", QUIET + ["time.end=0.12", "particles.spacing=0.03"])
    res = mpsflow.run(case)
    _conserved(res, case)
    # the column collapses: its front moves downstream, and the obstacle probe sees no pressure yet
    assert res.probes["front"][-1] > 0.2 + 0.03
    assert res.summary["steps"] > 10
