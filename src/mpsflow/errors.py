"""Errors a user can act on. The CLI prints them as one line and exits non-zero."""


class CaseError(ValueError):
    """Bad input: a case key with a bad value, an unknown name, an unusable folder (exit 2)."""


class SimulationError(RuntimeError):
    """The run went wrong (NaN, a particle left the domain, a solve failed) (exit 3)."""
