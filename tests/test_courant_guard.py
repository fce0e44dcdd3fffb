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
