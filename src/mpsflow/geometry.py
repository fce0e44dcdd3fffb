"""Particles from a case: fluid blocks, tank walls, obstacles (shared by every particle method).

Particle kinds: 0 fluid, 1 wall (carries pressure), 2 dummy (fills the number
density only). Walls are ``wall_layers`` layers of particles outside the inner
faces of the tank, then ``dummy_layers`` layers of dummy particles; obstacles are
solid boxes whose outer ``wall_layers`` are wall particles and the next
``dummy_layers`` dummy. All particles sit on one lattice of spacing l0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLUID, WALL, DUMMY = 0, 1, 2


@dataclass
class ParticleSet:
    pos: np.ndarray  # (N, dim) float64
    kind: np.ndarray  # (N,) int8
    spacing: float

    @property
    def dim(self) -> int:
        return self.pos.shape[1]

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.kind == kind))


def _lattice(lo: np.ndarray, n: np.ndarray, l0: float) -> np.ndarray:
    """Cell-centred lattice points lo + (i + 1/2) l0, i < n per axis."""
    axes = [lo[a] + (np.arange(n[a]) + 0.5) * l0 for a in range(len(lo))]
    grids = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([g.ravel() for g in grids])


def _lattice_shell(lo: np.ndarray, n: np.ndarray, first: np.ndarray, n_in: np.ndarray, l0: float) -> np.ndarray:
    """The points of ``_lattice(lo, n, l0)`` whose index lies outside [first, first + n_in) on
    some axis, in the same order, without the whole lattice: built slab by slab (by the first
    axis where the index is outside). A 1.3 M-particle tank's lattice is 7.9 M points, and its
    temporaries peaked at 600 MB where its walls are 32 k."""
    dim = len(n)
    slabs = []
    for a in range(dim):
        ranges = [np.arange(first[b], first[b] + n_in[b]) for b in range(a)]
        ranges.append(np.concatenate([np.arange(0, first[a]), np.arange(first[a] + n_in[a], n[a])]))
        ranges += [np.arange(n[b]) for b in range(a + 1, dim)]
        grids = np.meshgrid(*ranges, indexing="ij")
        slabs.append(np.column_stack([g.ravel() for g in grids]))
    index = np.concatenate(slabs).astype(np.int64)
    index = index[np.argsort(np.ravel_multi_index(index.T, tuple(int(k) for k in n)), kind="stable")]
    return np.column_stack([lo[a] + (index[:, a] + 0.5) * l0 for a in range(dim)])


def _count(lo, hi, l0) -> np.ndarray:
    return np.maximum(np.rint((np.asarray(hi) - np.asarray(lo)) / l0).astype(np.int64), 0)


def fluid_block(lo, hi, l0) -> np.ndarray:
    lo = np.asarray(lo, float)
    return _lattice(lo, _count(lo, hi, l0), l0)


def tank_walls(lo, hi, l0, wall_layers: int, dummy_layers: int, open_top: bool, periodic=None):
    """Wall and dummy particles around the box [lo, hi] (inner faces). Vertical axis = last.
    ``periodic`` axes get no walls (the box wraps around)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    per = np.zeros(len(lo), bool) if periodic is None else np.asarray(periodic, bool)
    layers = wall_layers + dummy_layers
    n_in = _count(lo, hi, l0)
    outer_lo = np.where(per, lo, lo - layers * l0)
    n = np.where(per, n_in, n_in + 2 * layers)
    if open_top and not per[-1]:
        n[-1] = n_in[-1] + layers
    pts = _lattice_shell(outer_lo, n, np.where(per, 0, layers), n_in, l0)
    # layer index: how many lattice steps outside the inner box (Chebyshev distance)
    below = np.where(per, 0.0, (lo - pts) / l0)
    above = np.where(per, 0.0, (pts - hi) / l0)
    depth = np.maximum(np.maximum(below, above), 0.0).max(axis=1)  # 0 inside, 0.5, 1.5, ...
    outside = depth > 0
    pts, depth = pts[outside], depth[outside]
    kind = np.where(depth < wall_layers, WALL, DUMMY).astype(np.int8)
    return pts, kind


def obstacle_box(lo, hi, l0, wall_layers: int, dummy_layers: int):
    """A solid box inside the fluid domain: outer layers wall, then dummy; deeper points dropped."""
    lo = np.asarray(lo, float)
    pts = _lattice(lo, _count(lo, hi, l0), l0)
    hi = np.asarray(hi, float)
    depth = np.minimum(pts - lo, hi - pts).min(axis=1) / l0  # 0.5, 1.5, ... from the nearest face
    keep = depth < wall_layers + dummy_layers
    pts, depth = pts[keep], depth[keep]
    kind = np.where(depth < wall_layers, WALL, DUMMY).astype(np.int8)
    return pts, kind


def build_particles(case) -> ParticleSet:
    """All particles of a fluid case, fluid first (ids follow this order)."""
    l0 = case.particles.spacing
    t = case.tank
    fluid = [fluid_block(b.min, b.max, l0) for b in case.fluid.block]
    fl = np.concatenate(fluid) if fluid else np.zeros((0, case.dim))
    parts = [(fl, np.full(len(fl), FLUID, np.int8))]
    parts.append(tank_walls(t.min, t.max, l0, t.wall_layers, t.dummy_layers, t.open_top, t.periodic))
    for ob in case.obstacle:
        parts.append(obstacle_box(ob.min, ob.max, l0, t.wall_layers, t.dummy_layers))
    pos = np.ascontiguousarray(np.concatenate([p for p, _ in parts]))
    kind = np.concatenate([k for _, k in parts])
    # fluid blocks may touch each other: drop duplicate fluid points (same lattice site)
    key = np.rint(pos / (0.5 * l0)).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    first.sort()
    return ParticleSet(pos=pos[first].copy(), kind=kind[first].copy(), spacing=l0)


def domain_bounds(case) -> tuple[np.ndarray, np.ndarray]:
    """The box every particle must stay in: the tank with its wall layers (open top: plus
    ``tank.headroom`` tank heights above it)."""
    l0 = case.particles.spacing
    t = case.tank
    layers = t.wall_layers + t.dummy_layers
    per = periodic_axes(case)
    lo = np.where(per, t.min, np.asarray(t.min, float) - layers * l0)
    hi = np.where(per, t.max, np.asarray(t.max, float) + layers * l0)
    if t.open_top and not per[-1]:
        hi[-1] = t.max[-1] + t.headroom * (t.max[-1] - t.min[-1])
    return lo, hi


def periodic_axes(case) -> np.ndarray:
    """One flag per axis: periodic (tank.periodic) or walled."""
    p = case.tank.periodic
    return np.zeros(case.dim, bool) if p is None else np.asarray(p, bool)


def period_lengths(case) -> np.ndarray:
    """Periodic length per axis (0 = not periodic)."""
    t = case.tank
    return np.where(periodic_axes(case), np.asarray(t.max, float) - np.asarray(t.min, float), 0.0)


def initial_velocity(case, pos: np.ndarray) -> np.ndarray:
    """The fluid's initial velocity field (fluid.initial_velocity) at ``pos``."""
    v = np.zeros_like(pos)
    if case.fluid.initial_velocity == "taylor_green":
        U = case.fluid.initial_speed
        L = case.tank.max[0] - case.tank.min[0]
        k = 2 * np.pi / L
        x, y = pos[:, 0] - case.tank.min[0], pos[:, 1] - case.tank.min[1]
        v[:, 0] = -U * np.cos(k * x) * np.sin(k * y)
        v[:, 1] = U * np.sin(k * x) * np.cos(k * y)
    return v
