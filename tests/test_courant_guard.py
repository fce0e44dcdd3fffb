"""The Courant blow-up guard stops a run, or counts and goes on where the case asks for that."""
import pytest

import mpsflow
from mpsflow.errors import SimulationError

BASE = ["output.progress=false", "output.animation=false", "output.vtu=false", "output.plot=false",
        "particles.spacing=0.00584", "time.end=0.06", "time.courant_limit=0.02"]


def test_courant_limit_stops_the_run():
    with pytest.raises(SimulationError, match="Courant number .* above the limit 0.02"):
        mpsflow.run(mpsflow.load_case("dam_break_2d", BASE))


def test_courant_limit_can_warn_and_count():
    res = mpsflow.run(mpsflow.load_case("dam_break_2d", BASE + ['time.on_courant="warn"']))
    assert res.summary["courant_exceeded"] > 0
    assert res.summary["max_courant"] > 0.02
    assert res.summary["simulated_time"] == pytest.approx(0.06)


def test_a_breakdown_of_the_pressure_solve_is_a_simulation_error(monkeypatch):
    """A blown-up run can leave eq 41's matrix indefinite: CG then divides by zero (p.Ap = 0).
    That must reach the user as the solver's one-line error, not a bare ZeroDivisionError."""
    import numpy as np
    import scipy.sparse as sp

    from mpsflow.mps import ppe

    A = sp.csr_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))  # singular: p = (1, -1) has p.Ap = 0
    with pytest.raises(ZeroDivisionError):
        ppe.solve_spd(A, np.array([0, 3]), np.array([1.0, -1.0]), np.zeros(2), 1e-8, 10, "jacobi")

    from mpsflow.mps import solver as S
    from mpsflow.runner import make_simulation

    sim = make_simulation(mpsflow.load_case("dam_break_2d", BASE))
    real = S.solve_spd

    def broken(A, diag_pos, b, x0, *a, **k):
        # eq 41's pattern with every value zero: p.Ap = 0. The pattern is kept so that the
        # diagonal at diag_pos exists; an empty matrix made the compiled solver read past its
        # data, which gave nan on CI's machine instead of the division by zero.
        Z = A.copy()
        Z.data[:] = 0.0
        return real(Z, diag_pos, b, x0, *a, **k)

    monkeypatch.setattr(S, "solve_spd", broken)
    with pytest.raises(SimulationError, match="pressure solve broke down"):
        sim.step(sim.stable_dt())
