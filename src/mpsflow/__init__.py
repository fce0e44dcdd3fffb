"""mpsflow: free-surface flows and thin elastic bodies by particle methods.

Python API::

    import mpsflow
    case = mpsflow.load_case("dam_break_2d", ["time.end=0.3"])
    result = mpsflow.run(case, "runs/my_dam_break")
    result.probes["front"], result.pos, result.pressure
"""
import os

# The compiled kernels (neighbour search, MPS operators, SPH passes, shells) use numba prange.
# GNU OpenMP (numba's "omp" threading layer) spins at every parallel-region barrier by default;
# when the partner thread is descheduled (cores shared with other processes) each region then
# waits a scheduler time slice (cloth_hanging, 2 025 vertices, 2 threads: 250 ms instead of
# 7-11 ms per step). Passive waiting unless the user chose a policy; it takes effect because
# no OpenMP region has run when the package is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

from .case import Case, list_cases, load_case  # noqa: E402
from .errors import CaseError, SimulationError  # noqa: E402
from .runner import Result, run  # noqa: E402

__all__ = ["Case", "CaseError", "Result", "SimulationError", "list_cases", "load_case", "run"]
__version__ = "0.1.0"
