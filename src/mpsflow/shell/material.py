"""Material of a thin body and construction of its discrete operator."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .assemble import ShellOperator
from .forces import (bending_stiffness, hinge_stiffness, plane_stress_lame, rest_dihedral_angles,
                     triangle_rest_gradients)
from .mesh import ShellMesh, hinges as mesh_hinges


@dataclass
class Material:
    """SI units. areal_density [kg/m^2] (= density x thickness when not given),
    young [Pa], poisson [-], thickness [m]; bending [N m] overrides D = E t^3/12(1-nu^2)
    (cloth: much softer in bending than a solid plate of the same membrane
    stiffness); damping_mass alpha [1/s] (L = alpha M v), damping_membrane
    beta_m [s] and damping_bending beta_b [s] (Kelvin-Voigt strain-rate damping)."""

    young: float = 1.0e6
    poisson: float = 0.3
    thickness: float = 1.0e-3
    areal_density: float = 0.1
    bending: float | None = None
    damping_mass: float = 0.0
    damping_membrane: float = 0.0
    damping_bending: float = 0.0

    @property
    def D(self) -> float:
        return bending_stiffness(self.young, self.thickness, self.poisson) if self.bending is None else self.bending

    @property
    def membrane_stiffness(self) -> float:
        """E t (N/m)."""
        return self.young * self.thickness


def lumped_mass(X: np.ndarray, tris: np.ndarray, areal_density) -> np.ndarray:
    """Lumped vertex mass: areal density x one third of each adjacent rest triangle area."""
    area = 0.5 * np.linalg.norm(np.cross(X[tris[:, 1]] - X[tris[:, 0]], X[tris[:, 2]] - X[tris[:, 0]]), axis=1)
    rho = np.broadcast_to(np.asarray(areal_density, float), area.shape)
    return np.bincount(tris.ravel(), weights=np.repeat(rho * area / 3.0, 3), minlength=len(X))


def make_operator(mesh: ShellMesh, mat: Material, project: bool = True) -> ShellOperator:
    """Discrete stiffness/damping operator (membrane + hinges + mass) of a mesh."""
    X, tris = mesh.X, mesh.triangles
    g, area = triangle_rest_gradients(X, tris)
    mu, lam = plane_stress_lame(mat.young, mat.poisson)
    t = mat.thickness
    H = mesh_hinges(tris)
    if len(H):
        # face areas adjacent to each hinge: (x0,x1,x2) and (x1,x0,x3)
        def tri_area(a, b, c):
            return 0.5 * np.linalg.norm(np.cross(X[b] - X[a], X[c] - X[a]), axis=1)

        A1 = tri_area(H[:, 0], H[:, 1], H[:, 2])
        A2 = tri_area(H[:, 1], H[:, 0], H[:, 3])
        le = np.linalg.norm(X[H[:, 1]] - X[H[:, 0]], axis=1)
        kh = hinge_stiffness(mat.D, le, A1, A2)
        theta0 = rest_dihedral_angles(X, H)
    else:
        kh = np.zeros(0)
        theta0 = np.zeros(0)
    mass = lumped_mass(X, tris, mat.areal_density)
    return ShellOperator(X, tris, H, g, area, mu * t, lam * t, mat.damping_membrane, kh, theta0,
                         mat.damping_bending, mass, mat.damping_mass, project=project)
