"""Mesh files, with vertex count and order kept exactly.

OBJ (optionally gzipped) is parsed here directly: polygons are fan-triangulated, texture and normal
indices are dropped, and vertices are never merged or reordered. Other formats (PLY, OFF, GLB, STL)
go through pymeshlab in :func:`read_mesh`.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


def read_obj(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V (n, 3) float64, F (m, 3) int64 0-based) from an OBJ or OBJ.gz; ``ValueError`` on bad content."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    opener = gzip.open if path.suffix == ".gz" else open
    verts: list[str] = []
    faces: list[list[int]] = []
    try:
        with opener(path, "rt") as fh:
            for line in fh:
                if line.startswith("v "):
                    verts.append(line[2:])
                elif line.startswith("f "):
                    idx = [int(tok.split("/", 1)[0]) for tok in line[2:].split()]
                    faces.extend([idx[0], idx[i], idx[i + 1]] for i in range(1, len(idx) - 1))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable OBJ ({exc})") from None
    if not verts:
        raise ValueError(f"{path}: no vertices")
    v = np.loadtxt(verts, dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if f.size:
        f = np.where(f < 0, f + len(v), f - 1)  # OBJ: 1-based, negative = relative
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{path}: face indices out of range for {len(v)} vertices")
    return v, f


def write_obj(path: str | Path, vertices: NDArray[np.floating], faces: NDArray[np.integer],
              header: str = "") -> Path:
    """Write an OBJ (1-based faces); vertex order is kept."""
    from .files import atomic_write

    path = Path(path)
    with atomic_write(path, "w") as fh:
        for line in header.splitlines():
            fh.write(f"# {line}\n")
        np.savetxt(fh, np.asarray(vertices, np.float64), fmt="v %.6f %.6f %.6f")
        np.savetxt(fh, np.asarray(faces, np.int64) + 1, fmt="f %d %d %d")
    return path
