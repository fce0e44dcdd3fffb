"""Built-in shell cases: the [shell] tables validate, run, give finite probes/frames,
and their prescribed motions are followed exactly."""
import math
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from mpsflow.shell import ShellSection, ShellSimulation

CASES = Path(__file__).resolve().parents[2] / "src" / "mpsflow" / "cases"
NAMES = ["cloth_hanging", "cloth_drape_sphere", "flag_wind", "butterfly_wing", "flower_petal"]


def load_case(name):
    d = tomllib.loads((CASES / f"{name}.toml").read_text())
    ns = types.SimpleNamespace
    assert d["solver"]["method"] == "shell"
    return ns(case=ns(**d["case"]), physics=ns(**d["physics"]), time=ns(**{"dt_max": None, **d["time"]}),
              solver=ns(**d["solver"]), output=ns(**d["output"]),
              probe=[ns(**{"at": None, "axis": None, "component": None, "interval": None, **p})
                     for p in d.get("probe", [])],
              shell=ShellSection.model_validate(d["shell"]))


@pytest.mark.parametrize("name", NAMES)
def test_case_runs(name):
    case = load_case(name)
    sim = ShellSimulation(case)
    dt = case.time.dt if isinstance(case.time.dt, float) else sim.stable_dt()
    for _ in range(3):
        stats = sim.step(dt)
    sim.check()
    assert sim.step_count == 3 and math.isclose(sim.time, 3 * dt)
    fr = sim.frame()
    assert fr["points"].shape == (sim.mesh.n_vertices, 3)
    assert fr["triangles"].shape == (sim.mesh.n_faces, 3)
    assert all(v.shape[0] == sim.mesh.n_faces for v in fr["cell_data"].values())
    pv = sim.probe_values()
    assert set(pv) == {p.name for p in case.probe} and all(np.isfinite(list(pv.values())))
    xy, c = sim.movie_frame()
    assert xy.shape == (sim.mesh.n_vertices, 2) and c.shape == (sim.mesh.n_vertices,)
    s = sim.summary()
    assert s["vertices"] == sim.mesh.n_vertices and s["steps"] == 3
    if case.shell.integrator == "implicit" and case.shell.linear == "cg":
        assert stats["cg_residual"] <= case.shell.cg_tol


def test_butterfly_root_follows_prescribed_rotation():
    case = load_case("butterfly_wing")
    sim = ShellSimulation(case)
    mo, idx = sim.motions[0]
    for _ in range(240):  # 0.12 s: past the ramp
        sim.step(case.time.dt)
    sim.check()
    ang = math.radians(mo.amplitude) * math.sin(2 * math.pi * mo.frequency * sim.time)
    X = sim.X[idx]
    side = sim.mesh.side[idx]
    # rotation about x: z = y sin(side*a) for root vertices (rest z = 0)
    assert np.allclose(sim.x[idx, 2], X[:, 1] * np.sin(side * ang), atol=1e-12)
    # both wings move mirror-symmetrically
    n = sim.mesh.n_vertices // 2
    assert np.allclose(sim.x[:n, 2], sim.x[n:, 2], atol=1e-9)
    assert np.allclose(sim.x[:n, 1], -sim.x[n:, 1], atol=1e-9)


def test_petal_has_curved_rest_shape_and_droops():
    case = load_case("flower_petal")
    sim = ShellSimulation(case)
    assert np.abs(sim.op.theta0).max() > 0.05  # curved rest shape: nonzero rest dihedral angles
    e0 = sim.energies()["elastic"]
    assert e0 < 1e-14  # the rest shape is stress free
    for _ in range(100):
        sim.step(case.time.dt)
    tip = np.argmax(sim.X[:, 0])
    assert sim.u[tip, 2] < -1e-4  # droops under gravity


def test_strict_config_rejects_unknown_keys():
    with pytest.raises(ValidationError):
        ShellSection.model_validate({"integrator": "implicit", "bogus": 1})
    with pytest.raises(ValidationError):
        ShellSection.model_validate({"linear": "gmres"})
    with pytest.raises(ValidationError):
        ShellSection.model_validate({"mesh": {"kind": "file"}})
