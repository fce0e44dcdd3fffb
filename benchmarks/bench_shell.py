"""Benchmark of the thin elastic body solver: cloth_hanging at ~2 000 and ~10 000 vertices.

Reports vertex-steps per second and the split of the step time into assembly
(K, L, dK/du, dL/dv, right-hand side; numba) and linear solve (PCG or sparse LU).

    PYTHONPATH=src python benchmarks/bench_shell.py [--quick] [--steps N] [--linear cg direct]
        [--precond multigrid jacobi] [--sizes 44 99]

Each row also gives the 1-minute load average (the machine is shared) and the
process CPU time per step (all threads; on one thread it is less sensitive to the
load than the wall time).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import tomllib
import types
from pathlib import Path

CASE = Path(__file__).resolve().parents[1] / "src" / "mpsflow" / "cases" / "cloth_hanging.toml"


def make_case(res: int, linear: str, precond: str = "multigrid"):
    from mpsflow.shell import ShellSection

    d = tomllib.loads(CASE.read_text())
    d["shell"]["mesh"]["resolution"] = [res, res]
    d["shell"]["linear"] = linear
    d["shell"]["cg_preconditioner"] = precond
    ns = types.SimpleNamespace
    return ns(case=ns(**d["case"]), physics=ns(**d["physics"]), time=ns(dt_max=None, **d["time"]),
              solver=ns(**d["solver"]), output=ns(**d["output"]), probe=[],
              shell=ShellSection.model_validate(d["shell"])), float(d["time"]["dt"])


def bench(res: int, linear: str, steps: int, warm: int = 20, precond: str = "multigrid") -> dict:
    from mpsflow.shell import ShellSimulation

    case, dt = make_case(res, linear, precond)
    sim = ShellSimulation(case)
    for _ in range(warm):  # compile + let the cloth start swinging (a dynamic state)
        sim.step(dt)
    st = sim.stats
    st.update(t_assemble=0.0, t_solve=0.0, t_step=0.0, cg_iterations=0, cg_max=0)
    n0 = sim.step_count
    t0 = time.perf_counter()
    c0 = time.process_time()
    for _ in range(steps):
        sim.step(dt)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    sim.check()
    k = sim.step_count - n0
    nv = sim.mesh.n_vertices
    return dict(vertices=nv, linear=linear, precond=precond if linear == "cg" else None, dt=dt, steps=k,
                wall_s=wall, load_avg=os.getloadavg()[0],
                vertex_steps_per_s=nv * k / wall, ms_per_step=1e3 * wall / k, cpu_ms_per_step=1e3 * cpu / k,
                assembly_ms=1e3 * st["t_assemble"] / k, solve_ms=1e3 * st["t_solve"] / k,
                other_ms=1e3 * (wall - st["t_assemble"] - st["t_solve"]) / k,
                cg_iterations_mean=st["cg_iterations"] / k if linear == "cg" else None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="2 000 vertices only, few steps")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--linear", nargs="+", default=["cg", "direct"])
    ap.add_argument("--precond", nargs="+", default=["multigrid"], help="CG preconditioners to compare")
    ap.add_argument("--sizes", nargs="+", type=int, default=None, help="mesh resolutions (default 44 99)")
    ap.add_argument("--json", type=str, default=None)
    a = ap.parse_args(argv)
    sizes = a.sizes or ([44] if a.quick else [44, 99])  # (n+1)^2 = 2 025 and 10 000 vertices
    steps = 10 if a.quick else a.steps
    rows = []
    print(f"cores visible: {os.cpu_count()}, NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', 'default')}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
          f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')} (mpsflow sets 100000 when both are unset)")
    for res in sizes:
        for lin in a.linear:
            for pc in (a.precond if lin == "cg" else [None]):
                r = bench(res, lin, steps, precond=pc or "multigrid")
                rows.append(r)
                label = f"cg/{pc}" if lin == "cg" else lin
                its = "" if r["cg_iterations_mean"] is None else f"  cg_it={r['cg_iterations_mean']:.1f}"
                print(f"{r['vertices']:6d} vertices  {label:13s} {r['vertex_steps_per_s']:10.3g} vertex-steps/s  "
                      f"{r['ms_per_step']:8.2f} ms/step = assembly {r['assembly_ms']:.2f} + solve "
                      f"{r['solve_ms']:.2f} + other {r['other_ms']:.2f}{its}  "
                      f"(cpu {r['cpu_ms_per_step']:.2f} ms/step)  "
                      f"load {r['load_avg']:.2f}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
