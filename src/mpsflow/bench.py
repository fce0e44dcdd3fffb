"""Speed benchmark of the MPS step (issue 6): ``mpsflow bench [--quick]``.

For each case and size it runs one fresh process (so that peak memory and the JIT are per
size), steps the simulation a fixed number of times without output, and reports:

* particles (all / fluid), steps, particle-steps per second (all particles, as the run
  summary counts them) and wall seconds per simulated second;
* the time split of the loop: neighbour search, operators, PPE assembly, PPE solve,
  real-pressure solve, output (one VTU frame written and timed apart), other;
* PPE iterations mean / max;
* peak resident memory, and per particle above two baselines: the interpreter with the package
  imported ("B/part"), and that plus numba and scipy ("B/p lib": numba's import alone maps
  ~110 MB of LLVM, which does not grow with N); with both 2D 320k and 1.3M, the peak's growth
  per added particle between them, free of every fixed part;
* the start-up: on a cold numba cache (a fresh, empty cache folder) the time to the first step
  and the JIT compile in total over the first few steps (numba's compile events: a kernel that
  a later step first uses compiles then), and the time to the first step on a warm cache (the
  default cache, after the cold run filled it);
* the JIT compile inside each row's timed loop: a row that compiled there (a path its size
  takes first, on a cold cache) is measured again;
* the 2D cost per particle-step at 1.3M against 20k: with both sizes in a pass, 20k runs once
  more right before and right after 1.3M, and the ratio takes those two (the host's speed drifts
  within minutes; the pass's own 20k row ran before 80k and 320k).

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
import math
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
# the cold start-up's run: the first step and COLD_STEPS more (every kernel of the seed's case)
COLD_STEPS = 3
# a row whose timed loop compiled more than this (s) is measured again on the now warm cache
JIT_RERUN_S = 0.05


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _compile_clock():
    """A numba event listener that adds up the seconds numba spends compiling (not loading from the
    cache): only the outermost "numba:compile" events count, since a kernel's callees compile inside
    it. Registered for the rest of the process; ``clock.seconds`` and ``clock.count`` (the package's own
    kernels compiled outermost; numba's overloads compile as events of their own too) read it."""
    from numba.core import event

    class CompileClock(event.Listener):
        def __init__(self):
            self.seconds, self.count, self._depth, self._t = 0.0, 0, 0, 0.0

        def on_start(self, ev):
            if self._depth == 0:
                self._t = time.perf_counter()
            self._depth += 1

        def on_end(self, ev):
            self._depth -= 1
            if self._depth == 0:
                self.seconds += time.perf_counter() - self._t
                self.count += ev.data["dispatcher"].py_func.__module__.startswith("mpsflow")  # not numba's own

    clock = CompileClock()
    event.register("numba:compile", clock)
    return clock


def measure(case_name: str, factor: float, steps: int) -> dict:
    """One size, in this process: build, first step (JIT or cache load), then ``steps`` timed steps.
    The JIT compiles of each phase are timed apart (``jit_*_s``): a path that a later step takes
    first (the real pressure's divergence on the second step, a preconditioner the matrix picks
    later) compiles inside the loop on a cold cache, and the caller then measures again."""
    t_start = time.perf_counter()
    from . import load_case
    from .case import QUIET_OUTPUT as QUIET
    from .runner import make_simulation

    base_mb = _rss_mb()
    import numba  # noqa: F401  the compiled libraries' fixed footprint (numba and LLVM ~110 MB), not per particle
    import scipy.sparse  # noqa: F401

    lib_mb = _rss_mb()
    clock = _compile_clock()
    case = load_case(case_name, QUIET)
    l0 = case.particles.spacing * factor
    case = load_case(case_name, {**QUIET, "particles.spacing": l0})
    t0 = time.perf_counter()
    sim = make_simulation(case)
    t_setup = time.perf_counter() - t0
    jit_setup = clock.seconds
    t0 = time.perf_counter()
    sim.step(sim.stable_dt())
    sim.check()
    t_first = time.perf_counter() - t0
    jit_first = clock.seconds - jit_setup
    for k in sim.timers:
        sim.timers[k] = 0.0
    iters0 = len(sim.stats.get("ppe_iterations", []))
    sim_t0 = sim.time
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(sim.stable_dt())
        sim.check()
    loop = time.perf_counter() - t0
    jit_loop = clock.seconds - jit_setup - jit_first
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
        "jit_setup_s": jit_setup, "jit_first_step_s": jit_first, "jit_loop_s": jit_loop,
        "jit_compiles": clock.count,
        "peak_rss_mb": peak, "baseline_rss_mb": base_mb, "libraries_rss_mb": lib_mb,
        "bytes_per_particle": (peak - base_mb) * 2 ** 20 / n_all,
        "bytes_per_particle_over_libraries": (peak - lib_mb) * 2 ** 20 / n_all,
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


def _bracket_run(plan_entry, when) -> dict:
    """The 2D 20k size run once more right ``when`` ("before" / "after") the 1.3M size, for their cost
    ratio (printed, kept in the pass's ``bracket_20k``, not in the 20k row's median)."""
    case_name, label, factor, steps = plan_entry
    r = _run_child(case_name, factor, steps)
    r["label"], r["bracket"] = label, f"{when} 2D 1.3M"
    r.setdefault("factor", factor)
    print(_fmt({**r, "label": f"{label} {when[0]}"}), flush=True)
    return r


def _fmt(r: dict) -> str:
    if "error" in r:
        return f"{r['case']:14s} x{r['factor']:<6g} failed: {r['error']}"
    s = r["split_s"]
    tot = sum(s.values()) or 1.0
    parts = " ".join(f"{k.replace('ppe_', '')} {100 * v / tot:.0f}%" for k, v in s.items())
    return (f"{r['label']:8s} {r['particles']:>8d} {r['fluid']:>8d} {r['steps']:>5d} {r['particle_steps_per_s']:>10.3g} "
            f"{r['wall_s_per_simulated_s']:>9.3g} {r['ppe_iterations_mean']:>6.1f} {r['ppe_iterations_max']:>5d} "
            f"{r['peak_rss_mb']:>8.0f} {r['bytes_per_particle']:>7.0f} {r['bytes_per_particle_over_libraries']:>7.0f}  "
            f"| {parts} | load {r['load_average'][0]:.2f}")


def _median(xs):
    xs = sorted(xs)
    h = len(xs) // 2
    return xs[h] if len(xs) % 2 else 0.5 * (xs[h - 1] + xs[h])


def _median_startup(startups):
    """The start-up figures' medians over the passes (each key over the passes that have it)."""
    keys = {k for s in startups for k in s}
    return {k: _median([s[k] for s in startups if s.get(k) is not None]) if any(s.get(k) is not None for s in startups)
            else None for k in sorted(keys)}


def _summary(rows):
    """Per size label: the medians over its passes of the throughput, the memory figures and the
    particle count, and the throughput's range."""
    out = {}
    for lab in dict.fromkeys(r["label"] for r in rows if "error" not in r):
        rs = [r for r in rows if r.get("label") == lab and "error" not in r]
        pss = [r["particle_steps_per_s"] for r in rs]
        out[lab] = {"particles": rs[0]["particles"], "runs": len(rs), "particle_steps_per_s": _median(pss),
                    "min": min(pss), "max": max(pss),
                    **{k: _median([r[k] for r in rs]) for k in ("peak_rss_mb", "bytes_per_particle",
                                                                 "bytes_per_particle_over_libraries", "ms_per_step")}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="mpsflow bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the smallest sizes, few steps (under two minutes)")
    ap.add_argument("--json", default="runs/bench/bench.json", help="where to write the results")
    ap.add_argument("--only", nargs="*", default=None, help="labels to run, e.g. '2D 5k' '3D 30k'")
    ap.add_argument("--repeat", type=int, default=1,
                    help="passes over the sizes (each size and the start-up measured once a pass, the passes one after "
                         "another so that a drift of the host's speed reaches every size alike); medians reported")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        case_name, factor, steps = json.loads(a.worker)
        print(json.dumps(measure(case_name, factor, steps)))
        return 0
    if a.repeat < 1:
        print(f"mpsflow bench: --repeat = {a.repeat}: give 1 or more", file=sys.stderr)
        return 2
    out = Path(a.json)
    if out.exists() and not out.is_file():
        print(f"mpsflow bench: --json = '{out}' is not a file", file=sys.stderr)
        return 2
    plan = [("dam_break_2d", lab, f, sq if a.quick else s) for lab, f, s, sq in SIZES_2D] + \
           [("dam_break_3d", lab, f, sq if a.quick else s) for lab, f, s, sq in SIZES_3D]
    plan = [p for p in plan if p[3] > 0 and (a.only is None or p[1] in a.only)]
    ref = {p[1]: p for p in plan}
    print(f"mpsflow bench{' --quick' if a.quick else ''}: {platform.machine()}, {os.cpu_count()} cores, "
          f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', 'default')}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
          f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}, "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC")
    passes = []
    for k in range(a.repeat):
        if a.repeat > 1:
            print(f"pass {k + 1} of {a.repeat}", flush=True)
        rows = []
        # start-up: a cold numba cache (empty folder) and then the warm default cache, smallest 2D size
        # (COLD_STEPS steps: the second step compiles the mixed source's divergence, which the first
        # step's rest start does not use; the compile total counts every kernel of the seed's case)
        with tempfile.TemporaryDirectory() as cold:
            c = _run_child("dam_break_2d", 1.0, COLD_STEPS, cache_dir=cold)
        w = _run_child("dam_break_2d", 1.0, 1)
        jit_total = sum(c.get(k, 0.0) for k in ("jit_setup_s", "jit_first_step_s", "jit_loop_s"))
        startup = {"cold_first_step_s": c.get("process_start_to_first_step_s"), "cold_process_s": c.get("process_wall_s"),
                   "cold_jit_total_s": jit_total, "cold_jit_after_first_step_s": c.get("jit_loop_s"),
                   "cold_compiles": c.get("jit_compiles"), "cold_steps": COLD_STEPS,
                   "warm_first_step_s": w.get("process_start_to_first_step_s"), "warm_process_s": w.get("process_wall_s")}
        print(f"start-up (dam_break_2d): cold cache {startup['cold_first_step_s']:.1f} s to the first step, JIT "
              f"compile {jit_total:.1f} s in total over {COLD_STEPS + 1} steps ({startup['cold_compiles']} compiles, "
              f"{startup['cold_jit_after_first_step_s']:.1f} s after the first step; process "
              f"{startup['cold_process_s']:.1f} s); warm cache {startup['warm_first_step_s']:.1f} s "
              f"(process {startup['warm_process_s']:.1f} s)")
        print(f"{'size':8s} {'all':>8s} {'fluid':>8s} {'steps':>5s} {'p-steps/s':>10s} {'wall/sim':>9s} {'ppe it':>6s} "
              f"{'max':>5s} {'peak MB':>8s} {'B/part':>7s} {'B/p lib':>7s}  | time split")
        bracket = {}
        for case_name, label, factor, steps in plan:
            if label == "2D 1.3M" and "2D 20k" in ref:
                bracket["before"] = _bracket_run(ref["2D 20k"], "before")
            r = _run_child(case_name, factor, steps)
            if r.get("jit_loop_s", 0.0) > JIT_RERUN_S:
                # a path first taken inside the timed loop compiled there (a cold cache for this size):
                # the cache now holds it, so the row is measured again
                print(f"{label}: {r['jit_loop_s']:.1f} s of JIT compile inside the timed loop; measured again", flush=True)
                first = {k: r[k] for k in ("particle_steps_per_s", "jit_loop_s", "jit_compiles")}
                r = _run_child(case_name, factor, steps)
                r["first_attempt"] = first
            r["label"] = label
            r.setdefault("factor", factor)
            rows.append(r)
            print(_fmt(r), flush=True)
            if label == "2D 1.3M" and "before" in bracket:
                bracket["after"] = _bracket_run(ref["2D 20k"], "after")
        for r in rows:
            r["pass"] = k
        passes.append({"startup": startup, "rows": rows, "bracket_20k": [bracket[w] for w in ("before", "after")
                                                                          if w in bracket]})
    rows = [r for p in passes for r in p["rows"]]
    startup = _median_startup([p["startup"] for p in passes])
    summary = _summary(rows)
    if a.repeat > 1:
        print(f"medians over {a.repeat} passes (range):")
        print(f"  start-up: cold cache {startup['cold_first_step_s']:.1f} s to the first step, JIT {startup['cold_jit_total_s']:.1f} s "
              f"in total; warm cache {startup['warm_first_step_s']:.1f} s")
        for lab, m in summary.items():
            print(f"  {lab:8s} {m['particle_steps_per_s']:.3g} particle-steps/s ({m['min']:.3g}-{m['max']:.3g}), "
                  f"B/part {m['bytes_per_particle']:.0f}, B/p lib {m['bytes_per_particle_over_libraries']:.0f}")
    ratios = []
    for p in passes:
        by_pass = {r["label"]: r for r in p["rows"] if "error" not in r}
        if "2D 20k" in by_pass and "2D 1.3M" in by_pass:
            # the 20 k rate of the two runs right before and after the 1.3 M one (their geometric mean):
            # the host's speed drifts by 30-60% within an hour, and the pass's own 20 k row ran minutes earlier
            near = [b["particle_steps_per_s"] for b in p["bracket_20k"] if "error" not in b]
            r20 = math.exp(sum(math.log(v) for v in near) / len(near)) if near else by_pass["2D 20k"]["particle_steps_per_s"]
            ratios.append(r20 / by_pass["2D 1.3M"]["particle_steps_per_s"])
    if ratios:
        print(f"2D cost per particle-step, 1.3M against 20k (each pass's 20k runs just before and after its 1.3M): "
              f"median {_median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)})")
    marginal = None
    if "2D 320k" in summary and "2D 1.3M" in summary:
        # the memory that scales with N, free of every fixed part: between the two largest 2D sizes
        lo, hi = summary["2D 320k"], summary["2D 1.3M"]
        marginal = (hi["peak_rss_mb"] - lo["peak_rss_mb"]) * 2 ** 20 / (hi["particles"] - lo["particles"])
        print(f"2D peak memory per added particle, 320k -> 1.3M: {marginal:.0f} B")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"startup": startup, "rows": rows, "summary": summary, "passes": a.repeat,
                               "cost_ratio_1_3m_to_20k": ratios, "bracket_20k": [p["bracket_20k"] for p in passes],
                               "quick": a.quick,
                               "bytes_per_added_particle_2d_320k_to_1_3m": marginal,
                               "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}, indent=1))
    tmp.replace(out)
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
