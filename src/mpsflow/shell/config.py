"""The ``[shell]`` table of a case (pydantic v2, SI units).

One ``[shell]`` table describes one body (its mesh may have several
disconnected components, e.g. ``mesh.kind = "wing"`` with ``pair = true``
gives the two wings of a butterfly, tagged side +1 / -1).

Example::

    [solver]
    method = "shell"

    [shell]
    integrator = "implicit"      # or "explicit" (symplectic Euler)
    linear = "cg"                # or "direct" (sparse LU)
    pin = "edge:top"             # none | edge:left|right|top|bottom[:k] | corners:top | corner:top-left | ...
    [shell.mesh]
    kind = "rectangle"           # rectangle | strip | petal | wing | file
    size = [1.0, 1.0]
    resolution = [30, 30]
    [shell.material]
    areal_density = 0.2          # kg/m^2 (or density * thickness)
    young = 5.0e5                # Pa
    poisson = 0.3
    thickness = 1.0e-3           # m
    bending = 1.0e-5             # N m, optional override of E t^3 / 12 (1 - nu^2)
    damping_membrane = 2.0e-3    # s   (Kelvin-Voigt, strain rate)
    [[shell.obstacle]]
    kind = "sphere"              # plane | sphere | box
    center = [0.0, 0.0, 0.0]
    radius = 0.2
    friction = 0.3
    [shell.aero]
    enabled = true
    wind = [5.0, 0.0, 0.0]
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class MeshConfig(_Strict):
    """Mesh generator. ``size``: rectangle (width u, height v); strip (length, width);
    petal (length, width); wing (span, chord). ``resolution``: cells along u and v."""

    kind: Literal["rectangle", "strip", "petal", "wing", "file"] = "rectangle"
    size: Vec2 = [1.0, 1.0]
    resolution: Annotated[list[int], Field(min_length=2, max_length=2)] = [20, 20]
    origin: Vec3 = [0.0, 0.0, 0.0]
    axis_u: Vec3 = [1.0, 0.0, 0.0]
    axis_v: Vec3 = [0.0, 1.0, 0.0]
    diagonal: Literal["alternate", "right"] = "alternate"
    curvature: Vec2 = [0.0, 0.0]  # rest curvature (1/m) along u and v: curved rest shape
    pair: bool = False  # wing: add the mirror image (y -> -y)
    sweep: float = 0.3  # wing: leading-edge sweep (fraction of span)
    root_chord_fraction: float = 0.5  # wing
    path: str | None = None  # file: OBJ / STL read through trimesh
    scale: float = 1.0  # file

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if min(v) < 1:
            raise ValueError("resolution entries must be >= 1")
        return v

    @model_validator(mode="after")
    def _file(self):
        if self.kind == "file" and not self.path:
            raise ValueError("mesh.kind = 'file' needs mesh.path")
        return self


class MaterialConfig(_Strict):
    areal_density: float | None = Field(None, gt=0)  # kg/m^2; default density * thickness
    density: float = Field(1000.0, gt=0)  # kg/m^3
    thickness: float = Field(1.0e-3, gt=0)  # m
    young: float = Field(1.0e6, gt=0)  # Pa
    poisson: float = Field(0.3, ge=0.0, lt=0.5)
    bending: float | None = Field(None, ge=0)  # N m, overrides D = E t^3 / (12 (1 - nu^2))
    damping_mass: float = Field(0.0, ge=0)  # 1/s  (L = alpha M v)
    damping_membrane: float = Field(0.0, ge=0)  # s   (Kelvin-Voigt on membrane strain rate)
    damping_bending: float = Field(0.0, ge=0)  # s   (Kelvin-Voigt on dihedral angle rate)


class BoxConfig(_Strict):
    min: Vec3
    max: Vec3


class MotionConfig(_Strict):
    """Prescribed motion of a vertex set (rest-shape selection).

    rotate: x = o + R(axis, a(t)) (X - o), a(t) = amplitude sin(2 pi f t + phase) (degrees),
            negated on side -1 when ``mirror`` (flapping pair of wings);
    translate: x = X + velocity * clamp(t - start, 0, stop - start) (a pulled corner)."""

    kind: Literal["rotate", "translate"]
    select: str = "none"
    box: list[BoxConfig] = []
    axis: Vec3 = [1.0, 0.0, 0.0]
    origin: Vec3 = [0.0, 0.0, 0.0]
    amplitude: float = 0.0  # degrees
    frequency: float = 1.0  # Hz
    phase: float = 0.0  # degrees
    mirror: bool = False
    ramp: float = 0.0  # s, smooth start of the amplitude (avoids an impulsive start)
    velocity: Vec3 = [0.0, 0.0, 0.0]  # m/s
    start: float = 0.0
    stop: float | None = None


class LoadConfig(_Strict):
    """A constant external force (total, N) shared equally by the selected vertices."""

    select: str = "none"
    box: list[BoxConfig] = []
    force: Vec3 = [0.0, 0.0, 0.0]


class ObstacleConfig(_Strict):
    kind: Literal["plane", "sphere", "box"]
    center: Vec3 = [0.0, 0.0, 0.0]  # plane: a point on it
    normal: Vec3 = [0.0, 0.0, 1.0]  # plane
    radius: float = Field(0.1, gt=0)  # sphere
    half_size: Vec3 = [0.1, 0.1, 0.1]  # box (axis aligned)
    friction: float = Field(0.0, ge=0)


class AeroConfig(_Strict):
    enabled: bool = False
    air_density: float = Field(1.2, ge=0)  # kg/m^3
    drag: float = Field(1.0, ge=0)  # C_D (normal flat-plate drag)
    lift: float = Field(0.0, ge=0)  # C_L (flat plate ~ sin 2 alpha)
    wind: Vec3 = [0.0, 0.0, 0.0]  # m/s
    gust_amplitude: float = 0.0  # fraction of the wind speed
    gust_frequency: float = 0.0  # Hz
    implicit_drag: bool = True  # linearised drag in the resolvent matrix


class ShellSection(_Strict):
    mesh: MeshConfig = MeshConfig()
    material: MaterialConfig = MaterialConfig()
    pin: str = "none"
    pin_box: list[BoxConfig] = []
    motion: list[MotionConfig] = []
    obstacle: list[ObstacleConfig] = []
    load: list[LoadConfig] = []
    aero: AeroConfig = AeroConfig()
    contact_thickness: float = Field(1.0e-3, ge=0)  # m
    integrator: Literal["implicit", "explicit"] = "implicit"
    linear: Literal["cg", "direct"] = "cg"
    hessian: Literal["projected", "exact"] = "projected"  # exact: full Fréchet derivative
    cg_tol: float = Field(1.0e-6, gt=0)
    cg_max_iter: int = Field(2000, ge=1)
    cg_preconditioner: Literal["multigrid", "jacobi"] = "multigrid"  # aggregation V-cycle | 3x3 block Jacobi
    dt_implicit: float = Field(5.0e-3, gt=0)  # time.dt = "auto" with the implicit integrator
    explicit_safety: float = Field(0.5, gt=0, le=1.0)  # fraction of 2/omega_max for "auto"
