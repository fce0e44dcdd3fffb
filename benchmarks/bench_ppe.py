"""Benchmark of the pressure Poisson solve (seed eq 41) on matrices from real runs.

    .venv/bin/python benchmarks/bench_ppe.py                  # all matrices, all preconditioners
    .venv/bin/python benchmarks/bench_ppe.py --quick          # first matrix only, 3 repeats
    .venv/bin/python benchmarks/bench_ppe.py --pc jacobi,mic --repeat 9

The systems are captured from the simulation itself (the matrix, diag_pos, right
side and the warm start the step passes to ``solve_spd``) and cached as .npz in
``--cache`` (default: $TMPDIR/mpsflow_ppe_matrices), since reaching step 200 of a
dam break takes a minute or more. While capturing, the runs solve with "mic".

For each matrix and preconditioner it prints unknowns, nonzeros, iterations and
the median wall and CPU milliseconds per solve, cold (x0 = 0) and warm (x0 = the
previous step's pressure, as in the simulation). The machine may be shared: compare
medians, and the CPU column, which other processes disturb less.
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
from mpsflow.mps import ppe
from mpsflow.mps import solver as mps_solver
from mpsflow.runner import make_simulation

# (label, case, overrides, steps at which the system is captured)
MATRICES = [
    ("dam_break_2d", "dam_break_2d", [], [3, 200, 600]),
    ("hydrostatic_2d", "hydrostatic_2d", [], [3, 100]),
    ("dam_break_3d (l0 = 0.02)", "dam_break_3d", ["particles.spacing=0.02"], [3, 60]),
]


def capture(case, overrides, steps, cache: Path):
    """{step: (A, diag_pos, b, x0)} for the given steps (time steps as the runner picks them)."""
    tag = case + "".join("_" + o.replace("=", "-") for o in overrides)
    files = {k: cache / f"{tag}_step{k}.npz" for k in steps}
    if not all(f.exists() for f in files.values()):
        c = mpsflow.load_case(case, ["output.animation=false", *overrides])
        last = {}
        real = mps_solver.solve_spd

        def spy(A, diag_pos, b, x0, rtol, maxiter, preconditioner="jacobi", pos=None, spacing=None, **kw):
            last["sys"] = (A.copy(), diag_pos.copy(), np.array(b), np.array(x0))
            return real(A, diag_pos, b, x0, rtol, maxiter, "mic")

        mps_solver.solve_spd = spy
        try:
            s = make_simulation(c)
            k = 0
            for target in sorted(steps):
                while k < target:
                    dt = c.time.dt if c.time.dt != "auto" else s.stable_dt()
                    s.step(dt)
                    k += 1
                A, dp, b, x0 = last["sys"]
                np.savez(files[target], indptr=A.indptr, indices=A.indices, data=A.data, diag_pos=dp, b=b, x0=x0,
                         time=s.time)
                print(f"  captured {tag} step {k} (t = {s.time:.4g} s)", flush=True)
        finally:
            mps_solver.solve_spd = real
    out = {}
    for k, f in files.items():
        d = np.load(f)
        m = len(d["b"])
        A = sp.csr_matrix((d["data"], d["indices"], d["indptr"]), shape=(m, m))
        out[k] = (A, d["diag_pos"], d["b"], d["x0"])
    return out


def time_solve(A, dp, b, x0, pc, rtol, repeat):
    ppe.solve_spd(A, dp, b, x0, rtol, 5000, pc)  # compile / warm caches
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        x, it, res = ppe.solve_spd(A, dp, b, x0, rtol, 5000, pc)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    true = np.linalg.norm(b - A @ x) / np.linalg.norm(b)
    return it, true, 1e3 * np.median(wall), 1e3 * np.median(cpu), 1e3 * min(wall)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pc", default=",".join(ppe.PRECONDITIONERS), help="comma-separated preconditioners")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--quick", action="store_true", help="first matrix only, 3 repeats")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "mpsflow_ppe_matrices"))
    a = ap.parse_args(argv)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    pcs = a.pc.split(",")
    todo = MATRICES[:1] if a.quick else MATRICES
    repeat = 3 if a.quick else a.repeat
    print(f"| matrix | unknowns | nnz | preconditioner | cold it | cold ms (cpu) | warm it | warm ms (cpu) |")
    print(f"|---|---:|---:|---|---:|---:|---:|---:|")
    for label, case, overrides, steps in todo:
        systems = capture(case, overrides, steps[:1] if a.quick else steps, cache)
        for k, (A, dp, b, x0) in systems.items():
            for pc in pcs:
                cells = []
                for guess in (np.zeros_like(x0), x0):
                    it, true, wall, cpu, _ = time_solve(A, dp, b, guess, pc, a.rtol, repeat)
                    assert true <= a.rtol * (1 + 1e-6), (label, k, pc, true)
                    cells += [f"{it}", f"{wall:.1f} ({cpu:.1f})"]
                print(f"| {label} step {k} | {A.shape[0]} | {A.nnz} | {pc} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
