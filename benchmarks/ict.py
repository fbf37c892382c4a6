"""The ICT-FaceKit rig from ../shared/data, sampled onto facemorph's 468-vertex face topology.

The canonical face is aligned to the ICT neutral by a similarity from seven landmarks (eye and mouth
corners, nose tip: ICT's iBUG-68 indices 36, 39, 42, 45, 48, 54, 30), refined by similarity ICP against
ICT's narrow face region; each canonical vertex then takes its nearest ICT vertex. The sampled
sequences keep the canonical triangles, so groups, lip pairs and smoothing apply unchanged.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facemorph.canonical import load_canonical_face
from facemorph.meshio import read_obj
from facemorph.procrustes import apply_similarity, weighted_similarity

IBUG = {36: 33, 39: 133, 42: 362, 45: 263, 48: 61, 54: 291, 30: 1}  # iBUG-68 index -> 468 index
NARROW_FACE = 6706  # ICT vertices 0..6705: the narrow face region
FACE_REGION = 9409  # ICT vertices 0..9408: the face
JAW_MOVING_CM = 1.0  # an ICT vertex "follows the jaw" if jawOpen moves it more than this


@dataclass
class IctRig:
    neutral: np.ndarray  # (26719, 3) cm
    names: list[str]
    deltas: np.ndarray  # (53, 26719, 3) cm
    faces: np.ndarray  # (m, 3)
    landmarks68: np.ndarray  # (68,) ICT vertex indices


def load_ict(shared: Path) -> IctRig:
    folder = shared / "ict_facekit"
    neutral, faces = read_obj(folder / "generic_neutral_mesh.obj")
    meta = json.loads((folder / "vertex_indices.json").read_text())
    names = list(meta["expressions"])
    deltas = np.stack([read_obj(folder / "expressions" / f"{n}.obj.gz")[0] - neutral for n in names])
    return IctRig(neutral, names, deltas, faces, np.asarray(meta["idx_to_landmark_verts"], np.int64))


def align_canonical(rig: IctRig, iters: int = 30) -> np.ndarray:
    """The canonical face (468, 3) moved onto the ICT neutral by a similarity (landmarks, then ICP)."""
    src = load_canonical_face().vertices
    ib = np.array(list(IBUG))
    s, r, t = weighted_similarity(src[[IBUG[i] for i in ib]], rig.neutral[rig.landmarks68[ib]], np.ones(len(ib)))
    target = rig.neutral[:NARROW_FACE]
    tree = cKDTree(target)
    for _ in range(iters):
        moved = apply_similarity(src, s, r, t)
        dist, nn = tree.query(moved)
        w = (dist < np.quantile(dist, 0.9)).astype(float)  # trim the worst 10%: the outline's overhang
        s, r, t = weighted_similarity(src, target[nn], w)
    return apply_similarity(src, s, r, t)


def canonical_correspondences(rig: IctRig, iters: int = 30) -> np.ndarray:
    """(468,) ICT vertex index for each canonical-face vertex."""
    face = load_canonical_face()
    src = face.vertices
    moved = align_canonical(rig, iters)
    # Lips: the nearest vertex can land on the wrong lip (the closed mouths differ by ~2 mm), so
    # vertices that follow the jaw (lower lip, chin) match only ICT vertices that follow jawOpen.
    jaw = np.linalg.norm(rig.deltas[rig.names.index("jawOpen")][:FACE_REGION], axis=1) > JAW_MOVING_CM
    mouth_y = src[[61, 291], 1].mean()
    lower = face.region_mask("lower_lip") | (src[:, 1] < mouth_y - 0.3)
    out = np.empty(len(src), np.int64)
    for mask, pool in ((lower, np.flatnonzero(jaw)), (~lower, np.flatnonzero(~jaw))):
        _, nn = cKDTree(rig.neutral[pool]).query(moved[mask])
        out[mask] = pool[nn]
    return out
