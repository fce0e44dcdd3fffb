"""Speed benchmark of the MPS step (issue 6): ``mpsflow bench [--quick]``.

For each case and size it runs one fresh process (so that peak memory and the JIT are per
size), steps the simulation a fixed number of times without output, and reports:

* particles (all / fluid), steps, particle-steps per second (all particles, as the run
  summary counts them) and wall seconds per simulated second;
* the time split of the loop: neighbour search, operators, PPE assembly, PPE solve,
  real-pressure solve, output (one VTU frame written and timed apart), other;
* PPE iterations mean / max;
* peak resident memory, and per particle above the interpreter's baseline;
* the start-up: JIT compile on a cold numba cache (a fresh, empty cache folder) and the time
  to the first step on a warm one (the default cache, after the cold run filled it).

Sizes count fluid particles: the 2D dam break as shipped (``dam_break_2d``, 5 000) and at 4x,
16x, 64x and 256x as many (l0 halved each time, 20 k .. 1.3 M), the 3D dam break
(``dam_break_3d``) at about 30 k, 100 k and 300 k. ``--quick`` (under two minutes) runs the two smallest 2D
sizes and the smallest 3D size for a few steps. Results print as a table and go to JSON
(``--json``, default ``runs/bench/bench.json``). Timings on a shared machine are only
comparable with each other: the load average is recorded beside each row.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

# (label, case, spacing factor on the shipped l0, steps full, steps quick)
SIZES_2D = [("2D 5k", 1.0, 200, 40), ("2D 20k", 0.5, 100, 15), ("2D 80k", 0.25, 40, 0),
            ("2D 320k", 0.125, 15, 0), ("2D 1.3M", 0.0625, 6, 0)]
# sizes count fluid particles. The 3D case ships at l0 = 0.01 m with 18 k fluid particles (75 k with
# its wall and dummy layers); l0 factors (18/N)^(1/3) for about 30 k, 100 k and 300 k fluid particles
SIZES_3D = [("3D 30k", 0.84, 30, 6), ("3D 100k", 0.565, 12, 0), ("3D 300k", 0.39, 5, 0)]
QUIET = {"output.progress": False, "output.animation": False, "output.plot": False, "output.vtu": False}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def measure(case_name: str, factor: float, steps: int) -> dict:
    """One size, in this process: build, first step (JIT or cache load), then ``steps`` timed steps."""
    t_start = time.perf_counter()
    from . import load_case
    from .runner import make_simulation

    base_mb = _rss_mb()
    case = load_case(case_name, QUIET)
    l0 = case.particles.spacing * factor
    case = load_case(case_name, {**QUIET, "particles.spacing": l0})
    t0 = time.perf_counter()
    sim = make_simulation(case)
    t_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(sim.stable_dt())
    sim.check()
    t_first = time.perf_counter() - t0
    for k in sim.timers:
        sim.timers[k] = 0.0
    iters0 = len(sim.stats.get("ppe_iterations", []))
    sim_t0 = sim.time
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(sim.stable_dt())
        sim.check()
    loop = time.perf_counter() - t0
    split = {k: float(v) for k, v in sim.timers.items()}
    split["other"] = max(0.0, loop - sum(split.values()))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        from .io.vtk import write_vtu

        fr = sim.frame()
        write_vtu(Path(d) / "frame.vtu", fr["points"], fr["point_data"])
    t_out = time.perf_counter() - t0
    it = sim.stats.get("ppe_iterations", [])[iters0:] or [0]
    rp = sim.stats.get("real_pressure_iterations", [])[iters0:]
    n_all = sim.n
    peak = _rss_mb()
    return {
        "case": case_name, "spacing": l0, "particles": n_all, "fluid": int(sim.fluid.sum()), "steps": steps,
        "particle_steps_per_s": n_all * steps / loop, "fluid_particle_steps_per_s": int(sim.fluid.sum()) * steps / loop,
        "wall_s_per_simulated_s": loop / max(sim.time - sim_t0, 1e-300), "ms_per_step": 1e3 * loop / steps,
        "split_s": split, "output_frame_s": t_out, "ppe_iterations_mean": float(sum(it) / len(it)),
        "ppe_iterations_max": int(max(it)), "real_pressure_iterations_mean": float(sum(rp) / len(rp)) if rp else None,
        "setup_s": t_setup, "first_step_s": t_first, "loop_s": loop,
        "import_to_first_step_s": time.perf_counter() - t_start - loop - t_out,
        "peak_rss_mb": peak, "baseline_rss_mb": base_mb,
        "bytes_per_particle": (peak - base_mb) * 2 ** 20 / n_all,
        "load_average": os.getloadavg(),
    }


def _run_child(case_name, factor, steps, cache_dir=None, timeout=3600) -> dict:
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    cmd = [sys.executable, "-m", "mpsflow.bench", "--worker", json.dumps([case_name, factor, steps])]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"case": case_name, "factor": factor, "error": tail[0]}
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["process_wall_s"] = time.perf_counter() - t0
    # interpreter start, imports, case, set-up and the first step (JIT or cache load); the timed
    # loop and the output frame taken out; includes the interpreter's exit (~0.1 s)
    res["process_start_to_first_step_s"] = res["process_wall_s"] - res["loop_s"] - res["output_frame_s"]
    return res


def _fmt(r: dict) -> str:
    if "error" in r:
        return f"{r['case']:14s} x{r['factor']:<6g} failed: {r['error']}"
    s = r["split_s"]
    tot = sum(s.values()) or 1.0
    parts = " ".join(f"{k.replace('ppe_', '')} {100 * v / tot:.0f}%" for k, v in s.items())
    return (f"{r['label']:8s} {r['particles']:>8d} {r['fluid']:>8d} {r['steps']:>5d} {r['particle_steps_per_s']:>10.3g} "
            f"{r['wall_s_per_simulated_s']:>9.3g} {r['ppe_iterations_mean']:>6.1f} {r['ppe_iterations_max']:>5d} "
            f"{r['peak_rss_mb']:>8.0f} {r['bytes_per_particle']:>7.0f}  | {parts} | load {r['load_average'][0]:.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="mpsflow bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the smallest sizes, few steps (under two minutes)")
    ap.add_argument("--json", default="runs/bench/bench.json", help="where to write the results")
    ap.add_argument("--only", nargs="*", default=None, help="labels to run, e.g. '2D 5k' '3D 30k'")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        case_name, factor, steps = json.loads(a.worker)
        print(json.dumps(measure(case_name, factor, steps)))
        return 0
    out = Path(a.json)
    if out.exists() and not out.is_file():
        print(f"mpsflow bench: --json = '{out}' is not a file", file=sys.stderr)
        return 2
    rows = []
    plan = [("dam_break_2d", lab, f, sq if a.quick else s) for lab, f, s, sq in SIZES_2D] + \
           [("dam_break_3d", lab, f, sq if a.quick else s) for lab, f, s, sq in SIZES_3D]
    plan = [p for p in plan if p[3] > 0 and (a.only is None or p[1] in a.only)]
    print(f"mpsflow bench{' --quick' if a.quick else ''}: {platform.machine()}, {os.cpu_count()} cores, "
          f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', 'default')}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
          f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}, "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC")
    # start-up: a cold numba cache (empty folder) and then the warm default cache, smallest 2D size
    with tempfile.TemporaryDirectory() as cold:
        c = _run_child("dam_break_2d", 1.0, 1, cache_dir=cold)
    w = _run_child("dam_break_2d", 1.0, 1)
    startup = {"cold_first_step_s": c.get("process_start_to_first_step_s"), "cold_process_s": c.get("process_wall_s"),
               "warm_first_step_s": w.get("process_start_to_first_step_s"), "warm_process_s": w.get("process_wall_s")}
    print(f"start-up (dam_break_2d): cold cache {startup['cold_first_step_s']:.1f} s to the first step "
          f"(process {startup['cold_process_s']:.1f} s); warm cache {startup['warm_first_step_s']:.1f} s "
          f"(process {startup['warm_process_s']:.1f} s)")
    print(f"{'size':8s} {'all':>8s} {'fluid':>8s} {'steps':>5s} {'p-steps/s':>10s} {'wall/sim':>9s} {'ppe it':>6s} "
          f"{'max':>5s} {'peak MB':>8s} {'B/part':>7s}  | time split")
    for case_name, label, factor, steps in plan:
        r = _run_child(case_name, factor, steps)
        r["label"] = label
        r.setdefault("factor", factor)
        rows.append(r)
        print(_fmt(r), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"startup": startup, "rows": rows, "quick": a.quick,
                               "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}, indent=1))
    tmp.replace(out)
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
