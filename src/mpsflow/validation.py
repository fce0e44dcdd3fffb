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


LOBOVSKY = "lobovsky2014_H300_event5_pressure.csv"


def lobovsky_pressure() -> dict[str, np.ndarray]:
    """Lobovsky et al. (2014), H = 0.3 m, one repetition: T = t sqrt(g/H), P1..P4 = p/(rho g H)."""
    return read_csv(LOBOVSKY)


def moving_average(t, p, window):
    """Centred moving average of p(t) over ``window`` seconds (t need not be uniform)."""
    t = np.asarray(t, float)
    p = np.asarray(p, float)
    c = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])
    lo = np.interp(t - window / 2, t, c)
    hi = np.interp(t + window / 2, t, c)
    span = np.minimum(t + window / 2, t[-1]) - np.maximum(t - window / 2, t[0])
    return np.where(span > 0, (hi - lo) / np.where(span > 0, span, 1.0), p)


def impact_metrics(T, p, t_scale, window=(3.0, 5.5), smooth_s=0.011):
    """Wall-sensor figures of a dam-break pressure trace p/(rho g H) against T = t sqrt(g/H):
    arrival (first T with p > 0.5), first peak (max over arrival..arrival+0.5), plateau mean and
    noise (rms of p minus its ``smooth_s``-second moving average) over ``window`` in T, the noise
    as a fraction of the plateau mean. ``t_scale`` = sqrt(H/g) converts T to seconds."""
    T = np.asarray(T, float)
    p = np.asarray(p, float)
    ok = np.isfinite(p)
    T, p = T[ok], p[ok]
    above = np.flatnonzero(p > 0.5)
    arrival = float(T[above[0]]) if above.size else math.nan
    peak = float(p[(T >= arrival) & (T <= arrival + 0.5)].max()) if above.size else math.nan
    sel = (T >= window[0]) & (T <= window[1])
    smooth = moving_average(T * t_scale, p, smooth_s)
    mean = float(p[sel].mean()) if sel.any() else math.nan
    noise = float(np.sqrt(np.mean((p[sel] - smooth[sel]) ** 2))) if sel.any() else math.nan
    return {"arrival_T": arrival, "first_peak": peak, "plateau_mean": mean, "noise_rms": noise,
            "noise_fraction": noise / mean if mean else math.nan}


def taylor_green_pressure_error(pos, p, t, re=100.0):
    """L1_p = mean |p - p_e| / max |p_e| of a Taylor-Green pressure field (issue 3), each with its
    mean removed: p_e = -e^{2bt} (cos 4 pi x + cos 4 pi y) / 4, b = -8 pi^2 / Re (rho = U = 1, the
    unit box; shared/validation/analytic_taylor_green_2d.csv). ``pos`` n x 2, ``p`` n."""
    x, y = pos[:, 0], pos[:, 1]
    b = -8 * math.pi ** 2 / re
    pe = -math.exp(2 * b * t) * (np.cos(4 * np.pi * x) + np.cos(4 * np.pi * y)) / 4
    pe = pe - pe.mean()
    return float(np.abs((p - p.mean()) - pe).mean() / np.abs(pe).max())

