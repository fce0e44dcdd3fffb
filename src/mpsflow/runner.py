"""The time loop shared by every method: dt, probes, frames, checkpoints, summary, pictures.

``run(case, out)`` writes into ``out``: case.toml, <name>.pvd + <name>_NNNNN.vtu,
probes.csv, checkpoint.h5, summary.json, animation.mp4 (or .gif) and the validation plot.
``resume(out)`` continues a run from its checkpoint.h5 and appends to the same files, so that
the outputs are those of a run that was never stopped (see README "Checkpoints").

Every file is written whole under a temporary name and renamed (io.atomic), except
probes.csv, which only grows by complete lines (one write per record) and is cut back to
its length at the checkpoint on resume.
"""
from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time as _time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .case import Case, dump_case, load_case
from .errors import CaseError, SimulationError
from .io.atomic import write_text_atomic
from .io.checkpoint import FAILED_NAME, read_checkpoint, restore_simulation, write_checkpoint
from .io.checkpoint import NAME as CHECKPOINT
from .io.vtk import PvdWriter, read_vtu, write_vtu

OUR_FILES = ("case.toml", "probes.csv", "summary.json", "animation.mp4", "animation.gif", "snapshot.png",
             "validation_front.png", "validation_hydrostatic.png", "validation_lobovsky.png",
             "validation_taylor_green.png", "probes.png", CHECKPOINT, FAILED_NAME)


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


def single_threaded_blas() -> None:
    """Limit the BLAS library's thread pool (OpenBLAS under numpy) to one thread, for the process.

    Why: the steps' vector operations (CG's dot products and norms on 10^4-10^6 doubles) are too
    short to gain from BLAS threads, and OpenBLAS's threads spin after each call, taking the cores
    that numba's parallel loops need next. Measured (ninth session, dam_break_2d at 24 k particles,
    one numba thread with a second process on the other core): the real-pressure solve took
    497-610 ms a step with OpenBLAS's two threads and 165 ms with one; the step 1 017 -> 511 ms."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def make_simulation(case: Case):
    """The method named by ``solver.method`` (one module each). Sets the BLAS thread pool to one
    thread (see :func:`single_threaded_blas`)."""
    single_threaded_blas()
    m = case.solver.method
    if m == "mps":
        from .mps.solver import MPSSimulation

        return MPSSimulation(case)
    if m == "wcsph":
        from .sph.simulation import WCSPHSimulation

        return WCSPHSimulation(case)
    if m == "shell":
        from .shell.simulation import ShellSimulation

        try:
            return ShellSimulation(case)
        except ValueError as e:  # a shell setting the schema could not check (e.g. a probe kind)
            raise CaseError(str(e).splitlines()[0]) from None
    raise CaseError(f"case key 'solver.method' = {m!r}: unknown method")


def _missing_dirs(out: Path) -> list[Path]:
    """The folders ``out.mkdir(parents=True)`` would create, innermost first."""
    missing = []
    p = out.absolute()
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    return missing


def _remove_dirs(dirs: list[Path]) -> None:
    """Remove the (still empty) folders a failed start created."""
    for d in dirs:
        try:
            d.rmdir()
        except OSError:
            return


def prepare_output(out: str | os.PathLike, force: bool) -> Path:
    """Create the output folder; refuse a non-empty one unless ``force`` (then our own files go).

    Unusable folders (a file, unwritable, full) raise :class:`CaseError`; a folder this call
    created is removed again then, so that a refused run leaves nothing behind.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CaseError(f"output folder {str(out)!r} is a file")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise CaseError(f"output folder {str(out)!r} is not empty; use --force to overwrite it "
                            "or --resume to continue the run in it")
        for p in out.iterdir():
            if p.is_file() and (p.name in OUR_FILES or p.suffix in (".vtu", ".pvd") or _is_temp(p)):
                p.unlink()
    created = _missing_dirs(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".mpsflow-write-test"
        probe.write_text("mpsflow")
        probe.unlink()
    except OSError as e:
        _remove_dirs(created)
        raise CaseError(f"output folder {str(out)!r} is not writable: {e.strerror}") from None
    return out


def _is_temp(p: Path) -> bool:
    """A temporary file of ours (io.atomic), left behind by a run killed while writing."""
    n = p.name
    return n == ".mpsflow-write-test" or (n.startswith(".") and (n.endswith(".tmp") or ".tmp." in n))


class _Progress:
    def __init__(self, end: float, enabled: bool, start: float = 0.0):
        self.bar = None
        self.last = start
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=end, initial=start, unit="s", file=sys.stderr, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s sim [{elapsed}<{remaining}{postfix}]")
        self.t0 = _time.perf_counter()
        self.steps0 = None

    def update(self, t: float, steps: int):
        if self.bar is None:
            return
        if self.steps0 is None:
            self.steps0 = steps - 1
        if t - self.last >= self.bar.total / 200 or t >= self.bar.total:
            self.bar.update(t - self.last)
            self.last = t
            rate = (steps - self.steps0) / max(_time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix_str(f"{rate:.0f} steps/s", refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class RunInterrupted(Exception):
    """SIGINT or SIGTERM arrived: the step was finished and a checkpoint written.

    ``exit_code`` is 128 + the signal number (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


# summary keys that measure the machine, not the run (they differ between identical runs)
TIMING_KEYS = ("wall_seconds", "setup_seconds", "particle_steps_per_s", "wall_seconds_per_simulated_second",
               "time_split_s", "time_assembly_s", "time_solve_s", "time_step_s", "vertex_steps_per_s")
RUN_SEED = 0  # numpy's global generator (pyamg draws from it) is seeded with this at the start of a run


class _Run:
    """One session of the time loop: a fresh run or the continuation of a checkpointed one.

    Everything that decides what the loop does next (frame number, next output, probe and
    checkpoint times, dt extremes, probe series, PVD entries, the length of probes.csv)
    lives in :meth:`runner_state` and goes into every checkpoint with the simulation.
    """

    def __init__(self, case: Case, outdir: Path | None, sim, t_setup: float, progress: bool | None):
        self.case = case
        self.outdir = outdir
        self.sim = sim
        self.t_setup = t_setup
        self.progress = case.output.progress if progress is None else progress
        self.name = getattr(sim, "output_name", "particles")
        self.case_text = dump_case(case)
        self.probe_names = [p.name for p in case.probe]
        self.probe_int = {p.name: p.interval for p in case.probe}
        self.header = ",".join(["time"] + self.probe_names) + "\n"
        # the loop's counters (runner_state)
        self.frame_no = 0
        self.next_out = case.output.interval
        self.next_probe = {n: 0.0 for n in self.probe_names}
        self.next_ck_sim = case.output.checkpoint_sim_interval
        self.dt_min = math.inf
        self.dt_max = 0.0
        self.wall_before = 0.0
        self.resumed_at: list[int] = []
        self.series: dict[str, list[float]] = {"time": [], **{n: [] for n in self.probe_names}}
        self.csv_bytes = 0
        self.movie: list = []
        self.pvd = PvdWriter(outdir / f"{self.name}.pvd") if outdir is not None and case.output.vtu else None
        self.csv_fd: int | None = None
        self.stop_signal: int | None = None
        self._old_handlers: dict = {}
        self._t_loop = _time.perf_counter()
        self._last_ck_wall = self._t_loop

    # ------------------------------------------------------------------ state of the loop
    def _movie_from_vtu(self) -> bool:
        """The animation frames can be rebuilt from the VTU files on resume (else: checkpointed)."""
        from .simulation import ParticleSimulation

        return (self.pvd is not None and isinstance(self.sim, ParticleSimulation)
                and type(self.sim).movie_frame is ParticleSimulation.movie_frame)

    def runner_state(self) -> dict:
        st = {
            "frame_no": self.frame_no, "next_out": float(self.next_out), "next_probe": dict(self.next_probe),
            "next_checkpoint_sim": float(self.next_ck_sim), "dt_min": float(self.dt_min),
            "dt_max": float(self.dt_max), "steps": int(self.sim.step_count),
            "wall_seconds": self.wall_before + (_time.perf_counter() - self._t_loop),
            "resumed_at_steps": list(self.resumed_at), "csv_bytes": self.csv_bytes,
            "series": {k: list(v) for k, v in self.series.items()},
            "pvd_times": [t for t, _ in self.pvd.entries] if self.pvd is not None else [],
            "pvd_files": [f for _, f in self.pvd.entries] if self.pvd is not None else [],
        }
        if self.case.output.animation and not self._movie_from_vtu():
            st["movie"] = {f"{k:05d}": {"t": float(fr[0]), **{f"a{j}": a for j, a in enumerate(fr[1:])}}
                           for k, fr in enumerate(self.movie)}
        return st

    def restore(self, ck) -> None:
        """Continue from checkpoint ``ck``: counters, probes.csv cut back, PVD rewritten, frames after it removed."""
        r = ck.runner
        self.frame_no = int(r["frame_no"])
        self.next_out = float(r["next_out"])
        self.next_probe = {n: float(r["next_probe"].get(n, 0.0)) for n in self.probe_names}
        self.next_ck_sim = float(r["next_checkpoint_sim"])
        self.dt_min, self.dt_max = float(r["dt_min"]), float(r["dt_max"])
        self.wall_before = float(r["wall_seconds"])
        self.resumed_at = [int(x) for x in r["resumed_at_steps"]] + [int(self.sim.step_count)]
        self.series = {k: [float(x) for x in r["series"].get(k, [])] for k in ["time"] + self.probe_names}
        self.csv_bytes = int(r["csv_bytes"])
        out = self.outdir
        csv = out / "probes.csv"
        if self.csv_bytes:
            if not csv.is_file() or csv.stat().st_size < self.csv_bytes:
                raise CaseError(f"--resume {str(out)!r}: probes.csv is missing or shorter than at the checkpoint "
                                f"(step {ck.step}); the folder was changed, start the run again")
            with open(csv, "rb") as fh:
                if fh.readline().decode(errors="replace") != self.header:
                    raise CaseError(f"--resume {str(out)!r}: probes.csv has other columns than the case's probes")
            os.truncate(csv, self.csv_bytes)  # drop the rows written after the checkpoint
        if self.pvd is not None:
            self.pvd.entries = list(zip([float(t) for t in r["pvd_times"]], [str(f) for f in r["pvd_files"]]))
            self.pvd.flush()
            for p in out.glob(f"{self.name}_[0-9][0-9][0-9][0-9][0-9].vtu"):  # frames after the checkpoint
                if int(p.stem.rsplit("_", 1)[1]) >= self.frame_no:
                    p.unlink()
        for p in out.iterdir():
            if _is_temp(p):
                p.unlink()
        if self.case.output.animation:
            if "movie" in r:
                self.movie = [(fr["t"], *[fr[f"a{j}"] for j in range(len(fr) - 1)])
                              for _, fr in sorted(r["movie"].items())]
            elif self._movie_from_vtu():
                self.movie = []
                for t, f in self.pvd.entries:
                    m = read_vtu(out / f)
                    self.movie.append((t, *self.sim.movie_frame_from_frame(m.points, m.point_data)))

    # ------------------------------------------------------------------ output
    def _append_csv(self, text: str) -> None:
        data = text.encode()
        while data:  # one write per record: the file only ever grows by whole lines
            n = os.write(self.csv_fd, data)
            data = data[n:]
            self.csv_bytes += n

    def sample(self) -> None:
        sim = self.sim
        due = [n for n in self.probe_names if self.probe_int[n] is None or sim.time >= self.next_probe[n] - 1e-12]
        if self.probe_names and not due:
            return
        vals = sim.probe_values()  # only when a probe is due: evaluating them costs more than some steps
        self.series["time"].append(sim.time)
        row = [f"{sim.time:.9g}"]
        for n in self.probe_names:
            v = vals[n] if n in due else math.nan
            self.series[n].append(v)
            row.append(f"{v:.9g}")
            if n in due and self.probe_int[n] is not None:
                self.next_probe[n] += self.probe_int[n]
        if self.csv_fd is not None:
            self._append_csv(",".join(row) + "\n")

    def write_frame(self) -> None:
        sim = self.sim
        if self.pvd is not None:
            fr = sim.frame()
            fname = f"{self.name}_{self.frame_no:05d}.vtu"
            write_vtu(self.outdir / fname, fr["points"], fr["point_data"], fr.get("triangles"), fr.get("cell_data"))
            self.pvd.add(sim.time, fname)
        if self.case.output.animation:
            self.movie.append((sim.time, *sim.movie_frame()))
        self.frame_no += 1

    def checkpoint(self, name: str = CHECKPOINT) -> Path | None:
        if self.outdir is None:
            return None
        try:
            p = write_checkpoint(self.outdir / name, self.sim, self.runner_state(), self.case_text)
        except (OSError, RuntimeError, ValueError) as e:  # h5py reports a full disk in several ways
            raise _output_error(self.outdir, e) from None
        self._last_ck_wall = _time.perf_counter()
        return p

    def _checkpoint_due(self) -> bool:
        o = self.case.output
        if o.checkpoint_sim_interval > 0 and self.sim.time >= self.next_ck_sim - 1e-9 * o.checkpoint_sim_interval:
            while self.next_ck_sim <= self.sim.time + 1e-9 * o.checkpoint_sim_interval:
                self.next_ck_sim += o.checkpoint_sim_interval
            return True
        return o.checkpoint_interval > 0 and _time.perf_counter() - self._last_ck_wall >= o.checkpoint_interval

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signum
        for s, h in self._old_handlers.items():  # a second signal acts as it would without us
            signal.signal(s, h)
        self._old_handlers = {}

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old_handlers[s] = signal.signal(s, self._on_signal)

    def _restore_signals(self) -> None:
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        self._old_handlers = {}

    # ------------------------------------------------------------------ the loop
    def _check(self, dt: float) -> None:
        sim = self.sim
        # the Courant guard first: a step that moved a particle out of the domain usually did so
        # because dt was too large for its speed, and that is the message to act on
        check_courant = getattr(sim, "check_courant", None)
        if check_courant is not None:
            check_courant(dt)
        try:
            sim.check()
        except RuntimeError as e:  # a method's own check (shell) that is not a SimulationError yet
            if isinstance(e, SimulationError):
                raise
            raise SimulationError(str(e).splitlines()[0]) from None

    def _fail(self, err: SimulationError) -> SimulationError:
        """The run went wrong: keep the state for inspection, say where it is."""
        msg = str(err).splitlines()[0] if str(err) else "simulation failed"
        if self.outdir is None:
            return SimulationError(msg)
        try:
            fr = self.sim.frame()
            fname = f"{self.name}_failed.vtu"
            write_vtu(self.outdir / fname, fr["points"], fr["point_data"], fr.get("triangles"), fr.get("cell_data"))
            self.checkpoint(FAILED_NAME)
            self.write_summary("failed", error=msg)
            where = f"state at the failure in {self.outdir / fname} and {self.outdir / FAILED_NAME}"
            if (self.outdir / CHECKPOINT).is_file():
                where += f"; last good checkpoint {self.outdir / CHECKPOINT}"
            msg = f"{msg} ({where})"
        except Exception as e:  # noqa: BLE001 - the message about the failure matters more
            msg = f"{msg} (could not write the failed state: {str(e).splitlines()[0] if str(e) else type(e).__name__})"
        return SimulationError(msg)

    def execute(self) -> Result:
        """Run the loop to time.end; write the final checkpoint, summary and pictures."""
        case, sim, out = self.case, self.sim, self.outdir
        end = case.time.end
        interval = case.output.interval
        fresh = sim.step_count == 0 and not self.resumed_at
        self._t_loop = _time.perf_counter()
        self._last_ck_wall = self._t_loop
        try:
            if out is not None:
                csv = out / "probes.csv"
                if fresh:
                    write_text_atomic(out / "case.toml", self.case_text)
                    write_text_atomic(csv, self.header)
                    self.csv_bytes = len(self.header.encode())
                elif (out / "case.toml").read_text() != self.case_text:
                    write_text_atomic(out / "case.toml", self.case_text)
                self.csv_fd = os.open(csv, os.O_WRONLY | os.O_APPEND)
            if fresh:
                self.sample()
                self.write_frame()
                self.checkpoint()
        except OSError as e:
            raise _output_error(out, e) from None
        bar = _Progress(end, self.progress, start=sim.time)
        self._install_signals()
        try:
            while sim.time < end - 1e-12 and self.stop_signal is None:
                dt = case.time.dt if case.time.dt != "auto" else sim.stable_dt()
                rem = end - sim.time
                if 1e-9 * dt < rem < 2.0 * dt:
                    # the last one or two steps share what is left evenly: P* answers the discrete
                    # divergence residual with rho0/tau, so a sliver last step leaves the final
                    # pressure field at its noisiest (Taylor-Green l0 0.04: L1_p 0.089 with the
                    # sliver, 0.058 with two even steps; docs/pressure-study.md, sixth session)
                    dt = rem / math.ceil(rem / dt - 1e-9)
                try:
                    sim.step(dt)
                    self.dt_min, self.dt_max = min(self.dt_min, dt), max(self.dt_max, dt)
                    self._check(dt)
                except SimulationError as e:
                    raise self._fail(e) from None
                except Exception as e:  # a bug: keep the state for the report, then show the traceback
                    self._fail(SimulationError(f"{type(e).__name__}: {e}"))
                    raise
                try:
                    self.sample()
                    if sim.time >= self.next_out - 1e-9 * interval:
                        self.write_frame()
                        self.next_out += interval
                except OSError as e:
                    raise _output_error(out, e) from None
                if self._checkpoint_due():
                    self.checkpoint()
                bar.update(sim.time, sim.step_count)
            if self.stop_signal is not None:
                self.checkpoint()
                try:
                    self.write_summary("interrupted")
                except OSError as e:
                    raise _output_error(out, e) from None
                sig = signal.Signals(self.stop_signal).name
                where = f"; checkpoint {out / CHECKPOINT}, continue with: mpsflow run --resume {out}" if out else ""
                raise RunInterrupted(self.stop_signal, f"interrupted by {sig} at step {sim.step_count}, "
                                                       f"t = {sim.time:.6g} s{where}")
            self.checkpoint()
        finally:
            self._restore_signals()
            bar.close()
            if self.csv_fd is not None:
                os.close(self.csv_fd)
                self.csv_fd = None
        try:
            return self.finish()
        except OSError as e:
            raise _output_error(out, e) from None

    # ------------------------------------------------------------------ results
    def summary(self, status: str) -> dict:
        sim, case = self.sim, self.case
        wall = self.wall_before + (_time.perf_counter() - self._t_loop)
        n_total = int(getattr(sim, "n", 0)) or int(sim.summary().get("vertices", 0))
        s = {
            "case": case.case.name,
            "method": case.solver.method,
            "dim": case.dim,
            "status": status,
            "particles": sim.counts() if hasattr(sim, "counts") else {},
            "steps": sim.step_count,
            "simulated_time": sim.time,
            "wall_seconds": wall,
            "setup_seconds": self.t_setup,
            "particle_steps_per_s": n_total * sim.step_count / wall if wall > 0 else 0.0,
            "wall_seconds_per_simulated_second": wall / sim.time if sim.time > 0 else 0.0,
            "dt_min": float(self.dt_min) if math.isfinite(self.dt_min) else 0.0,
            "dt_max": float(self.dt_max),
            "frames": self.frame_no,
        }
        if self.resumed_at:
            s["resumed_at_steps"] = list(self.resumed_at)
        s.update(sim.summary())
        return s

    def write_summary(self, status: str, error: str | None = None, extra: dict | None = None) -> dict:
        s = self.summary(status)
        if error:
            s["error"] = error
        s.update(extra or {})
        if self.outdir is not None:
            write_text_atomic(self.outdir / "summary.json", json.dumps(s, indent=2, default=_json_default) + "\n")
        return s

    def finish(self) -> Result:
        case, sim, outdir = self.case, self.sim, self.outdir
        summary = self.summary("completed")
        probes = {k: np.asarray(v) for k, v in self.series.items()}
        fr = sim.frame()
        files: list[str] = []
        result = Result(case=case, out=outdir, probes=probes, pos=fr["points"].copy(),
                        vel=fr["point_data"].get("velocity", np.zeros(0)).copy(),
                        pressure=fr["point_data"].get("pressure", np.zeros(0)).copy(),
                        kind=fr["point_data"].get("kind", np.zeros(0, np.int32)).copy(),
                        summary=summary, sim=sim, files=files)
        if outdir is not None:
            files += ["case.toml", "probes.csv"]
            if self.pvd is not None:
                files += [f"{self.name}.pvd"] + [f for _, f in self.pvd.entries]
            if case.output.animation and self.movie:
                from .io.movie import write_animation, write_snapshots

                files.append(write_animation(self.movie, outdir, title=case.case.name).name)
                files.append(write_snapshots(self.movie, outdir, title=case.case.name).name)
            if case.output.plot:
                from .io.plots import validation_plot

                p = validation_plot(result, outdir)
                if p is not None:
                    files.append(p.name)
                    summary["validation_plot"] = p.name
            files.append(CHECKPOINT)
            summary["files"] = files + ["summary.json"]
            write_text_atomic(outdir / "summary.json", json.dumps(summary, indent=2, default=_json_default) + "\n")
        return result


def _output_error(out: Path | None, e: Exception) -> CaseError:
    """A write into the output folder failed (full, removed, read-only): one line, exit 2."""
    what = getattr(e, "strerror", None) or (str(e).splitlines()[0] if str(e) else type(e).__name__)
    fn = getattr(e, "filename", None)
    name = f" {Path(fn).name}" if fn else ""
    hint = ""
    if out is not None and (out / CHECKPOINT).is_file():
        hint = f"; the last checkpoint is complete: free space and continue with mpsflow run --resume {out}"
    return CaseError(f"output folder {str(out)!r}: cannot write{name}: {what}{hint}")


class _OwnGlobalRandom:
    """Seed numpy's global generator for the run (or set a checkpoint's state); give the caller's back after."""

    def __init__(self, state=None):
        self.state = state

    def __enter__(self):
        self.saved = np.random.get_state()
        if self.state is None:
            np.random.seed(RUN_SEED)
        else:
            np.random.set_state(self.state)

    def __exit__(self, *exc):
        np.random.set_state(self.saved)
        return False


def run(case: Case | str, out: str | os.PathLike | None = None, force: bool = False,
        progress: bool | None = None, overrides=None) -> Result:
    """Run a case; write its results into ``out`` (None: keep everything in memory only).

    With an output folder the run writes ``checkpoint.h5`` at the start, every
    ``output.checkpoint_interval`` seconds of wall time (and ``output.checkpoint_sim_interval``
    of simulated time), at the end and on SIGINT/SIGTERM (then :class:`RunInterrupted`);
    :func:`resume` continues it. A :class:`SimulationError` leaves the state of the failure in
    ``<name>_failed.vtu`` and ``failed_state.h5``.
    """
    if not isinstance(case, Case):
        case = load_case(case, overrides)
    created = _missing_dirs(Path(out)) if out is not None else []
    outdir = prepare_output(out, force) if out is not None else None
    t_start = _time.perf_counter()
    try:
        with _OwnGlobalRandom():
            sim = make_simulation(case)
            r = _Run(case, outdir, sim, _time.perf_counter() - t_start, progress)
            return r.execute()
    except CaseError:
        if outdir is not None and not any(outdir.iterdir()):
            _remove_dirs(created)  # refused before anything was written: leave nothing behind
        raise


def resume(out: str | os.PathLike, case: Case | str | None = None, overrides=None,
           progress: bool | None = None) -> Result:
    """Continue the run in folder ``out`` from its ``checkpoint.h5``; same outputs as a run never stopped.

    The case is ``out/case.toml`` with ``overrides`` applied (e.g. a later ``time.end``). If
    ``case`` is given too (with the same overrides) it must resolve to the same case.
    """
    outdir = Path(out)
    if not outdir.is_dir():
        raise CaseError(f"--resume {str(out)!r}: no such output folder")
    ck = read_checkpoint(outdir / CHECKPOINT)
    saved = tomllib.loads(ck.case_text)
    here = outdir / "case.toml"
    if here.is_file():
        try:
            saved = tomllib.loads(here.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise CaseError(f"--resume {str(out)!r}: case.toml is unreadable: {str(e).splitlines()[0]}") from None
    resolved = load_input(saved, overrides)
    if case is not None:
        given = case if isinstance(case, Case) else load_input(case, overrides)
        diff = _first_difference(given.to_dict(), resolved.to_dict())
        if diff:
            key, a, b = diff
            raise CaseError(f"--resume {str(out)!r}: the case given differs from the run's at '{key}' "
                            f"({a!r} here, {b!r} in {here}); leave the case out to resume the run's own")
    t_start = _time.perf_counter()
    with _OwnGlobalRandom(ck.rng):
        sim = make_simulation(resolved)
        restore_simulation(sim, ck)
        diff = _first_difference(resolved.to_dict(), load_input(tomllib.loads(ck.case_text)).to_dict())
        if diff:
            key, a, b = diff
            print(f"mpsflow: resuming with a changed case ('{key}' = {a!r}, was {b!r}): no longer the same run "
                  f"bit for bit", file=sys.stderr)
        r = _Run(resolved, outdir, sim, _time.perf_counter() - t_start, progress)
        try:
            r.restore(ck)
        except OSError as e:
            raise _output_error(outdir, e) from None
        return r.execute()


def load_input(source, overrides=None) -> Case:
    """:func:`load_case` for input from the command line: any failure is a one-line :class:`CaseError`.

    load_case reports what it knows as CaseError; anything else it raises on a hostile file or
    ``--set`` (a bug to report) is still bad input, not a crash.
    """
    try:
        return load_case(source, overrides)
    except CaseError:
        raise
    except Exception as e:  # noqa: BLE001
        what = source if isinstance(source, (str, os.PathLike)) else "the case"
        sets = f" with --set {' '.join(map(str, overrides))}" if overrides else ""
        raise CaseError(f"{str(what)!r}{sets} cannot be read: {type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}") from None


def _first_difference(a, b, prefix: str = ""):
    """(dotted key, a value, b value) of the first difference of two nested case dicts, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{prefix}.{i}")
            if d:
                return d
        return None
    return None if a == b else (prefix, a, b)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
