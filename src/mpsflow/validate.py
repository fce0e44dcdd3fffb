"""`make validate`: the foundation's validation runs, with their figures written to docs/.

    python -m mpsflow.validate [--out runs/validate] [--docs docs]

Runs hydrostatic_2d (2 s) and dam_break_2d at l0 and l0/sqrt(2) (to T = 3.3),
compares them with the references in shared/validation and writes
docs/validation.md and the plots in docs/img/.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import shutil
from pathlib import Path

import numba
import numpy as np

from . import load_case, run
from .validation import front_errors


def _hydrostatic(out: Path):
    case = load_case("hydrostatic_2d", ["output.progress=false"])
    res = run(case, out / "hydrostatic_2d", force=True)
    t = res.probes["time"]
    p = res.probes["bottom"] / (case.fluid.density * 9.81 * 0.5)
    s = t >= 0.5
    return res, {"mean": float(p[s].mean()), "std": float(p[s].std()), "min": float(p[s].min()),
                 "max": float(p[s].max()),
                 "speed_max": float(np.sqrt((res.vel[res.kind == 0] ** 2).sum(1)).max())}


def _dam(out: Path, factor: float, tag: str):
    l0 = 0.00292 * factor
    case = load_case("dam_break_2d", ["output.progress=false", "time.end=0.3", f"particles.spacing={l0}",
                                      f"case.name=dam_break_2d_{tag}"])
    res = run(case, out / f"dam_break_2d_{tag}", force=True)
    base, best, shift = front_errors(res.probes["time"], res.probes["front"], 0.146)
    return res, {"l0": l0, "fluid": res.summary["particles"]["fluid"], "rms": base, "rms_shifted": best,
                 "shift": shift, "pss": res.summary["particle_steps_per_s"], "wall": res.summary["wall_seconds"],
                 "steps": res.summary["steps"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpsflow.validate")
    ap.add_argument("--out", default="runs/validate")
    ap.add_argument("--docs", default="docs")
    a = ap.parse_args(argv)
    out, docs = Path(a.out), Path(a.docs)
    (docs / "img").mkdir(parents=True, exist_ok=True)
    hres, h = _hydrostatic(out)
    d1res, d1 = _dam(out, 1.0, "l0")
    d2res, d2 = _dam(out, 1 / math.sqrt(2), "fine")
    L = 0.146
    T = np.linspace(0.5, 3.0, 26) / math.sqrt(2 * 9.81 / L)
    za = np.interp(T, d1res.probes["time"], d1res.probes["front"])
    zb = np.interp(T, d2res.probes["time"], d2res.probes["front"])
    spread = float(np.max(np.abs(za - zb) / zb))
    for src, dst in ((out / "hydrostatic_2d" / "validation_hydrostatic.png", "hydrostatic_2d.png"),
                     (out / "dam_break_2d_l0" / "validation_front.png", "dam_break_2d_front.png"),
                     (out / "dam_break_2d_fine" / "validation_front.png", "dam_break_2d_fine_front.png")):
        if src.is_file():
            shutil.copy(src, docs / "img" / dst)
    today = _dt.date.today().isoformat()
    text = f"""# Validation of the MPS foundation

Measured by `make validate` on {today}, {platform.machine()} ({platform.processor() or 'cpu'}), {os.cpu_count()} cores, {numba.get_num_threads()} numba thread(s).
MPS with the default scheme of `[solver]` (docs/pressure-study.md); the reported pressure is the real pressure P[n+1]
(seed sections 25-26; P*, eq 41, is the field `pressure_temporal`).

## hydrostatic_2d (still water H = 0.5 m, l0 = 0.01 m, 2500 fluid particles, 2 s)

Bottom-centre probe over 0.5 s <= t <= 2 s, in units of rho g H:

| mean | std | min | max | largest particle speed at the end |
|---|---|---|---|---|
| {h['mean']:.4f} | {100 * h['std']:.2f}% | {h['min']:.3f} | {h['max']:.3f} | {h['speed_max']:.3g} m/s |

![hydrostatic](img/hydrostatic_2d.png)

## dam_break_2d front against Martin & Moyce (1952), n^2 = 2, 0.5 <= T <= 3

| l0 [m] | fluid particles | RMS error | RMS error, best shift | shift in T | steps | particle-steps/s | wall s |
|---|---|---|---|---|---|---|---|
| {d1['l0']:.5f} | {d1['fluid']} | {100 * d1['rms']:.2f}% | {100 * d1['rms_shifted']:.2f}% | {d1['shift']:+.3f} | {d1['steps']} | {d1['pss']:.3g} | {d1['wall']:.0f} |
| {d2['l0']:.5f} | {d2['fluid']} | {100 * d2['rms']:.2f}% | {100 * d2['rms_shifted']:.2f}% | {d2['shift']:+.3f} | {d2['steps']} | {d2['pss']:.3g} | {d2['wall']:.0f} |

Largest front difference between the two spacings over 0.5 <= T <= 3: {100 * spread:.2f}%.
MPS runs ahead of the experiment because the experiment's gate opens in finite time
(Koshizuka & Oka report 12-15%).

![front](img/dam_break_2d_front.png)
"""
    (docs / "validation.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
