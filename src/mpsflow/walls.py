"""Geometric no-penetration guard for the box walls of the tank and the box obstacles.

Wall particles repel fluid through the pressure they carry; where they lie on the
free surface (P = 0) only the collision model keeps fluid out, and in 3D a fluid
particle can slip through the gaps of the wall lattice (0.71 l0 wide, above the
0.5 l0 collision distance). This guard puts a fluid particle that has crossed a
wall's inner face back on the face and reflects its normal velocity with the
collision restitution. Shared by every particle method; counted in the summary.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def reflect_at_box_walls(pos, vel, moving, lo, hi, closed_hi, obs_lo, obs_hi, restitution):
    """Keep ``moving`` particles inside [lo, hi] (axis a's top only if closed_hi[a]) and out of
    the boxes obs_lo[k]..obs_hi[k]. Returns the number of corrections."""
    n, dim = pos.shape
    count = 0
    for i in range(n):
        if not moving[i]:
            continue
        for a in range(dim):
            if pos[i, a] < lo[a]:
                pos[i, a] = lo[a]
                if vel[i, a] < 0.0:
                    vel[i, a] = -restitution * vel[i, a]
                count += 1
            elif closed_hi[a] and pos[i, a] > hi[a]:
                pos[i, a] = hi[a]
                if vel[i, a] > 0.0:
                    vel[i, a] = -restitution * vel[i, a]
                count += 1
        for k in range(obs_lo.shape[0]):
            inside = True
            for a in range(dim):
                if not (obs_lo[k, a] < pos[i, a] < obs_hi[k, a]):
                    inside = False
                    break
            if not inside:
                continue
            # push out through the nearest face
            best = 1e300
            ba = 0
            side = 0
            for a in range(dim):
                d0 = pos[i, a] - obs_lo[k, a]
                d1 = obs_hi[k, a] - pos[i, a]
                if d0 < best:
                    best, ba, side = d0, a, -1
                if d1 < best:
                    best, ba, side = d1, a, 1
            if side < 0:
                pos[i, ba] = obs_lo[k, ba]
                if vel[i, ba] > 0.0:
                    vel[i, ba] = -restitution * vel[i, ba]
            else:
                pos[i, ba] = obs_hi[k, ba]
                if vel[i, ba] < 0.0:
                    vel[i, ba] = -restitution * vel[i, ba]
            count += 1
    return count


class BoxWalls:
    """The tank's inner faces and the obstacle boxes of a case, ready for the guard."""

    def __init__(self, case, period):
        t = case.tank
        d = case.dim
        self.lo = np.array(t.min, float)
        self.hi = np.array(t.max, float)
        self.closed_hi = np.ones(d, np.bool_)
        if t.open_top:
            self.closed_hi[-1] = False
        periodic = np.asarray(period) > 0
        self.lo[periodic] = -np.inf
        self.hi[periodic] = np.inf
        self.obs_lo = np.array([o.min for o in case.obstacle], float).reshape(-1, d)
        self.obs_hi = np.array([o.max for o in case.obstacle], float).reshape(-1, d)
        self.restitution = case.solver.restitution
        self.count = 0

    def apply(self, pos, vel, moving) -> int:
        c = reflect_at_box_walls(pos, vel, moving, self.lo, self.hi, self.closed_hi, self.obs_lo, self.obs_hi,
                                 self.restitution)
        self.count += int(c)
        return int(c)
