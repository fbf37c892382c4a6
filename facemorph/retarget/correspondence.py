"""Correspondences between the 468-vertex face (a facemorph model) and the vertices of a target mesh.

Three sources, one result: ``(source_index (c,), target_index (c,))`` int64 arrays.

- :func:`load_pairs_csv`: a CSV of ``source_index,target_index`` or ``source_index,x,y,z`` rows (a
  header line is allowed; positions snap to the nearest target vertex).
- :func:`load_landmarks68`: the target's 68 iBUG landmark vertices (JSON), matched to the canonical
  face through ``data/canonical_face/ibug68.toml``; then :func:`register_face` makes all 468 pairs.
- :func:`register_face` (``--auto``): a similarity alignment, then a landmark-guided non-rigid
  registration of the source face onto the target surface (Laplacian-regularised closest points; the
  closest-point queries go through Open3D's RaycastingScene). Without landmarks the target is assumed
  to face +z with +y up (the glTF and facemorph convention) and the start is found by trying a few
  scales around the size ratio.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..canonical import data_dir
from ..procrustes import apply_similarity, weighted_similarity
from ..tomlfile import read_toml
from ..validation import check_faces, check_vertices

log = logging.getLogger(__name__)

#: Registration: closest-point pairs farther than this many median distances are ignored (outline
#: vertices that hang over the target's silhouette, a mouth that is open on one mesh only).
TRIM_MEDIANS = 3.0
#: Laplacian stiffness schedule of the non-rigid stage, relative to the data term: stiff first (the
#: face moves as a whole), then looser so it settles onto the surface.
STIFFNESS = (10.0, 3.0, 1.0, 0.3, 0.1)
#: Weight of a landmark pair relative to a closest-point pair.
LANDMARK_WEIGHT = 10.0


def ibug68_indices() -> NDArray[np.int64]:
    """(68,) canonical-face vertex of each iBUG-68 landmark (``data/canonical_face/ibug68.toml``)."""
    doc = read_toml(data_dir() / "ibug68.toml")
    return np.asarray(doc.data["vertices"], np.int64)


def load_pairs_csv(path: str | Path, n_source: int,
                   target_vertices: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pairs from CSV rows ``source_index,target_index`` or ``source_index,x,y,z`` (0-based indices).

    Errors name the file and the line: wrong column count, non-numbers, indices out of range.
    """
    from scipy.spatial import cKDTree

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    src: list[int] = []
    tgt: list[int] = []
    pos: list[tuple[int, list[float]]] = []
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            for line_no, row in enumerate(csv.reader(fh), 1):
                row = [c.strip() for c in row if c.strip() != ""]
                if not row or row[0].startswith("#"):
                    continue
                if line_no == 1 and not _is_number(row[0]):
                    continue  # a header
                if len(row) not in (2, 4) or not all(_is_number(c) for c in row):
                    raise ValueError(f"{path}, line {line_no}: expected 'source_index,target_index' or "
                                     f"'source_index,x,y,z', got {','.join(row)!r}")
                si = _as_index(row[0], path, line_no)
                if not 0 <= si < n_source:
                    raise ValueError(f"{path}, line {line_no}: source index {si} out of range [0, {n_source})")
                if len(row) == 2:
                    ti = _as_index(row[1], path, line_no)
                    if not 0 <= ti < len(target_vertices):
                        raise ValueError(f"{path}, line {line_no}: target index {ti} out of range "
                                         f"[0, {len(target_vertices)})")
                    src.append(si)
                    tgt.append(ti)
                else:
                    xyz = [float(c) for c in row[1:]]
                    if not np.isfinite(xyz).all():
                        raise ValueError(f"{path}, line {line_no}: position must be finite, got {xyz}")
                    pos.append((si, xyz))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text, expected a CSV file") from None
    if pos:
        _, nn = cKDTree(target_vertices).query(np.array([p for _, p in pos]))
        src += [s for s, _ in pos]
        tgt += [int(i) for i in np.atleast_1d(nn)]
    if len(src) < 3:
        raise ValueError(f"{path}: expected at least 3 correspondences, got {len(src)}")
    return np.asarray(src, np.int64), np.asarray(tgt, np.int64)


def load_landmarks68(path: str | Path, n_target: int) -> NDArray[np.int64]:
    """The target's 68 iBUG landmark vertex indices from JSON: a list of 68 integers, or an object with
    the list under ``"landmarks68"`` or ``"idx_to_landmark_verts"`` (ICT-FaceKit's ``vertex_indices.json``)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("landmarks68", data.get("idx_to_landmark_verts"))
    if (not isinstance(data, list) or len(data) != 68
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in data)):
        raise ValueError(f"{path}: expected a list of 68 integer vertex indices (or an object with "
                         "'landmarks68'), got something else")
    idx = np.asarray(data, np.int64)
    if idx.min() < 0 or idx.max() >= n_target:
        raise ValueError(f"{path}: landmark vertex indices must be in [0, {n_target}), got {idx.min()}..{idx.max()}")
    return idx


@dataclass(frozen=True)
class Registration:
    """The result of :func:`register_face`: every source vertex's target vertex, and how well it fits."""

    target_index: NDArray[np.int64]  # (n_source,)
    registered: NDArray[np.float64]  # (n_source, 3) the source face settled on the target, target units
    distance: NDArray[np.float64]  # (n_source,) from each registered vertex to its target vertex
    scale: float  # target units per source unit


def _closest_points(target_vertices: NDArray[np.float64], target_faces: NDArray[np.int64]):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(target_vertices.astype(np.float32)),
                        o3d.core.Tensor(target_faces.astype(np.uint32)))

    def query(points: NDArray[np.float64]) -> NDArray[np.float64]:
        ans = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        return ans["points"].numpy().astype(np.float64)

    return query


def _uniform_laplacian(n: int, faces: NDArray[np.int64]):
    import scipy.sparse as sp

    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    return sp.eye(n) - sp.diags(1.0 / deg) @ adj


def register_face(source_vertices: NDArray[np.float64], source_faces: NDArray[np.int64],
                  target_vertices: NDArray[np.float64], target_faces: NDArray[np.int64],
                  landmarks: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
                  icp_iters: int = 30) -> Registration:
    """Register the source face onto the target surface (see the module doc).

    Parameters
    ----------
    source_vertices : (n, 3) float64 (cm, the face frame: +y up, +z toward the viewer).
    source_faces : (m, 3) int64.
    target_vertices, target_faces : the target mesh, any units.
    landmarks : optional (source_index (l,), target_index (l,)) pairs that guide every stage.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    from scipy.spatial import cKDTree

    src = check_vertices("source_vertices", source_vertices)
    sf = check_faces("source_faces", source_faces, len(src))
    tv = check_vertices("target_vertices", target_vertices)
    tf = check_faces("target_faces", target_faces, len(tv), at_least=1)  # the ICP reads a surface
    used = np.unique(tf)
    tree = cKDTree(tv[used])
    closest = _closest_points(tv, tf)

    def icp(s: float, r: NDArray, t: NDArray) -> tuple[float, NDArray, NDArray, float]:
        w_l = np.zeros(0)
        for _ in range(icp_iters):
            moved = apply_similarity(src, s, r, t)
            dist, nn = tree.query(moved)
            w = (dist <= TRIM_MEDIANS * np.median(dist)).astype(float)
            a, b = src, tv[used[nn]]
            if landmarks is not None:
                w_l = np.full(len(landmarks[0]), LANDMARK_WEIGHT)
                a = np.vstack([a, src[landmarks[0]]])
                b = np.vstack([b, tv[landmarks[1]]])
                w = np.concatenate([w, w_l])
            s, r, t = weighted_similarity(a, b, w)
        dist, _ = tree.query(apply_similarity(src, s, r, t))
        return s, r, t, float(np.mean(np.sort(dist)[: int(0.8 * len(dist))])) / s

    if landmarks is not None:
        s0, r0, t0 = weighted_similarity(src[landmarks[0]], tv[landmarks[1]], np.ones(len(landmarks[0])))
        s, r, t, _ = icp(s0, r0, t0)
    else:
        # facing +z, +y up: nose tip (the source's frontmost vertex) onto the target's frontmost point
        base = float(np.ptp(tv[used, 0]) / np.ptp(src[:, 0]))
        best = None
        for factor in (0.6, 0.75, 0.9, 1.05):
            s0 = base * factor
            nose = int(np.argmax(src[:, 2]))
            t0 = tv[used[np.argmax(tv[used, 2])]] - s0 * src[nose]
            cand = icp(s0, np.eye(3), t0)
            if best is None or cand[3] < best[3]:
                best = cand
        s, r, t, _ = best
    x0 = apply_similarity(src, s, r, t)

    # non-rigid: min  alpha |L (X - X0)|^2 + sum_i w_i |x_i - p_i|^2 + sum_l W |x_l - q_l|^2
    n = len(src)
    lap = _uniform_laplacian(n, sf)
    ltl = (lap.T @ lap).tocsc()
    x = x0.copy()
    lm_w = np.zeros(n)
    lm_pos = np.zeros((n, 3))
    if landmarks is not None:
        np.add.at(lm_w, landmarks[0], LANDMARK_WEIGHT)
        np.add.at(lm_pos, landmarks[0], LANDMARK_WEIGHT * tv[landmarks[1]])
    for alpha in STIFFNESS:
        for _ in range(3):
            p = closest(x)
            dist = np.linalg.norm(p - x, axis=1)
            w = (dist <= TRIM_MEDIANS * max(np.median(dist), 1e-12)).astype(float)
            a = (alpha * ltl + sp.diags(w + lm_w)).tocsc()
            rhs = alpha * (ltl @ x0) + w[:, None] * p + lm_pos
            x = sla.spsolve(a, rhs)
    dist, nn = tree.query(x)
    if landmarks is not None:
        nn_full = used[nn]
        nn_full[landmarks[0]] = landmarks[1]  # landmark vertices keep exactly the given target vertex
        dist = np.linalg.norm(tv[nn_full] - x, axis=1)
        return Registration(nn_full, x, dist, float(s))
    log.debug("registration: scale %.4g, median distance to target %.3g, 95%% %.3g target units", s,
              float(np.median(dist)), float(np.quantile(dist, 0.95)))
    return Registration(used[nn], x, dist, float(s))


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _as_index(text: str, path: Path, line_no: int) -> int:
    value = float(text)
    if not value.is_integer():
        raise ValueError(f"{path}, line {line_no}: vertex index must be an integer, got {text!r}")
    return int(value)
