"""Command line: ``mpsflow cases``,
``mpsflow run CASE [--out DIR] [--set KEY=VALUE ...] [--force]`` / ``mpsflow run [CASE] --resume DIR``,
``mpsflow bench [--quick] [--repeat N]``, ``mpsflow study pressure [--quick]`` and
``mpsflow warmup [METHOD ...]``.

Exit codes: 0 done, 2 bad input (case, output folder, checkpoint), 3 the simulation went
wrong, 130 / 143 stopped by SIGINT / SIGTERM (after a checkpoint). Errors are one line.
"""
from __future__ import annotations

import argparse
import sys

from .errors import CaseError, SimulationError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other error of the command line."""

    def error(self, message):
        self.exit(2, f"mpsflow: error: {_one_line(message)} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mpsflow", description="Particle-method simulator (MPS, thin shells).")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("cases", help="list the built-in cases")
    r = sub.add_parser("run", help="run a case (built-in name or .toml file)")
    r.add_argument("case", nargs="?", default=None,
                   help="built-in case name or path to a .toml case file (optional with --resume)")
    r.add_argument("--out", help="output folder (default runs/<case name>)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case key by its dotted path, e.g. --set time.end=0.5 (repeatable)")
    r.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    r.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its checkpoint.h5 (the case is DIR/case.toml)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    b = sub.add_parser("bench", help="speed benchmark of the MPS step (sizes 5k..1.3M in 2D, 30k..300k in 3D)")
    b.add_argument("--quick", action="store_true", help="the smallest sizes, few steps (under two minutes)")
    b.add_argument("--json", default="runs/bench/bench.json", help="where to write the results")
    b.add_argument("--only", nargs="*", default=None, help="size labels to run, e.g. '2D 5k' '3D 30k'")
    b.add_argument("--repeat", type=int, default=1, help="passes over the sizes, medians reported (default 1)")
    st = sub.add_parser("study", help="rerun a study and write its tables and plots to docs/")
    st.add_argument("name", choices=["pressure"],
                    help="pressure: the pressure study of docs/pressure-study.md (standard MPS and each improvement)")
    st.add_argument("--quick", action="store_true", help="short runs (minutes), for a smoke check")
    st.add_argument("--out", default="runs/pressure-study", help="where the runs go")
    st.add_argument("--docs", default="docs", help="where the tables and plots go")
    w = sub.add_parser("warmup", help="compile the kernels into numba's cache now (make does it after the install)")
    w.add_argument("methods", nargs="*", default=["mps"], metavar="METHOD",
                   help="mps (the seed's 2D case, default), mps3d, wcsph, shell, or all")
    return p


def _one_line(msg) -> str:
    """An error message as exactly one line (case keys may hold newlines)."""
    text = str(msg).replace("\r", "\\r").replace("\n", "\\n")
    return text or "(no message)"


def main(argv=None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse printed its one-line usage error (or the help: code 0)
        return 2 if e.code else 0
    try:
        if args.command == "cases":
            from .case import list_cases

            for name, desc in list_cases():
                print(f"{name:24s} {desc}")
            return 0
        if args.command == "bench":
            from .bench import main as bench_main

            return bench_main((["--quick"] if args.quick else []) + ["--json", args.json]
                              + (["--only", *args.only] if args.only is not None else [])
                              + ["--repeat", str(args.repeat)])
        if args.command == "warmup":
            from .warmup import WARMUPS, warm

            methods = list(WARMUPS) if "all" in args.methods else args.methods
            print(f"warmup: {warm(methods):.1f} s in all; the kernels are in numba's cache")
            return 0
        if args.command == "study":
            from .studies.pressure import main as study_main

            return study_main((["--quick"] if args.quick else []) + ["--out", args.out, "--docs", args.docs])
        from .runner import RunInterrupted, load_input, resume, run

        progress = False if args.quiet else None
        try:
            if args.resume is not None:
                if args.force:
                    raise CaseError("--force and --resume exclude each other")
                if args.out is not None and args.out != args.resume:
                    raise CaseError(f"--out {args.out!r} and --resume {args.resume!r}: a run resumes in its own folder")
                out = args.resume
                result = resume(out, args.case, args.overrides, progress=progress)
            else:
                if args.case is None:
                    raise CaseError("mpsflow run: a CASE (built-in name or .toml file) is needed, or --resume DIR")
                case = load_input(args.case, args.overrides)
                out = args.out or f"runs/{case.case.name}"
                result = run(case, out, force=args.force, progress=progress)
        except RunInterrupted as e:
            print(f"mpsflow: {_one_line(e)}", file=sys.stderr)
            return e.exit_code
        s = result.summary
        print(f"{result.case.case.name}: {s['steps']} steps, {s['simulated_time']:.4g} s simulated in "
              f"{s['wall_seconds']:.1f} s ({s['particle_steps_per_s']:.3g} particle-steps/s) -> {out}")
        return 0
    except CaseError as e:
        print(f"mpsflow: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"mpsflow: simulation stopped: {_one_line(e)}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("mpsflow: interrupted", file=sys.stderr)
        return 130
