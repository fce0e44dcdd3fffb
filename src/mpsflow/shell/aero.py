"""Aerodynamic loads per face (flat-plate model) with relative velocity.

For a face of area A, unit normal n, relative air velocity w = v_face - v_wind:
    drag  f_D = -1/2 rho C_D A |n.w| w            (projected-area drag)
    lift  f_L = -1/2 rho C_L A |w| (n.w_hat)... = -1/2 rho C_L A (n.w) (|w| n - (n.w) w/|w|)
(lift ~ sin 2 alpha, perpendicular to w in the plane of n and w). Each face
force is shared equally by its three vertices. The drag is also linearised
as a per-vertex damping block sum_faces 1/2 rho C_D A |w| n n^T / 3 (symmetric, PSD)
that the implicit step adds to dL/dv.
"""
from __future__ import annotations

import numpy as np


def face_normals_areas(x: np.ndarray, tris: np.ndarray):
    """Unit normals (M,3) and areas (M,) of the current faces."""
    c = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    a2 = np.linalg.norm(c, axis=1)
    return c / np.maximum(a2, 1e-300)[:, None], 0.5 * a2


def face_drag(rho, cd, area, n, w):
    """f_D = -1/2 rho C_D A |n.w| w."""
    wn = np.einsum("ij,ij->i", n, w)
    return -0.5 * rho * cd * (area * np.abs(wn))[:, None] * w


def face_lift(rho, cl, area, n, w):
    """f_L = -1/2 rho C_L A (n.w) (|w| n - (n.w) w/|w|)."""
    wn = np.einsum("ij,ij->i", n, w)
    s = np.linalg.norm(w, axis=1)
    wh = w / np.maximum(s, 1e-300)[:, None]
    return -0.5 * rho * cl * (area * wn)[:, None] * (s[:, None] * n - wn[:, None] * wh)


def aero_forces(x, v, tris, rho, cd, cl, wind):
    """Vertex forces (N,3) and the linearised drag damping blocks (N,3,3)."""
    n, area = face_normals_areas(x, tris)
    vf = (v[tris[:, 0]] + v[tris[:, 1]] + v[tris[:, 2]]) / 3.0
    w = vf - np.asarray(wind, float)
    f = face_drag(rho, cd, area, n, w)
    if cl:
        f = f + face_lift(rho, cl, area, n, w)
    N = len(x)
    out = np.zeros((N, 3))
    for k in range(3):
        np.add.at(out, tris[:, k], f / 3.0)
    c = 0.5 * rho * cd * area * np.linalg.norm(w, axis=1) / 3.0
    blk = c[:, None, None] * n[:, :, None] * n[:, None, :]
    D = np.zeros((N, 3, 3))
    for k in range(3):
        np.add.at(D, tris[:, k], blk)  # row-sum lumping of the face drag Jacobian
    return out, D
