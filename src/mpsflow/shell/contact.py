"""Contact with rigid obstacles: ground plane, spheres, axis-aligned boxes.

Signed distances and outward normals are vectorised over vertices (loops only
over the few obstacles). A step uses them twice:

1. vertices within ``thickness`` of an obstacle and not separating become
   NORMAL constraints of the velocity solve (Baraff-Witkin filtering): the
   normal velocity after the step is max(0, (thickness - phi)/tau) (no
   penetration, push-out of earlier penetration);
2. after the update, any vertex still inside (phi < thickness) is projected to
   the surface and its inward normal velocity removed (hard no-penetration),
   and Coulomb friction reduces the tangential velocity by mu |J_n| / m where
   J_n is the normal contact impulse.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Obstacle:
    kind: str  # "plane" | "sphere" | "box"
    center: np.ndarray  # plane: a point on it; sphere/box: centre
    normal: np.ndarray | None = None  # plane
    radius: float = 0.0  # sphere
    half_size: np.ndarray | None = None  # box
    friction: float = 0.0


def plane_distance(x: np.ndarray, point: np.ndarray, normal: np.ndarray):
    """phi = (x - p).n, outward normal n."""
    n = normal / np.linalg.norm(normal)
    return (x - point) @ n, np.broadcast_to(n, x.shape)


def sphere_distance(x: np.ndarray, center: np.ndarray, radius: float):
    """phi = |x - c| - R, normal (x - c)/|x - c|."""
    d = x - center
    r = np.linalg.norm(d, axis=1)
    n = d / np.maximum(r, 1e-300)[:, None]
    n[r < 1e-300] = (0.0, 0.0, 1.0)
    return r - radius, n


def box_distance(x: np.ndarray, center: np.ndarray, half: np.ndarray):
    """Signed distance to an axis-aligned box and the outward normal (nearest face inside)."""
    p = x - center
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    phi = outside + inside
    qo = np.maximum(q, 0.0) * np.sign(p)
    n = qo.copy()
    inner = outside <= 0.0
    ax = np.argmax(q, axis=1)
    n[inner] = 0.0
    n[inner, ax[inner]] = np.sign(p[inner, ax[inner]])
    nn = np.linalg.norm(n, axis=1)
    n = n / np.maximum(nn, 1e-300)[:, None]
    return phi, n


def obstacle_distance(ob: Obstacle, x: np.ndarray):
    if ob.kind == "plane":
        return plane_distance(x, ob.center, ob.normal)
    if ob.kind == "sphere":
        return sphere_distance(x, ob.center, ob.radius)
    if ob.kind == "box":
        return box_distance(x, ob.center, ob.half_size)
    raise ValueError(f"unknown obstacle kind {ob.kind!r}")


def closest_contact(obstacles, x: np.ndarray):
    """Smallest signed distance over all obstacles, its normal and obstacle index."""
    n = len(x)
    phi = np.full(n, np.inf)
    nrm = np.zeros((n, 3))
    idx = np.full(n, -1)
    for k, ob in enumerate(obstacles):
        p, nv = obstacle_distance(ob, x)
        m = p < phi
        phi[m] = p[m]
        nrm[m] = nv[m]
        idx[m] = k
    return phi, nrm, idx


def contact_constraints(obstacles, x, v, tau, thickness, free_mask, released=None):
    """Vertices to constrain in the normal direction this step: (mask, normal, target, obstacle).

    Active when the predicted gap phi + tau v.n is below 1.5 x thickness (a
    continuous test: no flip-flop for resting vertices), except ``released``
    vertices whose contact impulse was adhesive in the previous step (lift-off).
    Target normal velocity max(0, (thickness - phi)/tau)."""
    phi, nrm, idx = closest_contact(obstacles, x)
    vn = np.einsum("ij,ij->i", v, nrm)
    active = free_mask & (phi + tau * vn < 1.5 * thickness)
    if released is not None:
        active &= ~released
    target = np.maximum(0.0, (thickness - phi) / tau)
    return active, nrm, target, idx


def project_out(obstacles, x, v, thickness, free_mask):
    """Hard non-penetration after the update: move inside vertices to phi = thickness
    and remove inward normal velocity. Returns number of projected vertices."""
    phi, nrm, _ = closest_contact(obstacles, x)
    m = free_mask & (phi < thickness)
    if m.any():
        x[m] += (thickness - phi[m])[:, None] * nrm[m]
        vn = np.einsum("ij,ij->i", v[m], nrm[m])
        v[m] -= np.minimum(vn, 0.0)[:, None] * nrm[m]
    # several obstacles: a second pass fixes vertices pushed into another one
    if len(obstacles) > 1 and m.any():
        phi, nrm, _ = closest_contact(obstacles, x)
        m2 = free_mask & (phi < thickness)
        x[m2] += (thickness - phi[m2])[:, None] * nrm[m2]
    return int(m.sum())


def coulomb_friction(v, normal, impulse_n, mass, mu):
    """Reduce the tangential velocity by mu |J_n| / m (Coulomb, no reversal)."""
    vn = np.einsum("ij,ij->i", v, normal)
    vt = v - vn[:, None] * normal
    s = np.linalg.norm(vt, axis=1)
    dec = mu * np.abs(impulse_n) / mass
    fac = np.where(s > 0, np.maximum(0.0, 1.0 - dec / np.maximum(s, 1e-300)), 0.0)
    return vn[:, None] * normal + fac[:, None] * vt
