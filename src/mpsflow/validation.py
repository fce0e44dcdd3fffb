"""Reference data and comparisons used by the validation plots, the tests and `make validate`.

Experiment data come from ``shared/validation`` beside the repository when it is
there (each CSV names its source and units), else from the copy shipped in
``mpsflow/data``.
"""
from __future__ import annotations

import io
import math
from importlib import resources
from pathlib import Path

import numpy as np

MM_FRONT = "mm1952_n2-2_a2p25in_surge_front.csv"


def data_path(name: str) -> Path:
    for base in (Path(__file__).resolve().parents[3] / "shared" / "validation",
                 Path.cwd().parent / "shared" / "validation"):
        if (base / name).is_file():
            return base / name
    return Path(str(resources.files("mpsflow") / "data" / name))


def read_csv(name: str) -> dict[str, np.ndarray]:
    """Columns of a validation CSV ('#' lines are its header notes)."""
    lines = [ln for ln in data_path(name).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    head = lines[0].split(",")
    arr = np.genfromtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", dtype=float)
    arr = arr.reshape(len(lines) - 1, len(head))
    return {h: arr[:, k] for k, h in enumerate(head)}


def martin_moyce_front() -> tuple[np.ndarray, np.ndarray]:
    """Martin & Moyce (1952), n^2 = 2: T = t sqrt(2g/a), Z = z/a."""
    d = read_csv(MM_FRONT)
    return d["T"], d["Z"]


def front_errors(t, front, L, g=9.81, t_range=(0.5, 3.0), shifts=np.linspace(-0.5, 0.5, 201)):
    """RMS relative error of the simulated front Z(T) against Martin & Moyce over T in t_range.

    Returns (rms without shift, rms with the best shift, best shift): the simulated
    curve is evaluated at T_exp - shift (a positive shift: the simulation runs ahead).
    """
    T = np.asarray(t) * math.sqrt(2 * g / L)
    Z = np.asarray(front) / L
    Te, Ze = martin_moyce_front()
    sel = (Te >= t_range[0]) & (Te <= t_range[1])
    Te, Ze = Te[sel], Ze[sel]

    def rms(s):
        tt = Te - s
        ok = (tt >= T[0]) & (tt <= T[-1])
        if ok.sum() < len(Te):
            return np.inf
        return float(np.sqrt(np.mean(((np.interp(tt, T, Z) - Ze) / Ze) ** 2)))

    base = rms(0.0)
    vals = np.array([rms(s) for s in shifts])
    k = int(np.argmin(vals))
    return base, float(vals[k]), float(shifts[k])
