"""Runs that survive (issue 7): checkpoint and resume, SIGKILL / SIGINT / SIGTERM, blow-up guard, full disk.

A small dam break (2196 particles, 113 steps to t = 0.1 s) with a checkpoint every 0.2 s of
wall time and every 0.01 s of simulated time. "The same run" means byte-identical VTU arrays and probes.csv and the same
summary.json apart from the timings.
"""
import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np
import pytest

from mpsflow import load_case
from mpsflow.cli import main
from mpsflow.io.checkpoint import FAILED_NAME, read_checkpoint, restore_simulation, same_state, write_checkpoint
from mpsflow.runner import TIMING_KEYS, _is_temp, make_simulation, run

BASE = ["time.end=0.1", "particles.spacing=0.006", "output.interval=0.02", "output.animation=false",
        "output.plot=false"]
SETS = BASE + ["output.checkpoint_interval=0.2", "output.checkpoint_sim_interval=0.01"]
STEPS = 113  # of the run above
ENV = {**os.environ, "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS", "1")}


def _cli(*args):
    out = []
    for s in SETS:
        out += ["--set", s]
    return [sys.executable, "-m", "mpsflow", "run", "dam_break_2d", *args, "--quiet", *out]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("ref") / "run"
    run(load_case("dam_break_2d", SETS), out, progress=False)
    return out


def _frames(d: Path) -> list[tuple[str, str]]:
    return [(x.get("timestep"), x.get("file")) for x in ET.parse(d / "particles.pvd").getroot().iter("DataSet")]


def _summary(d: Path) -> dict:
    s = json.loads((d / "summary.json").read_text())
    for k in (*TIMING_KEYS, "resumed_at_steps"):
        s.pop(k, None)
    return s


def assert_same_run(ref: Path, other: Path) -> None:
    assert (other / "probes.csv").read_bytes() == (ref / "probes.csv").read_bytes()
    frames = _frames(ref)
    assert _frames(other) == frames
    for _, f in frames:
        a, b = meshio.read(ref / f), meshio.read(other / f)
        assert a.points.tobytes() == b.points.tobytes(), f
        assert sorted(a.point_data) == sorted(b.point_data)
        for k in a.point_data:
            assert a.point_data[k].dtype == b.point_data[k].dtype and \
                a.point_data[k].tobytes() == b.point_data[k].tobytes(), (f, k)
    assert _summary(other) == _summary(ref)


def assert_every_file_parses(d: Path) -> None:
    """What a SIGKILL leaves: complete files, plus hidden temporaries that --resume removes."""
    for p in d.iterdir():
        if p.name.startswith("."):
            assert _is_temp(p), p
            continue
        if p.suffix == ".vtu":
            assert len(meshio.read(p).points) > 0
        elif p.suffix == ".pvd":
            for _, f in _frames(d):
                assert (d / f).is_file()
        elif p.suffix == ".csv":
            lines = p.read_text().split("\n")
            assert lines[-1] == ""  # ends with a complete line
            ncol = len(lines[0].split(","))
            for ln in lines[1:-1]:
                vals = [float(x) for x in ln.split(",")]
                assert len(vals) == ncol
        elif p.suffix == ".toml":
            tomllib.loads(p.read_text())
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".h5":
            read_checkpoint(p)
        else:
            raise AssertionError(f"unexpected file {p.name}")


def _wait_lines(path: Path, n: int, proc, timeout=60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.is_file() and path.read_bytes().count(b"\n") >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"run ended early: {proc.stderr.read()}")
        time.sleep(0.005)
    raise AssertionError("run too slow")


def test_restored_simulation_continues_bit_identically(tmp_path):
    case = load_case("dam_break_2d", SETS)
    a = make_simulation(case)
    for _ in range(9):
        a.step(a.stable_dt())
    ck = write_checkpoint(tmp_path / "c.h5", a, {"frame_no": 1}, "")
    b = make_simulation(case)
    restore_simulation(b, read_checkpoint(ck))
    assert same_state(a, b) == []
    # P* and P[n+1] (real pressure on: two arrays); with it off one array in the run, one again
    assert (b.pressure is b.pressure_temporal) == (a.pressure is a.pressure_temporal)
    for _ in range(25):
        dt = a.stable_dt()
        assert b.stable_dt() == dt
        a.step(dt)
        b.step(dt)
    assert [d for d in same_state(a, b) if not d.startswith("timers.")] == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sigkill_then_resume_is_the_same_run(tmp_path, reference, seed):
    rng = random.Random(seed)
    out = tmp_path / "run"
    proc = subprocess.Popen(_cli("--out", str(out)), env=ENV, stderr=subprocess.PIPE, text=True)
    _wait_lines(out / "probes.csv", rng.randint(30, 100), proc)  # the header and one line per step
    time.sleep(rng.uniform(0.0, 0.05))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert_every_file_parses(out)
    ck = read_checkpoint(out / "checkpoint.h5")
    assert 0 < ck.step < STEPS
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    assert not any(p.name.startswith(".") for p in out.iterdir())
    assert json.loads((out / "summary.json").read_text())["resumed_at_steps"] == [ck.step]
    assert_same_run(reference, out)


def test_sigint_checkpoints_exits_130_and_resumes(tmp_path, reference):
    out = tmp_path / "run"
    proc = subprocess.Popen(_cli("--out", str(out)), env=ENV, stderr=subprocess.PIPE, text=True)
    _wait_lines(out / "probes.csv", 57, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "interrupted by SIGINT" in lines[0] and "--resume" in lines[0], err
    s = json.loads((out / "summary.json").read_text())
    ck = read_checkpoint(out / "checkpoint.h5")  # complete, and at the step the run stopped
    assert s["status"] == "interrupted" and ck.step == s["steps"] and 55 <= ck.step < STEPS
    assert_every_file_parses(out)
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    assert_same_run(reference, out)


def test_sigterm_in_process_exits_143_and_resume_rebuilds_the_animation(tmp_path, monkeypatch, capsys):
    sets = ["time.end=0.04", "particles.spacing=0.006", "output.interval=0.01", "output.plot=false"]
    ref = tmp_path / "ref"
    run(load_case("dam_break_2d", sets), ref, progress=False)
    import mpsflow.runner as runner

    real = runner.make_simulation

    def stopping_simulation(case):  # SIGTERM to ourselves during step 23
        sim = real(case)
        step = sim.step

        def step_and_signal(dt):
            if sim.step_count == 22:
                os.kill(os.getpid(), signal.SIGTERM)
            return step(dt)

        sim.step = step_and_signal
        return sim

    out = tmp_path / "run"
    monkeypatch.setattr(runner, "make_simulation", stopping_simulation)
    args = ["--quiet"] + [x for s in sets for x in ("--set", s)]
    assert main(["run", "dam_break_2d", "--out", str(out), *args]) == 143
    assert "interrupted by SIGTERM at step 23" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handlers given back
    monkeypatch.setattr(runner, "make_simulation", real)
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    assert_same_run(ref, out)
    # the frames before the stop came back from the VTU files: the same pictures
    assert (out / "snapshot.png").read_bytes() == (ref / "snapshot.png").read_bytes()


@pytest.mark.parametrize("sets, words", [
    (["time.dt=0.05"], ["step 1,", "Courant number", "hint: reduce time.courant"]),
    # the rest start holds the column at step 0 (its pressure is the least squares of grad P = rho0 g);
    # the first step's fall of g dt^2 then trips the Courant check
    (["physics.gravity=[0.0, -1.0e5]"], ["step 1,", "Courant number", "hint: reduce time.courant"]),
    (["solver.max_iterations=1"], ["step 0,", "pressure solve did not converge"]),
])
def test_blow_up_stops_with_exit_3_and_keeps_the_state(tmp_path, sets, words):
    # in a subprocess: the violent cases put particles on top of each other, which the PPE
    # assembly (mps/ppe.py _row_counts vs _fill) does not survive in the same process for long
    out = tmp_path / "run"
    r = subprocess.run(_cli("--out", str(out), *[x for s in sets for x in ("--set", s)]), env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mpsflow: simulation stopped:"), r.stderr
    for w in words:
        assert w in lines[0]
    assert "particles_failed.vtu" in lines[0] and "last good checkpoint" in lines[0]
    assert len(meshio.read(out / "particles_failed.vtu").points) == 2196
    assert read_checkpoint(out / FAILED_NAME).step <= 1
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["steps"] <= 1 and s["error"] in lines[0]
    assert_every_file_parses(out)


def test_full_disk_mid_run_exits_2_and_resumes(tmp_path, monkeypatch, capsys, reference):
    import mpsflow.runner as runner

    real = runner.write_vtu
    count = [0]

    def full_disk(path, *a, **k):
        count[0] += 1
        if count[0] == 4:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(runner, "write_vtu", full_disk)
    out = tmp_path / "run"
    args = [x for s in SETS for x in ("--set", s)]
    assert main(["run", "dam_break_2d", "--out", str(out), "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "No space left on device" in err and "particles_00003.vtu" in err
    assert "--resume" in err
    assert_every_file_parses(out)
    monkeypatch.setattr(runner, "write_vtu", real)
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    assert_same_run(reference, out)


def test_resume_refusals_are_one_line_exit_2(tmp_path, capsys, reference):
    def refused(argv, words):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "Traceback" not in err
        for w in words:
            assert w in err, err

    empty = tmp_path / "empty"
    empty.mkdir()
    refused(["run", "--resume", str(empty)], ["no checkpoint"])
    refused(["run", "--resume", str(tmp_path / "nothing")], ["no such output folder"])
    refused(["run", "--resume", str(reference), "--force"], ["--force and --resume"])
    refused(["run", "hydrostatic_2d", "--resume", str(reference)], ["differs", "case."])
    refused(["run"], ["CASE"])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "checkpoint.h5").write_bytes(b"not hdf5")
    (bad / "case.toml").write_text((reference / "case.toml").read_text())
    refused(["run", "--resume", str(bad)], ["unreadable"])
    # another spacing is another model: the saved arrays do not fit
    other = tmp_path / "other"
    other.mkdir()
    for f in ("checkpoint.h5", "case.toml", "probes.csv", "particles.pvd"):
        (other / f).write_bytes((reference / f).read_bytes())
    refused(["run", "--resume", str(other), "--set", "particles.spacing=0.008"], ["does not fit", "shape"])


def test_unwritable_output_folder_exit_2_nothing_written(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    args = [x for s in SETS for x in ("--set", s)]
    assert main(["run", "dam_break_2d", "--out", str(blocker / "sub" / "run"), "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not writable" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_checkpoint_sim_interval_and_initial_checkpoint(tmp_path):
    out = tmp_path / "run"
    case = load_case("dam_break_2d", BASE + ["time.end=0.03", "output.checkpoint_interval=0",
                                             "output.checkpoint_sim_interval=0.01"])
    res = run(case, out, progress=False)
    ck = read_checkpoint(out / "checkpoint.h5")
    assert ck.step == res.summary["steps"] and ck.time == res.summary["simulated_time"]
    assert ck.runner["next_checkpoint_sim"] == pytest.approx(0.04)
    assert "checkpoint.h5" in res.summary["files"] and np.isfinite(res.pos).all()
