"""mpsflow: free-surface flows and thin elastic bodies by particle methods.

Python API::

    import mpsflow
    case = mpsflow.load_case("dam_break_2d", ["time.end=0.3"])
    result = mpsflow.run(case, "runs/my_dam_break")
    result.probes["front"], result.pos, result.pressure
"""
import os

# How GNU OpenMP threads (numba's "omp" threading layer, used by every prange) wait at a parallel
# region's barrier, unless the user chose (OMP_WAIT_POLICY or GOMP_SPINCOUNT). Measured on the
# 2-core VM, 2026-12-12 (docs/performance.md, "Thread wait policy"):
# - both cores free: a bounded spin (GOMP_SPINCOUNT=100000, then sleep) against sleeping at once
#   (OMP_WAIT_POLICY=passive): WCSPH dam break 2.2-3.0 against 1.0 M particle-steps/s,
#   cloth_hanging 8.1-10 against 11-19 ms per step;
# - another process holding a core: the bounded spin costs 2x (cloth 35-39 against 18 ms per step),
#   libgomp's unbounded active spin 40x. On a shared machine set OMP_WAIT_POLICY=passive.
# Effective because no OpenMP region has run when the package is imported.
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["GOMP_SPINCOUNT"] = "100000"

from .case import Case, list_cases, load_case  # noqa: E402
from .errors import CaseError, SimulationError  # noqa: E402
from .runner import Result, run  # noqa: E402

__all__ = ["Case", "CaseError", "Result", "SimulationError", "list_cases", "load_case", "run"]
__version__ = "0.1.0"
