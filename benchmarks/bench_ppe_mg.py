"""Multigrid vs MIC on PPE systems (seed eq 41) of dam_break_2d at finer spacings (issue 6).

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ppe_mg.py 1 0.5 0.25 0.125 [--repeat 5]

The systems (with the unknowns' positions) come from benchmarks/capture_ppe_sizes.py (step 3,
captured on first use). For each: unknowns, nonzeros, and per preconditioner the iterations
and the minimum over ``--repeat`` single solves of the CPU milliseconds, cold (x0 = 0) and warm
(x0 = the previous step's pressure); for multigrid the set-up (hierarchy) and the solve apart.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from capture_ppe_sizes import DEFAULT_CACHE, capture, load  # noqa: E402

from mpsflow.mps import ppe  # noqa: E402
from mpsflow.mps.multigrid import Hierarchy  # noqa: E402


def best(f, n):
    t_best, out = np.inf, None
    for _ in range(n):
        t = time.process_time()
        out = f()
        t_best = min(t_best, time.process_time() - t)
    return 1e3 * t_best, out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("factors", nargs="+", type=float)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cache", default=DEFAULT_CACHE)
    ap.add_argument("--no-mic", action="store_true", help="multigrid only (mic columns empty)")
    a = ap.parse_args(argv)
    print("| unknowns | nnz | start | mic it | mic ms | mg it | mg setup ms | mg solve ms | mg total ms | levels |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|---|")
    for fac in a.factors:
        A, dp, b, x0, pos, l0 = load(capture(fac, 3, a.cache))
        m = A.shape[0]
        n = a.repeat if m < 200_000 else max(2, a.repeat // 2)
        Hierarchy(A, pos, l0)  # compile / warm
        t_setup, H = best(lambda: Hierarchy(A, pos, l0), n)
        for name, guess in (("cold", np.zeros(m)), ("warm", x0)):
            if a.no_mic:
                t_mic, it_mic, res = float("nan"), "-", 0.0
            else:
                t_mic, (x, it_mic, res) = best(lambda: ppe.solve_spd(A, dp, b, guess, 1e-8, 5000, "mic"), n)
            t_mg, (it_mg, res_mg) = best(lambda: H.pcg(A, b, guess.copy(), 1e-8, 5000), n)
            assert res <= 1e-8 and res_mg <= 1e-8
            print(f"| {m} | {A.nnz} | {name} | {it_mic} | {t_mic:.1f} | {it_mg} | {t_setup:.1f} | {t_mg:.1f} | "
                  f"{t_setup + t_mg:.1f} | {H.sizes} |", flush=True)


if __name__ == "__main__":
    main()
