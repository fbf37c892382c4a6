"""The project's canonical face: topology and reference geometry for every later mesh operation.

Loaded from ``data/canonical_face/`` (see its README): 468 vertices in the landmark order, cm, face
frame (+x the subject's left, +y up, +z toward the viewer), counter-clockwise triangles with holes at
the mouth and both eyes; named regions, the left/right symmetry map and rigid-alignment weights.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

NUM_VERTICES = 468


def data_dir() -> Path:
    return Path(__file__).resolve().parent / "data" / "canonical_face"


@dataclass(frozen=True)
class CanonicalFace:
    """The canonical face mesh.

    Attributes
    ----------
    vertices : (468, 3) float64, cm, face frame.
    faces : (m, 3) int64, 0-based, counter-clockwise seen from +z.
    regions : dict of name -> (r,) int64 vertex indices (ordered for chains and loops).
    mirror : (468,) int64, the vertex at each vertex's mirror position.
    rigid_weights : (468,) float64 in [0, 1], for head-pose Procrustes.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    regions: dict[str, NDArray[np.int64]]
    mirror: NDArray[np.int64]
    rigid_weights: NDArray[np.float64]

    def region_mask(self, *names: str) -> NDArray[np.bool_]:
        """Boolean (468,) mask of the union of the named regions."""
        mask = np.zeros(NUM_VERTICES, bool)
        for name in names:
            if name not in self.regions:
                raise ValueError(f"region: expected one of {sorted(self.regions)}, got {name!r}")
            mask[self.regions[name]] = True
        return mask


def read_obj_fixed(path: Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Read ``v`` and triangular ``f`` lines of an OBJ, keeping vertex count and order exactly."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            faces.extend([idx[0], idx[i], idx[i + 1]] for i in range(1, len(idx) - 1))
    return np.array(verts, np.float64), np.array(faces, np.int64) - 1


def _load_toml(path: Path) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


@functools.lru_cache(maxsize=1)
def load_canonical_face() -> CanonicalFace:
    """The canonical face, loaded once."""
    folder = data_dir()
    if not (folder / "canonical_face.obj").is_file():
        raise ValueError(f"{folder}: canonical face missing; run scripts/build_canonical_face.py")
    v, f = read_obj_fixed(folder / "canonical_face.obj")
    regions = {k: np.asarray(val, np.int64) for k, val in _load_toml(folder / "regions.toml").items()}
    mirror = np.asarray(_load_toml(folder / "symmetry.toml")["mirror"], np.int64)
    weights = np.zeros(len(v))
    for k, w in _load_toml(folder / "rigid_weights.toml")["weights"].items():
        weights[int(k)] = float(w)
    for a in (v, f, mirror, weights, *regions.values()):
        a.setflags(write=False)
    return CanonicalFace(v, f, regions, mirror, weights)
