"""ParaView-ready output: binary VTU frames (via meshio) and a PVD time series.

Particles are written as VTK vertex cells; shells as triangles. Every file is
written atomically (temporary name, then rename).
"""
from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import meshio
import numpy as np

from .atomic import atomic_path, write_text_atomic


def _as3(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.shape[1] == 3:
        return points
    out = np.zeros((points.shape[0], 3))
    out[:, : points.shape[1]] = points
    return out


def _pad_vectors(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2 and a.shape[1] == 2:  # ParaView wants 3-component vectors
        return np.column_stack([a, np.zeros(a.shape[0], dtype=a.dtype)])
    return a


def write_vtu(
    path: str | os.PathLike,
    points: np.ndarray,
    point_data: dict[str, np.ndarray] | None = None,
    triangles: np.ndarray | None = None,
    cell_data: dict[str, np.ndarray] | None = None,
) -> None:
    """Write one binary (zlib-compressed) VTU file.

    ``points`` is (N, 2) or (N, 3); 2-component vector fields are padded to 3.
    Without ``triangles`` every point becomes a vertex cell (a particle).
    """
    pts = _as3(points)
    n = pts.shape[0]
    if triangles is None:
        cells = [("vertex", np.arange(n, dtype=np.int64).reshape(-1, 1))]
    else:
        cells = [("triangle", np.asarray(triangles, dtype=np.int64))]
    pdata = {k: _pad_vectors(v) for k, v in (point_data or {}).items()}
    cdata = {k: [_pad_vectors(v)] for k, v in (cell_data or {}).items()}
    mesh = meshio.Mesh(pts, cells, point_data=pdata, cell_data=cdata)
    path = Path(path)
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu", binary=True, compression="zlib")


class PvdWriter:
    """A ParaView collection (.pvd) that lists (time, file) pairs.

    The whole PVD is rewritten atomically after each frame, so it always
    lists only complete VTU files.
    """

    def __init__(self, path: str | os.PathLike, entries: list[tuple[float, str]] | None = None):
        self.path = Path(path)
        self.entries: list[tuple[float, str]] = list(entries or [])

    def add(self, time: float, filename: str) -> None:
        self.entries.append((float(time), filename))
        self.flush()

    def flush(self) -> None:
        lines = [
            '<?xml version="1.0"?>',
            '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
            "  <Collection>",
        ]
        for t, f in self.entries:
            lines.append(f'    <DataSet timestep="{t:.9g}" group="" part="0" file={quoteattr(f)}/>')
        lines += ["  </Collection>", "</VTKFile>", ""]
        write_text_atomic(self.path, "\n".join(lines))


def read_vtu(path: str | os.PathLike) -> meshio.Mesh:
    """Read a VTU file back (tests, post-processing)."""
    return meshio.read(path)
