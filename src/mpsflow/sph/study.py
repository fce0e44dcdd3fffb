"""MPS beside WCSPH on the same cases: accuracy, particle-steps/s, wall seconds per simulated second.

    python -m mpsflow.sph.study [--out runs/mps-vs-sph] [--docs docs] [--quick]

:func:`run_study` runs both methods (MPS with its default scheme) on

* ``dam_break_2d``: the surge front against Martin & Moyce (1952), RMS error with the best time shift;
* ``hydrostatic_2d``: the bottom-centre pressure against rho g H;
* ``dam_break_lobovsky_2d`` when that case file ships: the wall pressure sensors and water
  levels against Lobovsky et al. (2014) (shared/validation CSVs);
* PySPH's own ``dam_break_2d`` set-up (water 1 x 2 m in a 4 x 4 m tank, dx = 0.03 m): speed only;

and writes the table between the ``study`` markers of ``docs/mps-vs-sph.md`` and the plots
in ``docs/img/``. ``quick`` uses coarse spacings and short runs (a few minutes in all).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import time as _time
from pathlib import Path

import numpy as np

from .. import load_case, run, validation
from ..studies.pressure import COMPARE_L0  # the one spacing both studies compare Lobovsky at
from ..case import QUIET_OUTPUT as QUIET
from ..case import builtin_cases
from ..errors import CaseError, SimulationError
from ..validation import front_errors, martin_moyce_front, read_csv

BEGIN, END = "<!-- study:begin -->", "<!-- study:end -->"
METHODS = ("mps", "wcsph")
LOBOVSKY = "dam_break_lobovsky_2d"
L_MM = 0.146  # dam_break_2d column width (Martin & Moyce's a)


def pysph_setup() -> dict:
    """Overrides that turn dam_break_2d into PySPH's dam_break_2d set-up (pysph/examples/dam_break_2d.py:
    fluid 1 x 2 m, tank 4 x 4 m, dx = 0.03 m), for the speed comparison."""
    return {"fluid.block.0.max": [1.0, 2.0], "tank.max": [4.0, 4.0], "particles.spacing": 0.03,
            "probe": [{"name": "front", "kind": "front", "axis": 0}], "case.name": "pysph_dam_break_2d",
            "case.validation": "none"}


def _default_docs() -> Path:
    root = Path(__file__).resolve().parents[3]
    return root / "docs" if (root / "pyproject.toml").is_file() else Path("docs")


def _threads() -> int:
    try:
        import numba

        return int(numba.get_num_threads())
    except Exception:  # pragma: no cover
        return 0


def _run(name: str, method: str, overrides: dict, out: Path):
    """One run; returns (result or None, row with speed figures or the error)."""
    case = load_case(name, {**QUIET, **overrides, "solver.method": method})
    row = {"case": case.case.name, "method": method, "l0": case.particles.spacing}
    t0 = _time.perf_counter()
    try:
        res = run(case, out / f"{case.case.name}_{method}", force=True)
    except (CaseError, SimulationError) as e:
        row["error"] = str(e).splitlines()[0]
        row["wall_seconds"] = _time.perf_counter() - t0
        return None, row
    s = res.summary
    row.update({"particles": res.sim.n, "fluid": s["particles"]["fluid"], "steps": s["steps"],
                "simulated_time": s["simulated_time"], "wall_seconds": s["wall_seconds"],
                "particle_steps_per_s": s["particle_steps_per_s"],
                "wall_per_simulated_s": s["wall_seconds_per_simulated_second"],
                "leaked": int(res.sim.leaked().size), "wall_reflections": s.get("wall_reflections", 0)})
    if method == "wcsph":
        row.update({"sound_speed": s["sound_speed"], "dt_bound_by": s["dt_bound_by"], "max_mach": s["max_mach"]})
    return res, row


# ----------------------------------------------------------------------------- cases
def _dam_break(out, quick):
    ov = {"particles.spacing": L_MM / 25, "time.end": 0.27} if quick else {"time.end": 0.3}
    rows, curves = [], {}
    for m in METHODS:
        res, row = _run("dam_break_2d", m, ov, out)
        if res is not None:
            base, best, shift = front_errors(res.probes["time"], res.probes["front"], L_MM)
            row.update({"front_rms": base, "front_rms_shifted": best, "front_shift": shift})
            curves[m] = (res.probes["time"], res.probes["front"], shift, res)
        rows.append(row)
    return rows, curves


def _hydrostatic(out, quick):
    ov = {"particles.spacing": 0.02, "time.end": 1.0} if quick else {"time.end": 2.0}
    settle = 0.3 if quick else 0.5
    rows, curves = [], {}
    for m in METHODS:
        res, row = _run("hydrostatic_2d", m, ov, out)
        if res is not None:
            case = res.case
            H = max(b.max[-1] for b in case.fluid.block)
            t = res.probes["time"]
            p = res.probes["bottom"] / (case.fluid.density * 9.81 * H)
            s = t >= settle
            row.update({"bottom_mean": float(p[s].mean()), "bottom_std": float(p[s].std()),
                        "speed_max": float(np.sqrt((res.vel[res.kind == 0] ** 2).sum(1)).max())})
            curves[m] = (t, p)
        rows.append(row)
    return rows, curves


def _lobovsky(out, quick):
    case0 = load_case(LOBOVSKY)
    # both methods at l0 = 6 mm (the case ships at 3 mm, where weakly-compressible SPH's sound-speed
    # step would take hours on two cores); quick: 12 mm, to 0.8 s
    ov = ({"particles.spacing": 2 * COMPARE_L0, "time.end": min(case0.time.end, 0.8)} if quick
          else {"particles.spacing": COMPARE_L0})
    pres = read_csv("lobovsky2014_H300_event5_pressure.csv")
    levels = read_csv("lobovsky2014_H300_water_levels.csv")
    level_cols = {"H1": "H1_2", "H2": "H2_3", "H3": "H3_3", "H4": "H4_4"}  # TNL-SPH's choice of repetitions
    rows, curves = [], {}
    for m in METHODS:
        res, row = _run(LOBOVSKY, m, ov, out)
        if res is not None:
            case = res.case
            H = max(b.max[-1] for b in case.fluid.block)
            rho, g = case.fluid.density, abs(case.physics.gravity[-1])
            T = res.probes["time"] * math.sqrt(g / H)
            sensors = {}
            for p in case.probe:
                key = p.name.upper()
                if p.kind == "pressure" and key in pres:
                    sim = res.probes[p.name] / (rho * g * H)
                    sensors[key] = _sensor(T, sim, pres["T"], pres[key], math.sqrt(H / g))
                    curves.setdefault(m, {})[key] = (T, sim)
                elif p.kind == "height" and key in level_cols:
                    col = level_cols[key]
                    sim = res.probes[p.name] / H
                    ok = levels["T"] <= T[-1]
                    if ok.sum() > 10:
                        diff = np.interp(levels["T"][ok], T, sim) - levels[col][ok]
                        sensors[key] = {"level_rms": float(np.sqrt(np.mean(diff ** 2)))}
                    curves.setdefault(m, {})[key] = (T, sim)
            row["sensors"] = sensors
        rows.append(row)
    return rows, curves, pres, levels


def _sensor(T, p, Te, pe, t_scale) -> dict:
    """A wall pressure trace against the experiment's over the simulated range of T: the shared
    validation.impact_metrics (arrival, first peak, plateau mean and noise) of both, or, without
    it, the largest value and its time."""
    sel = Te <= T[-1]
    metrics = getattr(validation, "impact_metrics", None)
    if metrics is not None:
        out = {k: v for k, v in metrics(T, p, t_scale).items()}
        out.update({f"{k}_exp": v for k, v in metrics(Te[sel], pe[sel], t_scale).items()})
        return out
    k, ke = int(np.nanargmax(p)), int(np.argmax(pe[sel]))
    return {"first_peak": float(p[k]), "arrival_T": float(T[k]), "first_peak_exp": float(pe[sel][ke]),
            "arrival_T_exp": float(Te[sel][ke])}


def _speed(out, quick):
    ov = {**pysph_setup(), "time.end": 0.05 if quick else 0.3}
    return [_run("dam_break_2d", m, ov, out)[1] for m in METHODS]


# ----------------------------------------------------------------------------- plots
def _plots(img: Path, dam, hyd, lob):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}
    g = 9.81
    style = {"mps": ("C0", "MPS"), "wcsph": ("C3", "WCSPH")}
    if dam:
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        Te, Ze = martin_moyce_front()
        ax.plot(Te, Ze, "ko", mfc="none", label="Martin & Moyce 1952 (n²=2)")
        for m, (t, z, shift, _res) in dam.items():
            c, lab = style[m]
            T = t * math.sqrt(2 * g / L_MM)
            ax.plot(T, z / L_MM, "-", color=c, label=lab)
            ax.plot(T + shift, z / L_MM, "--", color=c, alpha=0.6, label=f"{lab}, shifted {shift:+.2f}")
        ax.set(xlabel="T = t √(2g/L)", ylabel="Z = x / L", xlim=(0, 3.6), ylim=(1, 4.2), title="dam_break_2d front")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        files["front"] = img / "mps-vs-sph_front.png"
        fig.savefig(files["front"], dpi=110)
        plt.close(fig)
        fig, axes = plt.subplots(1, len(dam), figsize=(5.2 * len(dam), 3.6), squeeze=False)
        for ax, (m, (_t, _z, _s, res)) in zip(axes[0], dam.items()):
            show = res.kind != 2
            sc = ax.scatter(res.pos[show, 0], res.pos[show, 1], c=res.pressure[show] / (1000 * g * 2 * L_MM),
                            s=1.5, cmap="viridis", vmin=0, vmax=1.2)
            ax.set_aspect("equal")
            ax.set_title(f"{style[m][1]}, t = {res.summary['simulated_time']:.2f} s")
            fig.colorbar(sc, ax=ax, label="p / (ρ g 2L)", shrink=0.8)
        fig.tight_layout()
        files["snapshot"] = img / "mps-vs-sph_dam_break_snapshot.png"
        fig.savefig(files["snapshot"], dpi=110)
        plt.close(fig)
    if hyd:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for m, (t, p) in hyd.items():
            ax.plot(t, p, lw=0.8, color=style[m][0], label=style[m][1])
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhspan(0.98, 1.02, color="0.85", zorder=0, label="±2%")
        ax.set(xlabel="t [s]", ylabel="bottom p / (ρ g H)", ylim=(0.6, 1.4), title="hydrostatic_2d bottom pressure")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        files["hydrostatic"] = img / "mps-vs-sph_hydrostatic.png"
        fig.savefig(files["hydrostatic"], dpi=110)
        plt.close(fig)
    if lob:
        curves, pres, levels = lob
        keys = sorted({k for c in curves.values() for k in c})
        if keys:
            fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.2 * len(keys)), squeeze=False, sharex=True)
            for ax, k in zip(axes[:, 0], keys):
                if k in pres:
                    ax.plot(pres["T"], pres[k], "k-", lw=0.6, label="Lobovsky 2014 (event 5)")
                    ax.set_ylabel(f"{k}: p/(ρgH)")
                else:
                    col = {"H1": "H1_2", "H2": "H2_3", "H3": "H3_3", "H4": "H4_4"}[k]
                    ax.plot(levels["T"], levels[col], "k-", lw=0.6, label="Lobovsky 2014")
                    ax.set_ylabel(f"{k}: h/H")
                for m, c in curves.items():
                    if k in c:
                        ax.plot(*c[k], lw=0.8, color=style[m][0], label=style[m][1])
                ax.grid(alpha=0.3)
            axes[0, 0].legend(fontsize=8)
            axes[-1, 0].set_xlabel("T = t √(g/H)")
            fig.tight_layout()
            files["lobovsky"] = img / "mps-vs-sph_lobovsky.png"
            fig.savefig(files["lobovsky"], dpi=110)
            plt.close(fig)
    return files


# ----------------------------------------------------------------------------- report
def _fmt(x, spec, pct=False):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(100 * x, spec) + "%" if pct else format(x, spec)


def _table(results: dict, quick: bool) -> str:
    lines = []
    today = _dt.date.today().isoformat()
    lines.append(f"Measured by `mpsflow.sph.study.run_study` ({'quick' if quick else 'full'} mode) on {today}, "
                 f"{platform.machine()}, {os.cpu_count()} cores, {results['threads']} numba thread(s); "
                 f"load average {results['load']}. Wall times are those of a machine shared with other work.")
    lines.append("")
    lines.append("| case | method | l0 [m] | particles | steps | accuracy | particle-steps/s "
                 "| wall s per simulated s | notes |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in results["rows"]:
        if "error" in r:
            acc, note = "failed", r["error"]
        elif "front_rms_shifted" in r:
            acc = (f"front RMS {_fmt(r['front_rms_shifted'], '.2f', True)} (shift {r['front_shift']:+.3f}), "
                   f"{_fmt(r['front_rms'], '.1f', True)} unshifted")
            note = ""
        elif "bottom_mean" in r:
            acc = f"bottom p {r['bottom_mean']:.4f} ρgH ± {_fmt(r['bottom_std'], '.2f', True)}"
            note = f"max speed at end {r['speed_max']:.2g} m/s"
        elif r.get("sensors"):
            parts = []
            for k, v in sorted(r["sensors"].items()):
                if "first_peak" in v:
                    txt = (f"{k}: arrival T {_fmt(v['arrival_T'], '.2f')} ({_fmt(v['arrival_T_exp'], '.2f')}), "
                           f"first peak {_fmt(v['first_peak'], '.2f')} ({_fmt(v['first_peak_exp'], '.2f')})")
                    if "plateau_mean" in v:
                        txt += (f", plateau {_fmt(v['plateau_mean'], '.2f')} ({_fmt(v['plateau_mean_exp'], '.2f')})"
                                f" ± {_fmt(v['noise_rms'], '.2f')} ({_fmt(v['noise_rms_exp'], '.2f')})")
                    parts.append(txt)
                else:
                    parts.append(f"{k} level RMS {v['level_rms']:.3f} H")
            acc, note = "p/(ρgH), experiment in brackets: " + "; ".join(parts), ""
        else:
            acc, note = "speed only", ""
        if "error" not in r:
            extra = []
            if r["method"] == "wcsph":
                extra.append(f"c0 {r['sound_speed']:.1f} m/s, dt by {r['dt_bound_by']}, max Mach {r['max_mach']:.3f}")
            extra.append(f"leaks {r['leaked']}, wall guard {r['wall_reflections']}")
            note = "; ".join([n for n in [note, *extra] if n])
            lines.append(f"| {r['case']} | {r['method']} | {r['l0']:.5g} | {r['particles']} | {r['steps']} | {acc} | "
                         f"{r['particle_steps_per_s']:.3g} | {r['wall_per_simulated_s']:.3g} | {note} |")
        else:
            lines.append(f"| {r['case']} | {r['method']} | {r['l0']:.5g} | — | — | {acc} | — | — | {note} |")
    lines.append("")
    for key, title in (("front", "dam_break_2d front"), ("snapshot", "dam_break_2d at the end of the run"),
                       ("hydrostatic", "hydrostatic_2d bottom pressure"), ("lobovsky", "Lobovsky sensors")):
        if key in results["plots"]:
            lines.append(f"![{title}](img/{results['plots'][key].name})")
            lines.append("")
    if not results["lobovsky"]:
        lines.append(f"(`{LOBOVSKY}` is not among the shipped cases yet; the study runs it once it is.)")
        lines.append("")
    return "\n".join(lines)


def _write_doc(doc: Path, block: str) -> None:
    text = doc.read_text() if doc.is_file() else "# MPS and WCSPH side by side\n\n## Measured\n\n"
    new = f"{BEGIN}\n{block}\n{END}"
    if BEGIN in text and END in text:
        a, b = text.index(BEGIN), text.index(END) + len(END)
        text = text[:a] + new + text[b:]
    else:
        text = text.rstrip("\n") + "\n\n" + new + "\n"
    doc.write_text(text)


def run_study(out_dir, quick: bool = False, docs_dir=None) -> dict:
    """Run MPS and WCSPH on the study cases into ``out_dir``; write docs/mps-vs-sph.md's table and the
    plots in docs/img/. Returns {"rows": [...one dict per run...], "plots": {...}, "doc": path, ...}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    docs = Path(docs_dir) if docs_dir is not None else _default_docs()
    img = docs / "img"
    img.mkdir(parents=True, exist_ok=True)
    rows = []
    dam_rows, dam = _dam_break(out, quick)
    rows += dam_rows
    hyd_rows, hyd = _hydrostatic(out, quick)
    rows += hyd_rows
    lob = None
    has_lob = LOBOVSKY in builtin_cases()
    if has_lob:
        lob_rows, curves, pres, levels = _lobovsky(out, quick)
        rows += lob_rows
        lob = (curves, pres, levels)
    rows += _speed(out, quick)
    plots = _plots(img, dam, hyd, lob)
    try:
        load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        load = "n/a"
    results = {"rows": rows, "plots": plots, "quick": quick, "threads": _threads(), "load": load,
               "lobovsky": has_lob}
    doc = docs / "mps-vs-sph.md"
    _write_doc(doc, _table(results, quick))
    results["doc"] = doc
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpsflow.sph.study")
    ap.add_argument("--out", default="runs/mps-vs-sph")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    res = run_study(a.out, a.quick, a.docs)
    print(res["doc"].read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
