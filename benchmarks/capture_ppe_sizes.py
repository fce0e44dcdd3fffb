"""Capture PPE systems (with the unknowns' positions) from dam_break_2d at finer spacings.

    .venv/bin/python benchmarks/capture_ppe_sizes.py 1 0.5 0.25 0.125 [--steps 3] [--cache DIR]

Each spacing factor f runs dam_break_2d at l0 = f * shipped l0 for ``--steps`` steps (solving
with "mic") and stores the last system the step passes to ``solve_spd``: A, diag_pos, b, the
warm start x0, the positions of the unknowns and l0, as <cache>/dam_break_2d_f<f>_step<k>.npz.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

import mpsflow
from mpsflow.mps import solver as mps_solver
from mpsflow.runner import make_simulation

QUIET = {"output.progress": False, "output.animation": False, "output.plot": False, "output.vtu": False}
DEFAULT_CACHE = os.path.join(tempfile.gettempdir(), "mpsflow_ppe_matrices")


def path_for(cache, factor, steps):
    return Path(cache) / f"dam_break_2d_f{factor:g}_step{steps}.npz"


def capture(factor, steps, cache=DEFAULT_CACHE):
    f = path_for(cache, factor, steps)
    if f.exists():
        return f
    base = mpsflow.load_case("dam_break_2d", QUIET)
    c = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": base.particles.spacing * factor})
    last = {}
    real = mps_solver.solve_spd

    def spy(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi", pos=None, spacing=None, **kw):
        last["sys"] = (A.copy(), diag_pos.copy(), np.array(b), np.array(x0), np.array(pos), spacing)
        return real(A, diag_pos, b, x0, rtol, maxiter, "mic")

    mps_solver.solve_spd = spy
    try:
        s = make_simulation(c)
        for _ in range(steps):
            s.step(s.stable_dt())
    finally:
        mps_solver.solve_spd = real
    A, dp, b, x0, pos, l0 = last["sys"]
    Path(cache).mkdir(parents=True, exist_ok=True)
    np.savez(f, indptr=A.indptr, indices=A.indices, data=A.data, diag_pos=dp, b=b, x0=x0, pos=pos, l0=l0)
    return f


def load(f):
    d = np.load(f)
    m = len(d["b"])
    A = sp.csr_matrix((d["data"], d["indices"], d["indptr"]), shape=(m, m))
    return A, d["diag_pos"], d["b"], d["x0"], d["pos"], float(d["l0"])


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("factors", nargs="+", type=float)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--cache", default=DEFAULT_CACHE)
    a = ap.parse_args()
    for fac in a.factors:
        t = time.perf_counter()
        f = capture(fac, a.steps, a.cache)
        print(f"{f}  ({time.perf_counter() - t:.0f} s)", flush=True)
