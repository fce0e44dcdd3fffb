import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "validation"


@pytest.fixture(scope="session")
def shared_validation() -> Path:
    if not SHARED.is_dir():
        pytest.skip("shared/validation is not beside the repository")
    return SHARED


os.environ.setdefault("MPLBACKEND", "Agg")
