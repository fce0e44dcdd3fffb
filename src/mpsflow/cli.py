"""Command line: ``mpsflow cases`` and ``mpsflow run CASE [--out DIR] [--set KEY=VALUE ...] [--force]``."""
from __future__ import annotations

import argparse
import sys

from .errors import CaseError, SimulationError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpsflow", description="Particle-method simulator (MPS, thin shells).")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("cases", help="list the built-in cases")
    r = sub.add_parser("run", help="run a case (built-in name or .toml file)")
    r.add_argument("case", help="built-in case name or path to a .toml case file")
    r.add_argument("--out", help="output folder (default runs/<case name>)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case key by its dotted path, e.g. --set time.end=0.5 (repeatable)")
    r.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    return p




def main(argv=None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed its one-line usage error
        return 2 if e.code else 0
    try:
        if args.command == "cases":
            from .case import list_cases

            for name, desc in list_cases():
                print(f"{name:24s} {desc}")
            return 0
        from .case import load_case
        from .runner import run

        case = load_case(args.case, args.overrides)
        out = args.out or f"runs/{case.case.name}"
        result = run(case, out, force=args.force, progress=False if args.quiet else None)
        s = result.summary
        print(f"{case.case.name}: {s['steps']} steps, {s['simulated_time']:.4g} s simulated in "
              f"{s['wall_seconds']:.1f} s ({s['particle_steps_per_s']:.3g} particle-steps/s) -> {out}")
        return 0
    except CaseError as e:
        print(f"mpsflow: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"mpsflow: simulation stopped: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("mpsflow: interrupted", file=sys.stderr)
        return 130
