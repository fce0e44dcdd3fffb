"""``mpsflow warmup``: compile the kernels of a run into numba's on-disk cache now, so that the
first real run starts stepping at once instead of spending its first 40-60 s compiling.

The kernels are compiled lazily (``cache=True``): the first call of each kernel with new argument
types compiles it and writes it to ``__pycache__`` beside the source (or ``NUMBA_CACHE_DIR``), and
every later process loads it from there in milliseconds. ``make`` runs this once after the install
(for the seed's case), as one builds a compiled extension at install time; on a cluster or in a
container image, run it where the package is installed. The warm-up runs a few steps of a small
case per method in memory and writes nothing else.
"""
from __future__ import annotations

import time

# (label, case, overrides, steps): enough steps for every kernel of the run's path to be called
# (the real pressure's divergence first runs on the second step, the state form's pressure update
# after the first); 3D and the shells are their own kernels' specialisations
WARMUPS = {
    "mps": [("MPS 2D (dam_break_2d)", "dam_break_2d", {}, 6)],
    "mps3d": [("MPS 3D (dam_break_3d, coarse)", "dam_break_3d", {"particles.spacing": 0.02}, 4)],
    "wcsph": [("WCSPH 2D (dam_break_2d)", "dam_break_2d", {"solver.method": "wcsph"}, 6)],
    "shell": [("shell (cloth_hanging)", "cloth_hanging", {}, 4)],
}
DEFAULT = ("mps",)


def warm(methods=DEFAULT, say=print) -> float:
    """Run the warm-up cases of ``methods`` (keys of ``WARMUPS``); returns the seconds taken."""
    from . import load_case
    from .case import QUIET_OUTPUT as QUIET
    from .runner import make_simulation

    unknown = [m for m in methods if m not in WARMUPS]
    if unknown:
        from .errors import CaseError

        raise CaseError(f"warmup method {unknown[0]!r}: one of {', '.join(WARMUPS)} or 'all'")
    t_all = time.perf_counter()
    for m in methods:
        for label, name, overrides, steps in WARMUPS[m]:
            t = time.perf_counter()
            sim = make_simulation(load_case(name, {**QUIET, **overrides}))
            for _ in range(steps):
                sim.step(sim.stable_dt())
                sim.check()
            sim.probe_values()  # what the time loop calls besides the step
            sim.frame()
            say(f"warmup: {label}: {time.perf_counter() - t:.1f} s")
    return time.perf_counter() - t_all
