"""mpsflow: free-surface flows and thin elastic bodies by particle methods.

Python API::

    import mpsflow
    case = mpsflow.load_case("dam_break_2d", ["time.end=0.3"])
    result = mpsflow.run(case, "runs/my_dam_break")
    result.probes["front"], result.pos, result.pressure
"""
from .case import Case, list_cases, load_case
from .errors import CaseError, SimulationError
from .runner import Result, run

__all__ = ["Case", "CaseError", "Result", "SimulationError", "list_cases", "load_case", "run"]
__version__ = "0.1.0"
