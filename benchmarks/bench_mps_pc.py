"""The whole MPS step of dam_break_2d with one preconditioner or another (issue 6).

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mps_pc.py FACTOR STEPS mic multigrid ...

For each preconditioner, in this process and one after the other: dam_break_2d at l0 = FACTOR x
shipped, one untimed step (JIT / cache load), then STEPS steps; prints particles, CPU and wall
microseconds per particle-step, the PPE solve's share and the mean PPE iterations.
"""
from __future__ import annotations

import sys
import time

import mpsflow
from mpsflow.runner import make_simulation

QUIET = {"output.progress": False, "output.animation": False, "output.plot": False, "output.vtu": False}


def run(factor, steps, pc):
    base = mpsflow.load_case("dam_break_2d", QUIET)
    case = mpsflow.load_case("dam_break_2d", {**QUIET, "particles.spacing": base.particles.spacing * factor,
                                              "solver.preconditioner": pc})
    sim = make_simulation(case)
    sim.step(sim.stable_dt())
    for k in sim.timers:
        sim.timers[k] = 0.0
    n_it = len(sim.stats["ppe_iterations"])
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        sim.step(sim.stable_dt())
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    its = sim.stats["ppe_iterations"][n_it:]
    ps = sim.n * steps
    print(f"| {factor:g} | {sim.n} | {pc} | {steps} | {1e6 * cpu / ps:.2f} | {1e6 * wall / ps:.2f} | "
          f"{sim.timers['ppe_solve'] / wall:.0%} | {sum(its) / len(its):.1f} |", flush=True)


if __name__ == "__main__":
    fac, steps = float(sys.argv[1]), int(sys.argv[2])
    for pc in sys.argv[3:]:
        run(fac, steps, pc)
