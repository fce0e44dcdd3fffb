"""Hostile input (issue 7, point 5): every malformed case file or ``--set`` exits 2 with one line,
no traceback, and writes nothing.

Hypothesis builds the malformed cases from the valid dam break: one bad value (wrong type,
NaN, infinite, negative, out of range), an unknown or missing key, a table where a value
belongs, absurd sizes (particle count, memory), or a TOML syntax error. Every mutation is
invalid by construction; a case that is accepted fails the test (the run itself is replaced
by an assertion, so nothing is simulated).
"""
import contextlib
import datetime
import io
import math
import tempfile
import tomllib
from pathlib import Path
from unittest import mock

import pytest
import tomli_w
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import mpsflow.runner
from mpsflow.cli import main

DAM = Path(mpsflow.runner.__file__).parent / "cases" / "dam_break_2d.toml"
BASE_TEXT = DAM.read_text()
BASE = tomllib.loads(BASE_TEXT)
NAME_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")

# ----------------------------------------------------------------------------- invalid values
text = st.text(max_size=12)
datetimes = st.datetimes(min_value=datetime.datetime(1, 1, 1), max_value=datetime.datetime(9999, 1, 1))
not_number = st.one_of(text, st.booleans(), st.lists(st.floats(), max_size=3),
                       st.dictionaries(st.text(min_size=1, max_size=4), st.integers(), min_size=1, max_size=2),
                       datetimes)


def bad_float(lo=None, lo_incl=False, hi=None, hi_incl=False, finite=False):
    """Floats outside [lo, hi] (open or closed ends), NaN, -inf, +inf where refused, non-numbers."""
    opts = [st.just(math.nan), not_number]
    if lo is not None:
        opts.append(st.floats(max_value=math.nextafter(lo, -math.inf) if lo_incl else lo, allow_nan=False))
    if hi is not None:
        opts.append(st.floats(min_value=math.nextafter(hi, math.inf) if hi_incl else hi, allow_nan=False))
    if hi is not None or finite:
        opts.append(st.just(math.inf))
    return st.one_of(*opts)


def bad_int(lo=None, hi=None):
    opts = [st.floats(allow_nan=True), text, st.booleans(), st.lists(st.integers(), max_size=3)]
    if lo is not None:
        opts.append(st.integers(max_value=lo - 1, min_value=lo - 10**20))
    if hi is not None:
        opts.append(st.integers(min_value=hi + 1, max_value=hi + 10**20))
    return st.one_of(*opts)


bad_bool = st.one_of(st.integers(), st.floats(), text, st.lists(st.booleans(), min_size=1, max_size=2))


def bad_enum(*allowed):
    return st.one_of(text.filter(lambda s: s not in allowed), st.integers(), st.floats(), st.booleans())


bad_name = st.one_of(st.just(""), st.text(min_size=1, max_size=10).filter(lambda s: not set(s) <= NAME_CHARS),
                     st.integers(), st.booleans())


def bad_vec(n):
    ok = st.floats(-1.0, 1.0)
    return st.one_of(
        st.integers(0, 5).filter(lambda k: k != n).flatmap(lambda k: st.lists(ok, min_size=k, max_size=k)),
        st.lists(st.one_of(ok, st.sampled_from([math.nan, math.inf, -math.inf])), min_size=n, max_size=n)
        .filter(lambda v: not all(math.isfinite(x) for x in v)),
        st.lists(text, min_size=n, max_size=n), st.floats(), text)


BAD_VALUES = {
    "case.name": bad_name,
    "case.dim": st.one_of(st.integers().filter(lambda d: d not in (2, 3)), st.floats(), text),
    "case.validation": bad_enum("none", "martin_moyce", "hydrostatic"),
    "case.description": st.one_of(st.integers(), st.floats(), st.lists(text, max_size=2)),
    "particles.spacing": bad_float(lo=0, finite=True),
    "particles.max_count": bad_int(lo=1),
    "particles.max_memory_gb": bad_float(lo=0, finite=True),
    "fluid.density": bad_float(lo=0, finite=True),
    "fluid.viscosity": bad_float(lo=0, lo_incl=True, finite=True),
    "fluid.block.0.min": bad_vec(2),
    "fluid.block.0.max": bad_vec(2),
    "tank.min": bad_vec(2),
    "tank.max": bad_vec(2),
    "tank.open_top": bad_bool,
    "tank.headroom": bad_float(lo=0, hi=100, hi_incl=True),
    "tank.wall_layers": bad_int(1, 6),
    "tank.dummy_layers": bad_int(0, 6),
    "physics.gravity": bad_vec(2),
    "time.end": bad_float(lo=0, finite=True),
    "time.dt": st.one_of(st.floats(max_value=0.0), st.just(math.nan), st.just(math.inf),
                         text.filter(lambda s: s != "auto"), st.booleans()),
    "time.courant": bad_float(lo=0, hi=1, hi_incl=True),
    "time.dt_max": bad_float(lo=0, finite=True),
    "solver.method": bad_enum("mps", "shell", "wcsph"),
    "solver.re_number_density": bad_float(lo=1, hi=5, hi_incl=True),
    "solver.re_gradient": bad_float(lo=1, hi=5, hi_incl=True),
    "solver.re_laplacian": bad_float(lo=1, hi=5, hi_incl=True),
    "solver.surface_threshold": bad_float(lo=0, hi=1),
    "solver.surface_detection": bad_enum("number_density", "distribution", "count", "count_wall"),
    "solver.relaxation": bad_float(lo=0, hi=1, hi_incl=True),
    "solver.source": bad_enum("number_density", "mixed"),
    "solver.compressibility": bad_float(lo=0, lo_incl=True, finite=True),
    "solver.collision_distance": bad_float(lo=0, lo_incl=True, hi=1),
    "solver.restitution": bad_float(lo=0, lo_incl=True, hi=1, hi_incl=True),
    "solver.clamp_negative_pressure": bad_bool,
    "solver.tolerance": bad_float(lo=0, hi=1),
    "solver.max_iterations": bad_int(lo=1),
    "solver.preconditioner": bad_enum("jacobi", "ssor", "dic", "mic", "ic0", "amg", "multigrid", "auto"),
    "solver.neighbor_skin": bad_float(lo=0, lo_incl=True, hi=2, hi_incl=True),
    "output.interval": bad_float(lo=0, finite=True),
    "output.vtu": bad_bool,
    "output.animation": bad_bool,
    "output.checkpoint_interval": bad_float(lo=0, lo_incl=True, finite=True),
    "output.checkpoint_sim_interval": bad_float(lo=0, lo_incl=True, finite=True),
    "probe.0.name": bad_name,
    "probe.0.kind": text.filter(lambda s: s not in ("pressure", "height", "front")),
    "probe.0.axis": st.one_of(st.integers().filter(lambda a: a not in (0, 1)), st.floats(), text),
    "probe.1.at": bad_vec(2),
    "probe.3.at": bad_vec(1),
    "probe.2.interval": bad_float(lo=0),
}

# values that are well-formed but absurd: the size checks refuse them before allocating
ABSURD = st.one_of(
    st.tuples(st.just("particles.spacing"), st.floats(1e-12, 1e-5)),  # > 5e6 particles
    st.tuples(st.just("particles.max_count"), st.integers(1, 5000)),  # the case has ~7900
    st.tuples(st.just("particles.max_memory_gb"), st.floats(1e-9, 0.25)),  # needs > 0.3 GB
    st.tuples(st.just("tank.max"), st.tuples(st.floats(1e4, 1e308), st.floats(1e4, 1e308)).map(list)),
    st.tuples(st.just("fluid.block.0.max"), st.tuples(st.floats(0.6, 1e300), st.floats(0.5, 1e300)).map(list)),
    st.tuples(st.just("probe.1.at"), st.tuples(st.floats(1.0, 1e300), st.floats(-1.0, 1.0)).map(list)),
    st.tuples(st.just("tank.min"), st.just([0.6, 0.0])),  # min above max
)

TABLES = ["", "case", "particles", "fluid", "fluid.block.0", "tank", "physics", "time", "solver", "output",
          "probe.0", "probe.1"]
REQUIRED = ["case", "case.name", "case.dim", "particles", "particles.spacing", "fluid", "fluid.block",
            "fluid.block.0.min", "fluid.block.0.max", "tank", "tank.min", "tank.max", "physics",
            "physics.gravity", "time", "time.end", "probe.0.name", "probe.0.kind", "probe.1.at"]


def _node(data, dotted):
    node = data
    for part in [p for p in dotted.split(".") if p]:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
    return node


def _set(data, dotted, value):
    *head, last = dotted.split(".")
    node = _node(data, ".".join(head))
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value


def _delete(data, dotted):
    *head, last = dotted.split(".")
    node = _node(data, ".".join(head))
    if isinstance(node, list):
        del node[int(last)]
    else:
        del node[last]


def _copy():
    return tomllib.loads(BASE_TEXT)


@st.composite
def malformed_data(draw):
    """(kind of mutation, case dict)."""
    data = _copy()
    kind = draw(st.sampled_from(["value", "value", "value", "absurd", "unknown", "missing", "structure"]))
    if kind == "value":
        key = draw(st.sampled_from(sorted(BAD_VALUES)))
        _set(data, key, draw(BAD_VALUES[key]))
    elif kind == "absurd":
        key, value = draw(ABSURD)
        _set(data, key, value)
    elif kind == "unknown":
        table = draw(st.sampled_from(TABLES))
        key = "x_" + draw(st.text(max_size=10))
        _node(data, table)[key] = draw(st.one_of(st.integers(), st.floats(), text, st.booleans()))
    elif kind == "missing":
        _delete(data, draw(st.sampled_from(REQUIRED)))
    else:  # a table where a value belongs, or a value where a table belongs
        key = draw(st.sampled_from(["case", "time", "physics", "fluid", "fluid.block", "tank", "solver", "output",
                                    "probe", "probe.0", "time.end", "tank.min", "particles.spacing"]))
        table_expected = key in ("case", "time", "physics", "fluid", "fluid.block", "tank", "solver", "output",
                                 "probe", "probe.0")
        value = draw(st.one_of(st.integers(), text, st.floats()) if table_expected else
                     st.dictionaries(st.sampled_from(["a", "b", "min"]), st.integers(), min_size=1))
        _set(data, key, value)
    return kind, data


@st.composite
def broken_toml(draw):
    """Case text that is not valid TOML (or not UTF-8)."""
    lines = BASE_TEXT.split("\n")
    at = draw(st.integers(0, len(lines)))
    how = draw(st.sampled_from(["header", "duplicate_table", "duplicate_key", "junk", "truncate", "bytes"]))
    if how == "header":
        lines.insert(at, "[" + draw(st.text(max_size=8)))
    elif how == "duplicate_table":
        lines += ["[time]", "end = 0.5"]
    elif how == "duplicate_key":
        lines.insert(lines.index("[time]") + 1, "end = 0.5")
    elif how == "junk":
        lines.insert(at, draw(st.text(min_size=1, max_size=20)))
    elif how == "truncate":
        cut = draw(st.integers(1, len(BASE_TEXT) - 1))
        lines = BASE_TEXT[:cut].split("\n")
    raw = "\n".join(lines).encode("utf-8", "surrogatepass")
    if how == "bytes":
        pos = draw(st.integers(0, len(raw)))
        raw = raw[:pos] + draw(st.sampled_from([b"\xff", b"\xc3(", b"\x00", b"\x80\x80"])) + raw[pos:]
    try:
        tomllib.loads(raw.decode("utf-8"))
        parses = True
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        parses = False
    assume(not parses)
    return how, raw


def _accepted(*a, **k):
    raise AssertionError("a malformed case was accepted")


def _run_cli(argv) -> tuple[int, str, str]:
    err, out = io.StringIO(), io.StringIO()
    with mock.patch.object(mpsflow.runner, "run", _accepted), mock.patch.object(mpsflow.runner, "resume", _accepted), \
            contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue(), out.getvalue()


def _assert_refused(folder: Path, argv, keep: set):
    out = folder / "out"
    code, err, stdout = _run_cli([*argv, "--out", str(out), "--quiet"])
    lines = err.split("\n")
    assert code == 2, err
    assert len(lines) == 2 and lines[1] == "" and lines[0].startswith("mpsflow: error: "), repr(err)
    assert "Traceback" not in err and stdout == ""
    assert not out.exists()
    assert {p.name for p in folder.iterdir()} == keep


def _dump(data) -> bytes:
    try:
        return tomli_w.dumps(data).encode("utf-8", "surrogatepass")
    except (TypeError, ValueError):  # tomli_w cannot write some generated keys / values
        assume(False)


SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                                      HealthCheck.data_too_large])


@settings(max_examples=800, **SETTINGS)
@given(malformed_data())
def test_malformed_case_files_exit_2_one_line_nothing_written(case):
    kind, data = case
    raw = _dump(data)
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        (folder / "case.toml").write_bytes(raw)
        _assert_refused(folder, ["run", str(folder / "case.toml")], {"case.toml"})


@settings(max_examples=300, **SETTINGS)
@given(broken_toml())
def test_broken_toml_exit_2_one_line_nothing_written(case):
    how, raw = case
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        (folder / "case.toml").write_bytes(raw)
        _assert_refused(folder, ["run", str(folder / "case.toml")], {"case.toml"})


def _literal(value) -> str:
    """A value as the right side of ``--set KEY=VALUE`` (TOML)."""
    return tomli_w.dumps({"v": value})[len("v = "):].rstrip("\n")


@st.composite
def bad_override(draw):
    if draw(st.booleans()):
        key = draw(st.sampled_from(sorted(k for k, v in BAD_VALUES.items())))
        value = draw(BAD_VALUES[key])
        assume(not isinstance(value, dict))
    else:
        key, value = draw(ABSURD)
    try:
        return f"{key}={_literal(value)}"
    except (TypeError, ValueError):
        assume(False)


@settings(max_examples=200, **SETTINGS)
@given(st.one_of(bad_override(), st.text(max_size=15).map(lambda s: "x_" + s + "=1"),
                 st.text(max_size=10).filter(lambda s: "=" not in s)))
def test_malformed_overrides_exit_2_one_line_nothing_written(item):
    with tempfile.TemporaryDirectory() as d:
        _assert_refused(Path(d), ["run", "dam_break_2d", "--set", item], set())


@pytest.mark.parametrize("item", [
    "physics.gravity.0.x=1",  # an array element used as a table
    "physics.gravity=[nan, -9.81]",
    "time.end=1e400",
    "particles.spacing=1e-300",
    "tank.max=[1e308, 1e308]",
    "particles.max_memory_gb=0.01",
    "solver.max_iterations=1.5",
    'case.name="two\nlines"',
])
def test_hostile_examples(tmp_path, item):
    _assert_refused(tmp_path, ["run", "dam_break_2d", "--set", item], set())


def test_case_path_that_is_a_folder_or_missing(tmp_path):
    (tmp_path / "dir.toml").mkdir()
    _assert_refused(tmp_path, ["run", str(tmp_path / "dir.toml")], {"dir.toml"})
    _assert_refused(tmp_path, ["run", str(tmp_path / "nope.toml")], {"dir.toml"})
