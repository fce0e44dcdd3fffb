"""Benchmark of WCSPH on PySPH's own dam_break_2d set-up (issue 5's speed target).

    .venv/bin/python benchmarks/bench_sph.py --quick          # 0.2 s simulated, 3 repeats (< 2 min)
    .venv/bin/python benchmarks/bench_sph.py                  # 1.0 s simulated, 3 repeats
    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/bench_sph.py --quick

The set-up is the ``pysph_dam_break_2d`` row of ``mpsflow.sph.study`` (water 1 x 2 m in a
4 x 4 m tank, dx = 0.03 m, PySPH's examples/dam_break_2d.py). Each repeat is a whole
``mpsflow.run`` (no output folder) from t = 0 for a fixed number of steps (dt is bound by the
acoustic limit, so a fixed simulated time is a fixed step count); the first, short run
compiles or loads the numba kernels and is reported separately (JIT). Printed: medians of
the repeats of particle-steps/s (all particles, as the runner's summary counts them), wall
seconds per simulated second, and the time split: the method's own timers
(``time_split_s``), the runner's per-step check and probe sampling, dt, and the rest of the
loop. The last line is a fingerprint of the answer (front, density range, a checksum of the
positions) to compare before and after a change. The machine may be shared: note
``uptime``'s load beside a figure and compare ratios measured under the same load.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

import mpsflow
from mpsflow import runner
from mpsflow.sph.study import QUIET, pysph_setup

PYSPH = {"particle_steps_per_s": (1.31e6, 1.40e6), "wall_per_sim_s": 16.0}  # PySPH 1.0b2, 2 cores (issue 5)
TARGET = {"particle_steps_per_s": 2.0e6, "wall_per_sim_s": 8.0}


def _case(end: float):
    return mpsflow.load_case("dam_break_2d", {**QUIET, **pysph_setup(), "solver.method": "wcsph", "time.end": end})


class _Timed:
    """Wraps the runner's per-step calls with perf_counter accumulators (bench-only instrumentation)."""

    def __init__(self):
        self.t = {"check": 0.0, "probes": 0.0, "dt": 0.0}
        self._orig = {}

    def __enter__(self):
        R = runner._Run
        self._orig = {"_check": R._check, "sample": R.sample}
        acc = self.t

        def _check(run, dt):
            t = time.perf_counter()
            try:
                return self._orig["_check"](run, dt)
            finally:
                acc["check"] += time.perf_counter() - t

        def sample(run):
            t = time.perf_counter()
            try:
                return self._orig["sample"](run)
            finally:
                acc["probes"] += time.perf_counter() - t

        R._check, R.sample = _check, sample
        orig_make = runner.make_simulation

        def make(case):
            sim = orig_make(case)
            f = sim.stable_dt

            def stable_dt():
                t = time.perf_counter()
                try:
                    return f()
                finally:
                    acc["dt"] += time.perf_counter() - t

            sim.stable_dt = stable_dt
            return sim

        self._orig["make"] = orig_make
        runner.make_simulation = make
        return self

    def __exit__(self, *exc):
        runner._Run._check, runner._Run.sample = self._orig["_check"], self._orig["sample"]
        runner.make_simulation = self._orig["make"]


def one_run(end: float) -> dict:
    with _Timed() as tm:
        res = mpsflow.run(_case(end))
    s = res.summary
    split = dict(s["time_split_s"])
    split.update(tm.t)
    split["other"] = s["wall_seconds"] - sum(split.values())
    fl = res.kind == 0
    rho = res.sim.rho[fl] / res.sim.rho0
    return {
        "particles": res.sim.n, "fluid": int(fl.sum()), "steps": s["steps"], "simulated_s": s["simulated_time"],
        "wall_s": s["wall_seconds"], "setup_s": s["setup_seconds"],
        "particle_steps_per_s": s["particle_steps_per_s"], "wall_per_sim_s": s["wall_seconds_per_simulated_second"],
        "split_s": split, "neighbor_builds": s["neighbor_builds"],
        "fingerprint": {"front": float(res.probes["front"][-1]), "rho_min": float(rho.min()),
                        "rho_max": float(rho.max()), "pos_sum": float(np.abs(res.pos[fl]).sum()),
                        "max_mach": s["max_mach"], "leaked": int(res.sim.leaked().size),
                        "wall_guard": s["wall_reflections"]},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.2 s of simulated time per repeat")
    ap.add_argument("--end", type=float, default=None, help="simulated seconds per repeat (default 1.0, quick 0.2)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None, help="also write the results to this file")
    a = ap.parse_args(argv)
    end = a.end if a.end is not None else (0.2 if a.quick else 1.0)
    import numba

    load = os.getloadavg()
    print(f"bench_sph: pysph_dam_break_2d, WCSPH, {end:g} s simulated x {a.repeat}; numba threads "
          f"{numba.get_num_threads()}, {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
          f"{time.strftime('%Y-%m-%d %H:%M')}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')} "
          f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}")
    t = time.perf_counter()
    w = one_run(0.002)  # compiles (or loads from the cache) every kernel
    jit = time.perf_counter() - t
    print(f"warm-up (JIT / cache load, setup, {w['steps']} steps): {jit:.2f} s")
    runs = [one_run(end) for _ in range(a.repeat)]
    med = lambda k: statistics.median(r[k] for r in runs)  # noqa: E731
    r0 = runs[0]
    print(f"particles {r0['particles']} ({r0['fluid']} fluid), steps {r0['steps']}, "
          f"neighbour builds {r0['neighbor_builds']}, setup {med('setup_s'):.2f} s")
    pss, wps = med("particle_steps_per_s"), med("wall_per_sim_s")
    ps_runs = ", ".join(f"{r['particle_steps_per_s']:.3e}" for r in runs)
    wps_runs = ", ".join(f"{r['wall_per_sim_s']:.2f}" for r in runs)
    print(f"particle-steps/s      {pss:.3e}   (target >= {TARGET['particle_steps_per_s']:.1e}; PySPH 1.0b2 "
          f"{PYSPH['particle_steps_per_s'][0]:.2e}-{PYSPH['particle_steps_per_s'][1]:.2e})  "
          f"runs: {ps_runs}")
    print(f"wall s per simulated s {wps:.2f}       (target <= {TARGET['wall_per_sim_s']:g}; PySPH {PYSPH['wall_per_sim_s']:g})"
          f"  runs: {wps_runs}")
    print(f"ms per step           {1e3 * med('wall_s') / r0['steps']:.3f}")
    keys = list(r0["split_s"])
    wall = med("wall_s")
    print("time split (median s, % of the loop's wall time, us per step):")
    for k in keys:
        v = statistics.median(r["split_s"][k] for r in runs)
        print(f"  {k:12s} {v:8.3f} s  {100 * v / wall:5.1f}%  {1e6 * v / r0['steps']:8.1f} us")
    print("fingerprint", json.dumps(r0["fingerprint"]))
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"end": end, "jit_s": jit, "threads": numba.get_num_threads(), "runs": runs}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
