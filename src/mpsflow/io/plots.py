"""Validation plots of the built-in cases (PNG)."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .. import validation as val  # noqa: E402
from .atomic import atomic_path  # noqa: E402


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path


def martin_moyce_plot(result, out_dir) -> Path:
    """Front Z = x/L against T = t sqrt(2g/L) with Martin & Moyce (1952), n^2 = 2."""
    case = result.case
    L = case.fluid.block[0].max[0] - case.fluid.block[0].min[0]
    g = abs(case.physics.gravity[-1])
    t = result.probes["time"]
    front = result.probes[[p.name for p in case.probe if p.kind == "front"][0]]
    T = t * math.sqrt(2 * g / L)
    Te, Ze = val.martin_moyce_front()
    base, best, shift = val.front_errors(t, front, L, g)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(T, front / L, "-", label=f"mpsflow {case.solver.method.upper()}")
    ax.plot(T + shift, front / L, "--", alpha=0.7, label=f"mpsflow, shifted by {shift:+.2f}")
    ax.plot(Te, Ze, "o", mfc="none", label="Martin & Moyce 1952 (n²=2)")
    ax.set_xlabel("T = t √(2g/L)")
    ax.set_ylabel("Z = x / L")
    ax.set_xlim(0, max(3.5, min(T[-1], 4)))
    ax.set_ylim(1, 4.5)
    ax.grid(alpha=0.3)
    ax.set_title(f"{case.case.name}: RMS err {100 * base:.1f}% (shifted {100 * best:.1f}%)")
    ax.legend()
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "validation_front.png")


def hydrostatic_plot(result, out_dir) -> Path:
    """Pressure against depth at the end of the run, with p = rho g (H - y)."""
    case = result.case
    H = max(b.max[-1] for b in case.fluid.block)
    rho = case.fluid.density
    g = abs(case.physics.gravity[-1])
    f = result.kind == 0
    y = result.pos[f, -1]
    p = result.pressure[f]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.5))
    a1.plot(p / (rho * g * H), y / H, ".", ms=2, alpha=0.5, label="particles, P")
    yy = np.linspace(0, H, 50)
    a1.plot((H - yy) / H, yy / H, "k-", label="ρ g (H − y)")
    a1.set_xlabel("p / (ρ g H)")
    a1.set_ylabel("y / H")
    a1.legend()
    a1.grid(alpha=0.3)
    for probe in case.probe:
        if probe.kind == "pressure":
            a2.plot(result.probes["time"], result.probes[probe.name] / (rho * g * H), lw=0.8, label=probe.name)
    a2.axhline(1.0, color="k", lw=0.8)
    a2.set_xlabel("t [s]")
    a2.set_ylabel("p / (ρ g H)")
    a2.legend()
    a2.grid(alpha=0.3)
    fig.suptitle(case.case.name)
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "validation_hydrostatic.png")


def lobovsky_plot(result, out_dir) -> Path:
    """Downstream-wall pressure at the four sensors against Lobovsky et al. (2014), H = 0.3 m."""
    case = result.case
    H = max(b.max[-1] for b in case.fluid.block)
    rho = case.fluid.density
    g = abs(case.physics.gravity[-1])
    ts = math.sqrt(H / g)
    T = result.probes["time"] / ts
    exp = val.lobovsky_pressure()
    names = [p.name for p in case.probe if p.kind == "pressure"]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.3 * len(names)), sharex=True, squeeze=False)
    for ax, n in zip(axes[:, 0], names):
        p = result.probes[n] / (rho * g * H)
        m = val.impact_metrics(T, p, ts)
        ax.plot(T, p, lw=0.8, label="mpsflow")
        if n in exp:
            e = val.impact_metrics(exp["T"], exp[n], ts)
            ax.plot(exp["T"], exp[n], "k-", lw=0.6, alpha=0.6, label="Lobovsky et al. 2014 (event 5)")
            ax.set_title(f"{n}: arrival T {m['arrival_T']:.2f} (exp {e['arrival_T']:.2f}), plateau "
                         f"{m['plateau_mean']:.2f} (exp {e['plateau_mean']:.2f}), noise "
                         f"{100 * m['noise_fraction']:.0f}% of mean", fontsize=9)
        ax.axvspan(3.0, 5.5, color="0.9", zorder=0)
        ax.set_ylabel("p / (ρ g H)")
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.2, 3.5)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("T = t √(g/H)")
    axes[-1, 0].set_xlim(0, max(7.0, float(T[-1])))
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "validation_lobovsky.png")


def probe_plot(result, out_dir) -> Path:
    """Every probe against time (cases without a reference)."""
    case = result.case
    names = [p.name for p in case.probe]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for n in names:
        ax.plot(result.probes["time"], result.probes[n], lw=0.8, label=n)
    ax.set_xlabel("t [s]")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(case.case.name)
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "probes.png")


def validation_plot(result, out_dir) -> Path | None:
    kind = result.case.case.validation
    if kind == "martin_moyce":
        return martin_moyce_plot(result, out_dir)
    if kind == "hydrostatic":
        return hydrostatic_plot(result, out_dir)
    if kind == "lobovsky":
        return lobovsky_plot(result, out_dir)
    if result.case.probe:
        return probe_plot(result, out_dir)
    return None
