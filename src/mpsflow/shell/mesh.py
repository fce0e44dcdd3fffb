"""Triangle surface meshes for thin elastic bodies.

A :class:`ShellMesh` holds the rest positions ``X`` (N,3), the triangles
(M,3) (consistently oriented), a 2-D parameter ``uv`` (N,2) per vertex used
for edge selections (``edge:left`` = smallest u, ``edge:top`` = largest v)
and a ``side`` tag (+1/-1) used by mirrored pairs (butterfly wings).

All generators are vectorised numpy (no Python loop over vertices/faces).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ShellMesh:
    X: np.ndarray  # (N,3) rest positions
    triangles: np.ndarray  # (M,3) int64
    uv: np.ndarray  # (N,2) parameter coordinates (for selections)
    side: np.ndarray = field(default=None)  # (N,) +1 / -1 (mirrored pairs)

    def __post_init__(self):
        self.X = np.ascontiguousarray(self.X, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int64)
        self.uv = np.ascontiguousarray(self.uv, dtype=np.float64)
        if self.side is None:
            self.side = np.ones(len(self.X))

    @property
    def n_vertices(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.triangles.shape[0])


def grid_triangles(nu: int, nv: int, diagonal: str = "alternate") -> np.ndarray:
    """Triangles of an (nu+1) x (nv+1) vertex grid, vertex id = i*(nv+1)+j.

    ``diagonal="alternate"`` flips the diagonal in a checkerboard (union-jack
    like, less anisotropic); ``"right"`` uses the same diagonal everywhere.
    Orientation is counter-clockwise in (u,v) (normal = u x v).
    """
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i = i.ravel()
    j = j.ravel()
    n = nv + 1
    a = i * n + j  # (i, j)
    b = (i + 1) * n + j  # (i+1, j)
    c = (i + 1) * n + j + 1  # (i+1, j+1)
    d = i * n + j + 1  # (i, j+1)
    flip = ((i + j) % 2 == 1) if diagonal == "alternate" else np.zeros_like(i, bool)
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return np.concatenate([t1, t2]).astype(np.int64)


def _frame(axis_u, axis_v):
    U = np.asarray(axis_u, float)
    U = U / np.linalg.norm(U)
    V = np.asarray(axis_v, float)
    V = V - U * (U @ V)
    V = V / np.linalg.norm(V)
    return U, V, np.cross(U, V)


def rectangle(size=(1.0, 1.0), resolution=(10, 10), origin=(0.0, 0.0, 0.0),
              axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 1.0, 0.0), diagonal="alternate",
              curvature=(0.0, 0.0)) -> ShellMesh:
    """Rectangular sheet [0,W]x[0,H] spanned by ``axis_u``/``axis_v`` from ``origin``.

    ``curvature`` (ku, kv) bends the rest shape along the normal
    w = ku u^2/2 + kv (v - H/2)^2/2 (a curved rest shape for the bending term).
    """
    W, H = float(size[0]), float(size[1])
    nu, nv = int(resolution[0]), int(resolution[1])
    s, t = np.meshgrid(np.linspace(0, W, nu + 1), np.linspace(0, H, nv + 1), indexing="ij")
    s = s.ravel()
    t = t.ravel()
    U, V, Nn = _frame(axis_u, axis_v)
    w = 0.5 * curvature[0] * s**2 + 0.5 * curvature[1] * (t - 0.5 * H) ** 2
    X = np.asarray(origin, float) + s[:, None] * U + t[:, None] * V + w[:, None] * Nn
    return ShellMesh(X, grid_triangles(nu, nv, diagonal), np.stack([s, t], 1))


def strip(length=1.0, width=0.05, segments=40, origin=(0.0, 0.0, 0.0),
          axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 0.0, 1.0)) -> ShellMesh:
    """A one-cell-wide triangle strip (for beam / chain checks): length x width."""
    return rectangle((length, width), (segments, 1), origin, axis_u, axis_v, diagonal="right")


def petal(length=0.05, width=0.03, resolution=(16, 8), origin=(0.0, 0.0, 0.0),
          axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 1.0, 0.0), curvature=(8.0, 30.0),
          diagonal="alternate") -> ShellMesh:
    """Petal outline: half-width w(s) = W/2 (0.2 + 0.8 sqrt(4 s (1-s)) (1 - 0.4 s) + 0.2 s),
    s in [0,1] along the length from the root (u=0) to a blunt tip, with a
    curved rest shape: normal offset ku u^2/2 (curling up) + kv v^2/2 (cupped)."""
    nu, nv = int(resolution[0]), int(resolution[1])
    sg, tg = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(-1, 1, nv + 1), indexing="ij")
    sg = sg.ravel()
    tg = tg.ravel()
    hw = 0.5 * width * (0.2 + 0.8 * np.sqrt(4 * sg * (1 - sg)) * (1 - 0.4 * sg) + 0.2 * sg)
    u = sg * length
    v = tg * hw
    U, V, Nn = _frame(axis_u, axis_v)
    w = 0.5 * curvature[0] * u**2 + 0.5 * curvature[1] * v**2
    X = np.asarray(origin, float) + u[:, None] * U + v[:, None] * V + w[:, None] * Nn
    return ShellMesh(X, grid_triangles(nu, nv, diagonal), np.stack([u, v], 1))


def wing(span=0.05, chord=0.035, resolution=(14, 10), origin=(0.0, 0.0, 0.0),
         root_chord_fraction=0.5, sweep=0.3, pair=False, diagonal="alternate") -> ShellMesh:
    """Butterfly-like wing in the x-y plane (z up): span along +y from ``origin``,
    chord along -x; chord(s) = C (f_root (1-s) + 0.35 s + 0.9 sin(pi s)^0.8 ... ) clipped,
    leading edge swept forward by ``sweep*span*s``. ``pair=True`` adds the
    mirror image (y -> -y) as a second component with side = -1."""
    nu, nv = int(resolution[0]), int(resolution[1])
    sg, tg = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    sg = sg.ravel()
    tg = tg.ravel()
    c = chord * np.clip(root_chord_fraction * (1 - sg) + 0.35 * sg + 0.75 * np.sin(np.pi * sg) ** 0.8, 0.15, None)
    x_le = 0.5 * root_chord_fraction * chord + sweep * span * sg
    x = x_le - tg * c
    y = sg * span
    X = np.stack([x, y, np.zeros_like(x)], 1) + np.asarray(origin, float)
    tri = grid_triangles(nu, nv, diagonal)
    # orientation: (u=span along +y, v=chord along -x): normal = y x (-x) = +z
    uv = np.stack([y, tg * c], 1)
    if not pair:
        return ShellMesh(X, tri, uv)
    o = np.asarray(origin, float)
    Xm = X.copy()
    Xm[:, 1] = 2 * o[1] - X[:, 1]
    n = len(X)
    trim = tri[:, [0, 2, 1]] + n  # mirrored: flip orientation so the normal stays +z
    return ShellMesh(np.concatenate([X, Xm]), np.concatenate([tri, trim]),
                     np.concatenate([uv, uv]), np.concatenate([np.ones(n), -np.ones(n)]))


def from_file(path, scale=1.0, origin=(0.0, 0.0, 0.0)) -> ShellMesh:
    """Read an OBJ/STL triangle surface through trimesh (vertices merged)."""
    import trimesh

    m = trimesh.load(path, force="mesh", process=True)
    X = np.asarray(m.vertices, float) * scale + np.asarray(origin, float)
    tri = np.asarray(m.faces, np.int64)
    ext = X.max(0) - X.min(0)
    ax = np.argsort(-ext)[:2]
    uv = X[:, ax] - X[:, ax].min(0)
    return ShellMesh(X, tri, uv)


def hinges(triangles: np.ndarray) -> np.ndarray:
    """Interior edges as hinges (H,4) = [x0, x1, x2, x3]: edge x0->x1 as oriented in
    the first triangle (x0,x1,x2); x3 = opposite vertex of the second triangle
    (x1,x0,x3). Edges with more than two faces are ignored (pairs taken in order)."""
    t = np.asarray(triangles, np.int64)
    e0 = np.concatenate([t[:, 0], t[:, 1], t[:, 2]])
    e1 = np.concatenate([t[:, 1], t[:, 2], t[:, 0]])
    op = np.concatenate([t[:, 2], t[:, 0], t[:, 1]])
    lo = np.minimum(e0, e1)
    hi = np.maximum(e0, e1)
    n = int(t.max()) + 1 if t.size else 0
    key = lo * n + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.nonzero(ks[1:] == ks[:-1])[0]
    # keep only exact pairs (not part of a triple)
    if len(same):
        ok = np.ones(len(same), bool)
        ok[1:] &= same[1:] != same[:-1] + 1
        same = same[ok]
    i1 = order[same]
    i2 = order[same + 1]
    return np.stack([e0[i1], e1[i1], op[i1], op[i2]], 1).astype(np.int64)


def boundary_vertices(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """Boolean mask of vertices on the boundary (edges used by one face)."""
    t = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    u, cnt = np.unique(e[:, 0] * n_vertices + e[:, 1], return_counts=True)
    b = u[cnt == 1]
    mask = np.zeros(n_vertices, bool)
    mask[b // n_vertices] = True
    mask[b % n_vertices] = True
    return mask


def _layers(values: np.ndarray, k: int, largest: bool) -> np.ndarray:
    scale = max(float(np.ptp(values)), 1e-300)
    q = np.round(values / scale * 1e9)
    u = np.unique(q)
    pick = u[-k:] if largest else u[:k]
    return np.isin(q, pick)


def select(mesh: ShellMesh, spec: str) -> np.ndarray:
    """Vertex mask from a selection string (parameter coordinates uv of the rest mesh).

    ``none`` | ``all`` | ``boundary`` | ``edge:left|right|bottom|top[:k]`` (k outermost
    vertex lines) | ``corners:left|right|bottom|top`` (the two ends of that edge) |
    ``corner:top-left`` (etc.) | ``vertex:i,j,...``; several joined with ``+``."""
    n = mesh.n_vertices
    mask = np.zeros(n, bool)
    spec = (spec or "none").strip()
    for part in spec.split("+"):
        part = part.strip()
        if part in ("", "none"):
            continue
        if part == "all":
            mask[:] = True
            continue
        if part == "boundary":
            mask |= boundary_vertices(mesh.triangles, n)
            continue
        kind, _, arg = part.partition(":")
        sides = {"left": (0, False), "right": (0, True), "bottom": (1, False), "top": (1, True)}
        if kind == "edge":
            name, _, k = arg.partition(":")
            if name not in sides:
                raise ValueError(f"unknown edge {name!r} in selection {spec!r}")
            ax, big = sides[name]
            mask |= _layers(mesh.uv[:, ax], int(k) if k else 1, big)
        elif kind == "corners":
            if arg not in sides:
                raise ValueError(f"unknown edge {arg!r} in selection {spec!r}")
            ax, big = sides[arg]
            on = _layers(mesh.uv[:, ax], 1, big)
            other = mesh.uv[:, 1 - ax]
            idx = np.nonzero(on)[0]
            mask[idx[np.argmin(other[idx])]] = True
            mask[idx[np.argmax(other[idx])]] = True
        elif kind == "corner":
            a, _, b = arg.partition("-")
            if a not in sides or b not in sides:
                raise ValueError(f"unknown corner {arg!r} in selection {spec!r}")
            m = _layers(mesh.uv[:, sides[a][0]], 1, sides[a][1]) & _layers(mesh.uv[:, sides[b][0]], 1, sides[b][1])
            if not m.any():  # non-rectangular outline: nearest to the bounding-box corner
                target = np.array([0.0, 0.0])
                for s in (a, b):
                    ax, big = sides[s]
                    target[ax] = mesh.uv[:, ax].max() if big else mesh.uv[:, ax].min()
                m = np.zeros(n, bool)
                m[np.argmin(np.linalg.norm(mesh.uv - target, axis=1))] = True
            mask |= m
        elif kind == "vertex":
            mask[np.array([int(s) for s in arg.split(",") if s.strip()], int)] = True
        else:
            raise ValueError(f"unknown selection {part!r}")
    return mask


def select_boxes(X: np.ndarray, boxes) -> np.ndarray:
    """Vertices whose rest position lies in any of the boxes (objects with .min/.max)."""
    mask = np.zeros(len(X), bool)
    for b in boxes:
        lo = np.asarray(b.min, float)
        hi = np.asarray(b.max, float)
        mask |= np.all((X >= lo) & (X <= hi), axis=1)
    return mask
