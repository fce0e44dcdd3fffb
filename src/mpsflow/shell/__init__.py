"""Thin elastic bodies (cloth, wings, petals) by the implicit resolvent method of the seed
design document (sections 3-6, eqs 1-9): nonlinear stiffness K(u) (St Venant-Kirchhoff
membrane + discrete-shell bending), strain-rate damping L(v), analytic Fréchet
derivatives, one sparse symmetric solve per step."""
from .config import ShellSection
from .simulation import ShellSimulation

__all__ = ["ShellSection", "ShellSimulation"]
