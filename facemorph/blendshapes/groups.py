"""Vertex groups: soft per-vertex weights W (g, n) in [0, 1] that split shapes into face regions.

Groups are given by *cores*: vertex sets that belong fully to one group. Every other vertex gets a
smooth weight by harmonic interpolation on the mesh (libigl: Dirichlet energy with the cotangent
Laplacian, cores fixed at 1 for their group and 0 for the others). Harmonic coordinates sum to one, so
the groups partition any delta exactly: sum_g W[g] * D = D. Weights below ``cutoff`` are then
clipped to 0 and the rest renormalised, which keeps the partition of unity and gives each group a
compact support with a soft boundary band.

Presets for the 468-vertex canonical face (regions from ``data/canonical_face/regions.toml``):
``none`` (one group), ``halves`` (the subject's left and right), ``three`` (brows and forehead;
eyes; mouth and jaw: the paper's Figure 5) and ``five`` (forehead and brows; left eye; right eye;
nose and cheeks; mouth and jaw).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..canonical import NUM_VERTICES, load_canonical_face
from ..tomlfile import read_toml

PRESETS = ("none", "halves", "three", "five")
#: The vertex group of shapes joined across groups (facemorph.blendshapes.selection.JOIN_COS): weight
#: 1 on every vertex; growth adds to it only a motion over several groups at once (join_growth).
JOINED_GROUP = "joined"
#: Group names the engine gives its own groups: the ARKit rig's (template.RIG_GROUP) and the joined
#: shapes'. A groups file may not use them.
RESERVED_GROUPS = ("rig", JOINED_GROUP)
#: Harmonic weights under this are dropped (then renormalised): compact support, soft boundaries.
DEFAULT_CUTOFF = 0.1


def harmonic_groups(vertices: NDArray[np.float64], faces: NDArray[np.int64], cores: list[NDArray[np.int64]],
                    cutoff: float = DEFAULT_CUTOFF) -> NDArray[np.float64]:
    """Soft weights (g, n) from core vertex sets by harmonic interpolation (see the module doc)."""
    import igl

    n = len(vertices)
    g = len(cores)
    if g == 1:
        return np.ones((1, n))
    fixed = np.concatenate(cores).astype(np.int64)
    if len(np.unique(fixed)) != len(fixed):
        raise ValueError("cores: a vertex belongs to two groups' cores")
    bc = np.zeros((len(fixed), g))
    row = 0
    for j, core in enumerate(cores):
        bc[row : row + len(core), j] = 1.0
        row += len(core)
    w = igl.harmonic(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64),
                     fixed, bc, 1)
    w = np.clip(np.asarray(w).T, 0.0, 1.0)
    w[w < cutoff] = 0.0
    w /= np.maximum(w.sum(axis=0, keepdims=True), 1e-300)
    return w


def _canonical_cores(preset: str) -> tuple[list[str], list[NDArray[np.int64]]]:
    face = load_canonical_face()
    v = face.vertices

    def region(*names: str) -> NDArray[np.int64]:
        return np.flatnonzero(face.region_mask(*names))

    mouth = region("lips_outer", "upper_lip", "lower_lip", "jaw_line")
    if preset == "halves":
        # cores away from the midline; the 1 cm band around x = 0 blends
        return ["left", "right"], [np.flatnonzero(v[:, 0] > 0.5), np.flatnonzero(v[:, 0] < -0.5)]
    if preset == "three":
        brows = region("forehead", "left_eyebrow", "right_eyebrow")
        eyes = np.setdiff1d(region("left_eye_region", "right_eye_region"), brows)
        return ["brows", "eyes", "mouth"], [brows, eyes, np.setdiff1d(mouth, np.union1d(brows, eyes))]
    if preset == "five":
        brows = region("forehead", "left_eyebrow", "right_eyebrow")
        left = np.setdiff1d(region("left_eye_region"), brows)
        right = np.setdiff1d(region("right_eye_region"), brows)
        mid = np.setdiff1d(region("nose", "left_cheek", "right_cheek"), np.concatenate([brows, left, right, mouth]))
        return (["brows", "left_eye", "right_eye", "nose_cheeks", "mouth"],
                [brows, left, right, mid, np.setdiff1d(mouth, np.concatenate([brows, left, right]))])
    raise ValueError(f"groups: expected one of {PRESETS} or a .toml file, got {preset!r}")


def preset_groups(preset: str, n_vertices: int = NUM_VERTICES,
                  cutoff: float = DEFAULT_CUTOFF) -> tuple[list[str], NDArray[np.float64]]:
    """(names, weights (g, n)) of a preset. Presets other than ``none`` need the 468-vertex face."""
    if preset == "none":
        return ["face"], np.ones((1, n_vertices))
    if n_vertices != NUM_VERTICES:
        raise ValueError(f"groups: preset {preset!r} is defined on the {NUM_VERTICES}-vertex face, "
                         f"got a mesh with {n_vertices} vertices; give a groups TOML file")
    names, cores = _canonical_cores(preset)
    face = load_canonical_face()
    return names, harmonic_groups(face.vertices, face.faces, cores, cutoff)


def load_groups_toml(path: str | Path, vertices: NDArray[np.float64], faces: NDArray[np.int64],
                     cutoff: float = DEFAULT_CUTOFF) -> tuple[list[str], NDArray[np.float64]]:
    """Groups from a TOML file: one table per group with its core vertex indices (0-based).

    ::

        # groups.toml
        [groups.mouth]
        vertices = [0, 13, 14, 17]       # core: full weight
        [groups.eyes]
        vertices = [33, 133, 263, 362]

    Errors name the file and the line (TOML syntax), or the group and the problem.
    """
    doc = read_toml(path)
    path = doc.path
    data = doc.data
    doc.check_keys(data, {"groups"})
    groups = data.get("groups")
    if not isinstance(groups, dict) or not groups:
        raise doc.error("expected at least one [groups.NAME] table", "groups")
    n = len(vertices)
    names, cores = [], []
    for name, table in groups.items():
        if name in RESERVED_GROUPS:
            raise doc.error(f"group {name!r}: the name is facemorph's own (reserved: {', '.join(RESERVED_GROUPS)})",
                            "groups", name)
        if not isinstance(table, dict):
            raise doc.error(f"group {name!r}: expected a table with the key 'vertices'", "groups", name)
        doc.check_keys(table, {"vertices"}, "groups", name)
        idx = table.get("vertices")
        if not isinstance(idx, list) or not idx or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx):
            raise doc.error(f"group {name!r}: 'vertices' must be a non-empty list of integers", "groups", name,
                            "vertices")
        arr = np.asarray(idx, np.int64)
        if arr.min() < 0 or arr.max() >= n:
            raise doc.error(f"group {name!r}: vertex indices must be in [0, {n}), got {arr.min()}..{arr.max()}",
                            "groups", name, "vertices")
        names.append(str(name))
        cores.append(np.unique(arr))
    try:
        return names, harmonic_groups(vertices, faces, cores, cutoff)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def resolve_groups(spec: str, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> tuple[list[str], NDArray]:
    """A preset name or a TOML path."""
    if spec.endswith(".toml"):
        return load_groups_toml(spec, vertices, faces)
    return preset_groups(spec, len(vertices))
