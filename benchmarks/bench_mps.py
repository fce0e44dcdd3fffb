"""Speed benchmark of the MPS step (issue 6); the same as ``mpsflow bench``.

    .venv/bin/python benchmarks/bench_mps.py --quick        # under two minutes
    .venv/bin/python benchmarks/bench_mps.py                # all sizes, 2D 5k..1.3M, 3D 30k..300k
    .venv/bin/python benchmarks/bench_mps.py --only "2D 5k" "2D 20k"

The harness lives in ``mpsflow.bench`` so that the installed command can run it.
"""
import sys

from mpsflow.bench import main

if __name__ == "__main__":
    sys.exit(main())
