"""Bad input: one line on stderr naming the key and the value, exit 2, nothing written."""
import subprocess
import sys
from pathlib import Path

import pytest

from mpsflow import CaseError, load_case
from mpsflow.cli import main

DAM = Path(__file__).resolve().parents[1] / "src" / "mpsflow" / "cases" / "dam_break_2d.toml"


@pytest.mark.parametrize("overrides, words", [
    (["time.edn=0.5"], ["unknown key", "time.edn"]),
    (["particles.spacing=-0.01"], ["particles.spacing", "-0.01"]),
    (["particles.spacing=0"], ["particles.spacing", "0"]),
    (["case.dim=\"two\""], ["case.dim", "two"]),
    (["time.end=\"long\""], ["time.end", "long"]),
    (["fluid.block.0.max=[0.146, 0.5]"], ["fluid.block.0", "outside the tank"]),
    (["probe.1.at=[2.0, 0.003]"], ["probe.1.at", "outside the domain"]),
    (["physics.gravity=[0.0, -9.81, 0.0]"], ["physics.gravity", "2 components"]),
    (["solver.method=\"magic\""], ["solver.method", "magic"]),
    (["output.vtu=1"], ["output.vtu", "1"]),
    (["particles.spacing=1e-6"], ["particles.spacing", "max_count"]),
])
def test_bad_values_name_the_key_and_value(overrides, words):
    with pytest.raises(CaseError) as e:
        load_case("dam_break_2d", overrides)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_block_overlapping_obstacle(tmp_path):
    text = DAM.read_text() + "\n[[obstacle]]\nmin = [0.1, 0.0]\nmax = [0.2, 0.05]\n"
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(CaseError, match=r"fluid\.block\.0.*overlaps obstacle\.0"):
        load_case(p)


def test_unknown_builtin_lists_available():
    with pytest.raises(CaseError) as e:
        load_case("dam_brake_2d")
    assert "dam_brake_2d" in str(e.value) and "dam_break_2d" in str(e.value) and "hydrostatic_2d" in str(e.value)


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[case\nname = 1\n")
    with pytest.raises(CaseError, match="TOML syntax"):
        load_case(p)


@pytest.mark.parametrize("args", [
    ["run", "no_such_case"],
    ["run", "dam_break_2d", "--set", "time.end=-1"],
    ["run", "dam_break_2d", "--set", "tank.wall_layers=\"x\""],
    ["run", "dam_break_2d", "--set", "nokey"],
])
def test_cli_exit_2_one_line_nothing_written(tmp_path, args):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mpsflow", *args, "--out", str(out)], capture_output=True,
                       text=True, cwd=tmp_path)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()
    assert not any(tmp_path.iterdir())


def test_non_empty_output_is_refused_without_force(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    keep = out / "precious.txt"
    keep.write_text("mine")
    code = main(["run", "hydrostatic_2d", "--out", str(out), "--set", "time.end=0.001", "--quiet"])
    assert code == 2
    assert "not empty" in capsys.readouterr().err
    assert keep.read_text() == "mine" and len(list(out.iterdir())) == 1


def test_overrides_reach_nested_keys():
    c = load_case("dam_break_2d", ["time.end=0.5", "particles.spacing=0.004", "probe.1.at=[0.584, 0.01]",
                                   "solver.preconditioner=amg"])
    assert c.time.end == 0.5 and c.particles.spacing == 0.004 and c.probe[1].at == [0.584, 0.01]
    assert c.solver.preconditioner == "amg"


def test_cases_command_lists_builtins(capsys):
    assert main(["cases"]) == 0
    out = capsys.readouterr().out
    for name in ("dam_break_2d", "hydrostatic_2d", "dam_break_3d"):
        assert name in out


def test_cli_study_runs_the_named_study_with_its_options(monkeypatch, capsys, tmp_path):
    """`mpsflow study pressure` hands --quick/--out/--docs to the study; an unknown study is exit 2."""
    import mpsflow.studies.pressure as study

    seen = []
    monkeypatch.setattr(study, "main", lambda argv: seen.append(argv) or 0)
    assert main(["study", "pressure", "--quick", "--out", str(tmp_path / "o"), "--docs", str(tmp_path / "d")]) == 0
    assert seen == [["--quick", "--out", str(tmp_path / "o"), "--docs", str(tmp_path / "d")]]
    assert main(["study", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]
    assert not (tmp_path / "o").exists()


def test_warmup_refuses_an_unknown_method_in_one_line(capsys):
    assert main(["warmup", "mps", "no_such_method"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'no_such_method'" in err and "mps3d" in err
