"""The cost of renumbering the fluid in cell order (``solver.sort_every``), measured in lockstep.

    .venv/bin/python benchmarks/bench_sort.py                          # dam_break_2d to t = 1 s
    .venv/bin/python benchmarks/bench_sort.py --end 1.0 --batch 50 --swap --set solver.sort_every=50

Two simulations of one case in one process, one never renumbered (``sort_every = 0``) and one
with the case's ``sort_every`` (100 unless ``--set`` says otherwise), each with its own time
steps, are stepped in alternating batches, so that the host's slow and fast minutes fall on
both alike. Prints each round's per-step times and their ratio, then the median ratio and its
interquartile range. ``--swap`` runs the sorted simulation first in each round (to see whether
the order within a round biases the ratio).
"""
import argparse
import sys
import time

import numpy as np

import mpsflow
from mpsflow.runner import make_simulation


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_sort.py")
    ap.add_argument("case", nargs="?", default="dam_break_2d")
    ap.add_argument("--end", type=float, default=1.0, help="simulated time to run to [s]")
    ap.add_argument("--batch", type=int, default=50, help="steps a simulation takes in each round")
    ap.add_argument("--swap", action="store_true", help="the sorted simulation first in each round")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args(argv)
    if a.batch < 1:
        ap.error(f"--batch must be >= 1, got {a.batch}")
    sorted_case = mpsflow.load_case(a.case, a.set)
    every = sorted_case.solver.sort_every
    if every == 0:
        ap.error("solver.sort_every = 0 in the sorted simulation: nothing to compare")
    sims = {"unsorted": make_simulation(mpsflow.load_case(a.case, a.set + ["solver.sort_every=0"])),
            "sorted": make_simulation(sorted_case)}
    for s in sims.values():  # compiles and first-step solves outside the timed rounds
        for _ in range(3):
            s.step(s.stable_dt())
    names = ["sorted", "unsorted"] if a.swap else ["unsorted", "sorted"]
    times = {k: [] for k in names}
    while min(s.time for s in sims.values()) < a.end:
        for k in names:
            s = sims[k]
            t0 = time.perf_counter()
            for _ in range(a.batch):
                s.step(s.stable_dt())
            times[k].append((time.perf_counter() - t0) / a.batch)
        print(f"t = {sims['unsorted'].time:.3f} s: unsorted {times['unsorted'][-1] * 1e3:.2f} ms, "
              f"sorted {times['sorted'][-1] * 1e3:.2f} ms a step, ratio "
              f"{times['sorted'][-1] / times['unsorted'][-1]:.3f}", flush=True)
    r = np.array(times["sorted"]) / np.array(times["unsorted"])
    q1, q3 = np.percentile(r, [25, 75])
    print(f"{a.case}, sort_every = {every}: sorted / unsorted step time, median {np.median(r):.3f} "
          f"(IQR {q1:.3f}-{q3:.3f}) over {r.size} rounds of {a.batch} steps; "
          f"{sims['sorted'].sorts} sorts")
    return 0


if __name__ == "__main__":
    sys.exit(main())
