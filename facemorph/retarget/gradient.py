"""Deformation transfer by gradients (Sumner and Popovic 2004, in its Poisson form).

The biharmonic transfer (:mod:`.transfer`) knows the source's motion only at the correspondences
and fills in a smooth field. The source is a mesh, though (the 468-vertex captured face), so its
motion is known everywhere on its surface, as a deformation gradient per triangle: how the
triangle stretches and turns. Deformation transfer asks every target triangle to deform as the
source triangle it lies on:

    min_d  sum_t  a_t || grad d_t - R J_{s(t)} R^T ||_F^2     with d fixed at the correspondences

``d`` the target's displacement (n, 3), ``grad`` libigl's per-face gradient operator, ``a_t`` the
face areas, ``J_s`` the in-plane gradient of the source displacement on source triangle ``s``,
``s(t)`` the source triangle closest to target triangle ``t``'s centroid once the source is mapped
onto the target by the similarity (s, R, t) of the correspondences, and the displacements at the
correspondences the source's (scaled and turned). The normal equations are the cotangent Laplacian
``G^T A G``, factorised once (:mod:`.quadratic`); each shape and coordinate is one
back-substitution. Target triangles farther than ``far_distance`` from the source surface, and whole
pieces without a correspondence, do not deform (gradient zero; a piece with no correspondence stays).
Duplicate vertices are solved once (as :mod:`.transfer` does); vertex order and count are kept.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..meshio import inspect_mesh
from ..procrustes import weighted_similarity
from ..validation import as_array, check_faces, check_vertices
from .quadratic import FixedQuadratic
from .transfer import TransferReport, constraint_average, default_far_distance, nodes_to_vertices, solve_nodes

log = logging.getLogger(__name__)


class GradientTransfer:
    """Precomputed deformation transfer onto one target; :meth:`transfer` maps source shapes.

    Parameters
    ----------
    target_vertices, target_faces : the target neutral (n, 3), any units, and its triangles.
    target_index : (c,) target vertex of each correspondence.
    source_vertices, source_faces : the source mesh (n_s, 3) (source units; cm for facemorph) and its
        triangles.
    source_index : (c,) source vertex of each correspondence.
    far_distance : target units; target triangles farther than this from the source surface do not
        deform. Default :data:`.transfer.FAR_SPACINGS` x the correspondences' median spacing.
    """

    def __init__(self, target_vertices: ArrayLike, target_faces: ArrayLike, target_index: ArrayLike,
                 source_vertices: ArrayLike, source_faces: ArrayLike, source_index: ArrayLike,
                 far_distance: float | None = None) -> None:
        import igl
        import scipy.sparse as sp
        t0 = time.perf_counter()
        v = check_vertices("target_vertices", target_vertices)
        f = check_faces("target_faces", target_faces, len(v))
        vs = check_vertices("source_vertices", source_vertices)
        fs = check_faces("source_faces", source_faces, len(vs))
        ti = as_array("target_index", target_index, np.int64).reshape(-1)
        si = as_array("source_index", source_index, np.int64).reshape(-1)
        if len(ti) != len(si) or len(ti) < 3:
            raise ValueError(f"target_index, source_index: expected as many (>= 3), got {len(ti)} and {len(si)}")
        if ti.min() < 0 or ti.max() >= len(v) or si.min() < 0 or si.max() >= len(vs):
            raise ValueError("target_index, source_index: expected indices into the target and the source")
        self.n, self._vs, self._fs, self._si = len(v), vs, fs, si
        s, r, t = weighted_similarity(vs[si], v[ti], np.ones(len(si)))
        self._scale, self._rotation = float(s), r
        rep = inspect_mesh(v, f)
        self.mesh = rep
        nodes, local, faces = solve_nodes(rep, f)  # merged, referenced vertices, as the biharmonic transfer
        node_of = rep.representative
        vn = v[nodes]
        cnodes, self._slot, self._average = constraint_average(local[node_of[ti]])
        # each target face reads the source triangle under its centroid (the source mapped onto the target)
        aligned = s * vs @ r.T + t
        centroids = vn[faces].mean(axis=1)
        # degenerate source triangles (two source vertices on one point) have no gradient: never read
        src_area = 0.5 * igl.doublearea(vs, fs)
        good = np.flatnonzero(src_area > 1e-12 * max(float(np.median(src_area)), 1e-300))
        d2, src_face, _ = igl.point_mesh_squared_distance(centroids, aligned, fs[good])
        src_face = good[np.asarray(src_face, np.int64)]
        self.far_distance = float(default_far_distance(vn[cnodes]) if far_distance is None else far_distance)
        self._src_face = np.asarray(src_face, np.int64)
        self._covered = np.sqrt(np.maximum(d2, 0)) <= self.far_distance
        # pieces with no correspondence stay: their nodes are fixed at zero
        comp = rep.component[nodes]
        unreached = np.flatnonzero(~np.isin(comp, comp[cnodes]))
        self._g = igl.grad(vn, faces)  # (3m, n): [d/dx; d/dy; d/dz] of a per-vertex function, per face
        area = 0.5 * igl.doublearea(vn, faces)
        self._area3 = np.tile(area, 3)
        q = (self._g.T @ sp.diags(self._area3) @ self._g).tocsc()
        isolated = np.flatnonzero(np.asarray(abs(q).sum(axis=1)).ravel() == 0)
        fixed = np.setdiff1d(np.union1d(unreached, isolated), cnodes)
        self._cnodes, self._fixed = cnodes, fixed
        known = np.concatenate([cnodes, fixed]).astype(np.int64)
        try:
            self._solve = FixedQuadratic(q, known)
        except ValueError as err:
            raise ValueError(f"target mesh: the Poisson system could not be factorised (degenerate mesh?): "
                             f"{err}") from None
        self._n_nodes, self._local, self._m = len(nodes), local, len(faces)
        self._gs = igl.grad(vs, fs)
        self.report = TransferReport(rep, len(cnodes), len(fixed), len(nodes) - len(known), self._scale,
                                     self.far_distance, time.perf_counter() - t0)
        log.info("gradient transfer: %d faces read %d source triangles (%d beyond %.3g), factorised in %.2f s",
                 len(faces), len(fs), int((~self._covered).sum()), self.far_distance, self.report.factor_seconds)

    def transfer(self, deltas: ArrayLike) -> NDArray[np.float64]:
        """Target deltas (k, n, 3), target units and axes, from source deltas (k, n_s, 3) on every
        source vertex (source units)."""
        d = as_array("deltas", deltas, np.float64)
        if d.ndim == 2:
            d = d[None]
        if d.ndim != 3 or d.shape[1:] != (len(self._vs), 3):
            raise ValueError(f"deltas: expected shape (k, {len(self._vs)}, 3) on every source vertex, got {d.shape}")
        k, ms = len(d), len(self._fs)
        r = self._rotation
        # the source displacement's gradient per source face: jac[k, f, c, :] = grad of coordinate c
        gd = (self._gs @ d.transpose(1, 0, 2).reshape(len(self._vs), 3 * k)).reshape(3, ms, k, 3)
        gd = np.nan_to_num(gd, nan=0.0, posinf=0.0, neginf=0.0)  # degenerate faces (never read)
        jac = gd.transpose(2, 1, 3, 0)  # (k, m_s, c, direction)
        jac = np.einsum("ij,kfjl,ml->kfim", r, jac, r)  # into the target's axes (dimensionless: no scale)
        want = jac[:, self._src_face] * self._covered[None, :, None, None]  # (k, m, c, direction)
        # right-hand side G^T A g per coordinate: g stacked as the gradient operator's rows
        g = want.transpose(3, 1, 0, 2).reshape(3 * self._m, 3 * k)  # rows (direction, face), cols (k, c)
        b = self._g.T @ (self._area3[:, None] * g)
        moved = self._scale * d[:, self._si] @ r.T
        y_c = self._average @ moved.transpose(1, 0, 2).reshape(len(self._si), 3 * k)
        y = np.vstack([y_c, np.zeros((len(self._fixed), 3 * k))])
        z = self._solve.solve(-b, y)
        return nodes_to_vertices(z.reshape(self._n_nodes, k, 3), self.mesh, self._local)
