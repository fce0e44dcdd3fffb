"""Explicit weakly-compressible SPH (``[solver] method = "wcsph"``), beside MPS on the same cases."""
