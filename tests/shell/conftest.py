"""Stand-in for the lead's validated case object (attributes only)."""
from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest

from mpsflow.shell.config import ShellSection

# shared/validation sits beside the repository (CI lays a copy there)
_CANDIDATES = [Path(__file__).resolve().parents[3] / "shared" / "validation", Path("/work/shared/validation")]
VALIDATION = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])


def make_case(shell: dict, gravity=(0.0, 0.0, -9.81), end=1.0, dt="auto", interval=0.05, probes=(), dim=3):
    ns = types.SimpleNamespace
    return ns(case=ns(name="test", dim=dim, description=""), physics=ns(gravity=list(gravity)),
              time=ns(end=end, dt=dt, courant=None, dt_max=None), solver=ns(method="shell"),
              output=ns(interval=interval),
              probe=[ns(name=p.get("name"), kind=p.get("kind"), at=p.get("at"), axis=p.get("axis"),
                        component=p.get("component"), interval=None) for p in probes],
              shell=ShellSection.model_validate(shell))


def read_csv_rows(name: str) -> list[list[str]]:
    rows = []
    for line in (VALIDATION / name).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        rows.append(line.split(","))
    return rows


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
