"""The time loop shared by every method: dt, probes, frames, summary, pictures.

``run(case, out)`` writes into ``out``: case.toml, <name>.pvd + <name>_NNNNN.vtu,
probes.csv, summary.json, animation.mp4 (or .gif) and the validation plot.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .case import Case, dump_case, load_case
from .errors import CaseError
from .io.atomic import write_text_atomic
from .io.vtk import PvdWriter, write_vtu

OUR_FILES = ("case.toml", "probes.csv", "summary.json", "animation.mp4", "animation.gif", "snapshot.png",
             "validation_front.png", "validation_hydrostatic.png", "probes.png")


@dataclass
class Result:
    case: Case
    out: Path | None
    probes: dict[str, np.ndarray]
    pos: np.ndarray
    vel: np.ndarray
    pressure: np.ndarray
    kind: np.ndarray
    summary: dict
    sim: object = field(repr=False, default=None)
    files: list[str] = field(default_factory=list)


def make_simulation(case: Case):
    """The method named by ``solver.method`` (one module each)."""
    m = case.solver.method
    if m == "mps":
        from .mps.solver import MPSSimulation

        return MPSSimulation(case)
    if m == "shell":
        from .shell.simulation import ShellSimulation

        try:
            return ShellSimulation(case)
        except ValueError as e:  # a shell setting the schema could not check (e.g. a probe kind)
            raise CaseError(str(e).splitlines()[0]) from None
    raise CaseError(f"case key 'solver.method' = {m!r}: unknown method")


def prepare_output(out: str | os.PathLike, force: bool) -> Path:
    """Create the output folder; refuse a non-empty one unless ``force`` (then our own files go)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CaseError(f"output folder {str(out)!r} is a file")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise CaseError(f"output folder {str(out)!r} is not empty; use --force to overwrite it")
        for p in out.iterdir():
            if p.is_file() and (p.name in OUR_FILES or p.suffix in (".vtu", ".pvd")
                                or (p.name.startswith(".") and ".tmp" in p.name)):
                p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".mpsflow-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CaseError(f"output folder {str(out)!r} is not writable: {e.strerror}") from None
    return out


class _Progress:
    def __init__(self, end: float, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=end, unit="s", file=sys.stderr, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s sim [{elapsed}<{remaining}{postfix}]")
        self.last = 0.0
        self.t0 = _time.perf_counter()

    def update(self, t: float, steps: int):
        if self.bar is None:
            return
        if t - self.last >= self.bar.total / 200 or t >= self.bar.total:
            self.bar.update(t - self.last)
            self.last = t
            self.bar.set_postfix_str(f"{steps / max(_time.perf_counter() - self.t0, 1e-9):.0f} steps/s", refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run(case: Case | str, out: str | os.PathLike | None = None, force: bool = False,
        progress: bool | None = None, overrides=None) -> Result:
    """Run a case; write its results into ``out`` (None: keep everything in memory only)."""
    if not isinstance(case, Case):
        case = load_case(case, overrides)
    outdir = prepare_output(out, force) if out is not None else None
    t_start = _time.perf_counter()
    sim = make_simulation(case)
    t_setup = _time.perf_counter() - t_start
    name = getattr(sim, "output_name", "particles")
    files: list[str] = []
    if outdir is not None:
        write_text_atomic(outdir / "case.toml", dump_case(case))
        files.append("case.toml")
    pvd = PvdWriter(outdir / f"{name}.pvd") if outdir is not None and case.output.vtu else None
    movie = []
    end = case.time.end
    interval = case.output.interval
    probe_names = [p.name for p in case.probe]
    probe_int = {p.name: p.interval for p in case.probe}
    next_probe = {n: 0.0 for n in probe_names}
    series: dict[str, list[float]] = {"time": []}
    for n in probe_names:
        series[n] = []
    csv = open(outdir / "probes.csv", "w") if outdir is not None else None
    if csv is not None:
        csv.write(",".join(["time"] + probe_names) + "\n")
        files.append("probes.csv")

    def sample():
        vals = sim.probe_values()
        due = [n for n in probe_names if probe_int[n] is None or sim.time >= next_probe[n] - 1e-12]
        if probe_names and not due:
            return
        series["time"].append(sim.time)
        row = [f"{sim.time:.9g}"]
        for n in probe_names:
            v = vals[n] if n in due else math.nan
            series[n].append(v)
            row.append(f"{v:.9g}")
            if n in due and probe_int[n] is not None:
                next_probe[n] += probe_int[n]
        if csv is not None:
            csv.write(",".join(row) + "\n")

    frame_no = 0

    def write_frame():
        nonlocal frame_no
        if pvd is not None:
            fr = sim.frame()
            fname = f"{name}_{frame_no:05d}.vtu"
            write_vtu(outdir / fname, fr["points"], fr["point_data"], fr.get("triangles"), fr.get("cell_data"))
            pvd.add(sim.time, fname)
            if csv is not None:
                csv.flush()
        if case.output.animation:
            mf = sim.movie_frame()
            movie.append((sim.time, *mf))
        frame_no += 1

    sample()
    write_frame()
    next_out = interval
    bar = _Progress(end, case.output.progress if progress is None else progress)
    t_loop = _time.perf_counter()
    dts = []
    try:
        while sim.time < end - 1e-12:
            dt = case.time.dt if case.time.dt != "auto" else sim.stable_dt()
            dt = min(dt, end - sim.time) if end - sim.time > 1e-9 * dt else dt
            sim.step(dt)
            dts.append(dt)
            sim.check()
            sample()
            if sim.time >= next_out - 1e-9 * interval:
                write_frame()
                next_out += interval
            bar.update(sim.time, sim.step_count)
    finally:
        bar.close()
        if csv is not None:
            csv.close()
    wall = _time.perf_counter() - t_loop
    n_total = int(getattr(sim, "n", 0)) or int(sim.summary().get("vertices", 0))
    summary = {
        "case": case.case.name,
        "method": case.solver.method,
        "dim": case.dim,
        "particles": sim.counts() if hasattr(sim, "counts") else {},
        "steps": sim.step_count,
        "simulated_time": sim.time,
        "wall_seconds": wall,
        "setup_seconds": t_setup,
        "particle_steps_per_s": n_total * sim.step_count / wall if wall > 0 else 0.0,
        "wall_seconds_per_simulated_second": wall / sim.time if sim.time > 0 else 0.0,
        "dt_min": float(min(dts)) if dts else 0.0,
        "dt_max": float(max(dts)) if dts else 0.0,
        "frames": frame_no,
    }
    summary.update(sim.summary())
    probes = {k: np.asarray(v) for k, v in series.items()}
    fr = sim.frame()
    result = Result(case=case, out=outdir, probes=probes, pos=fr["points"].copy(),
                    vel=fr["point_data"].get("velocity", np.zeros(0)).copy(),
                    pressure=fr["point_data"].get("pressure", np.zeros(0)).copy(),
                    kind=fr["point_data"].get("kind", np.zeros(0, np.int32)).copy(),
                    summary=summary, sim=sim, files=files)
    if outdir is not None:
        if pvd is not None:
            files += [f"{name}.pvd"] + [f for _, f in pvd.entries]
        if case.output.animation and movie:
            from .io.movie import write_animation, write_snapshots

            files.append(write_animation(movie, outdir, title=case.case.name).name)
            files.append(write_snapshots(movie, outdir, title=case.case.name).name)
        if case.output.plot:
            from .io.plots import validation_plot

            p = validation_plot(result, outdir)
            if p is not None:
                files.append(p.name)
                summary["validation_plot"] = p.name
        summary["files"] = files + ["summary.json"]
        write_text_atomic(outdir / "summary.json", json.dumps(summary, indent=2, default=_json_default) + "\n")
    return result


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
