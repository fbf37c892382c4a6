"""Carrying a template's blendshapes onto a person's neutral (the same topology: the canonical face).

Two ways, both on (n, 3) cm meshes with the same vertex order and triangles:

:func:`similarity_transfer`
    Each template delta turned and scaled by the similarity that best maps the template neutral onto
    the person's: the motion keeps its size relative to the face and its direction relative to the
    head, and nothing else adapts (the biharmonic interpolation of :mod:`facemorph.retarget.transfer`
    reduces to this when every vertex is a correspondence).
:func:`deformation_transfer`
    Sumner and Popovic (2004): the template's per-triangle deformation gradients (with the normal as
    the third axis) are applied to the person's triangles, and the deformed mesh is the least-squares
    fit of those edges (a Poisson solve, factorised once for every shape). A rounder cheek turns a
    smile's motion with the cheek's own surface. A weak anchor toward the similarity transfer fixes
    the solve's translation and keeps ill-posed slivers in place.

The result of either is a (k, n, 3) delta stack for the person's neutral.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..procrustes import weighted_similarity
from ..tolerances import AREA_EPS_CM2
from ..validation import check_faces, check_vertices

#: Weight of the anchor toward the similarity transfer, relative to the mean triangle area (cm^2):
#: small enough that the edges decide the shape (1e-3 of a triangle's own term), big enough to pin the
#: three translations the edges leave free.
ANCHOR_REL = 1e-3
TRANSFERS = ("deformation", "similarity")


def _check(template_neutral, template_deltas, neutral, faces=None):
    t0 = check_vertices("template_neutral", template_neutral)
    n = len(t0)
    d = np.asarray(template_deltas, np.float64)
    if d.ndim != 3 or d.shape[1:] != (n, 3) or not np.isfinite(d).all():
        raise ValueError(f"template_deltas: expected finite (k, {n}, 3) cm, got {d.shape}")
    x0 = check_vertices("neutral", neutral, n)
    f = check_faces("faces", faces, n) if faces is not None else None
    return t0, d, x0, f


def similarity_transfer(template_neutral: NDArray[np.floating], template_deltas: NDArray[np.floating],
                        neutral: NDArray[np.floating]) -> NDArray[np.float64]:
    """(k, n, 3) deltas for ``neutral`` (n, 3) cm: the template's deltas (k, n, 3) turned and scaled by
    the similarity from ``template_neutral`` (n, 3) onto ``neutral``."""
    t0, d, x0, _ = _check(template_neutral, template_deltas, neutral)
    s, rot, _ = weighted_similarity(t0, x0, np.ones(len(t0)))
    return s * np.einsum("ij,knj->kni", rot, d)


def _frames(v: NDArray[np.float64], f: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per triangle the (3, 3) frame [e1, e2, n / sqrt(|n|)] (Sumner's fourth vertex) and its area."""
    e1 = v[f[:, 1]] - v[f[:, 0]]
    e2 = v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    norm = np.linalg.norm(n, axis=1)
    area = 0.5 * norm
    n = n / np.sqrt(np.maximum(norm, AREA_EPS_CM2))[:, None]
    return np.stack([e1, e2, n], axis=2), area


class DeformationTransfer:
    """Deformation transfer from a template onto one person's neutral, factorised once.

    Parameters
    ----------
    template_neutral, neutral : (n, 3) float64, cm
        The template's rest shape and the person's, same vertex order.
    faces : (m, 3) int64
        The shared triangles.
    """

    def __init__(self, template_neutral: NDArray[np.floating], neutral: NDArray[np.floating],
                 faces: NDArray[np.int64]) -> None:
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        t0, _, x0, f = _check(template_neutral, np.zeros((0, len(np.asarray(template_neutral)), 3)), neutral, faces)
        # the template is first laid onto the person by a similarity: deformation gradients are then
        # compared in one frame, and a rigidly moved neutral moves the result rigidly
        s, rot, t = weighted_similarity(t0, x0, np.ones(len(t0)))
        self._similarity = (s, rot)
        t0 = s * t0 @ rot.T + t
        self.template_neutral, self.neutral, self.faces = t0, x0, f
        frames_t, area_t = _frames(t0, f)
        frames_x, area_x = _frames(x0, f)
        ok = (area_t > AREA_EPS_CM2) & (area_x > AREA_EPS_CM2)
        self._ok = ok
        self._inv_t = np.zeros_like(frames_t)
        self._inv_t[ok] = np.linalg.inv(frames_t[ok])
        self._edges_x = frames_x[:, :, :2]  # the person's rest edges (m, 3, 2)
        m, n = len(f), len(x0)
        w = np.where(ok, area_x, 0.0)
        # edge operator: rows (t, e) give x[f[t, e + 1]] - x[f[t, 0]], weighted by sqrt(area)
        rows = np.repeat(np.arange(2 * m), 2)
        cols = np.stack([f[:, 1], f[:, 0], f[:, 2], f[:, 0]], axis=1).reshape(-1)
        vals = np.tile([1.0, -1.0], 2 * m) * np.repeat(np.sqrt(w), 4)
        self._g = sp.csr_matrix((vals, (rows, cols)), shape=(2 * m, n))
        self._sqrt_w = np.sqrt(w)
        self._anchor = ANCHOR_REL * float(w[ok].mean()) if ok.any() else 1.0
        k = (self._g.T @ self._g + self._anchor * sp.identity(n)).tocsc()
        self._solve = splu(k).solve

    def transfer(self, template_deltas: NDArray[np.floating]) -> NDArray[np.float64]:
        """(k, n, 3) deltas for the person from the template's (k, n, 3) deltas (cm)."""
        _, d, _, _ = _check(self.template_neutral, template_deltas, self.neutral)
        s, rot = self._similarity
        d = s * np.einsum("ij,knj->kni", rot, d)  # the template's motions, laid onto the person
        out = np.empty_like(d)
        for j in range(len(d)):
            frames_d, _ = _frames(self.template_neutral + d[j], self.faces)
            q = np.einsum("tij,tjk->tik", frames_d, self._inv_t)  # template deformation gradients
            q[~self._ok] = np.eye(3)
            edges = np.einsum("tij,tjk->tki", q, self._edges_x)  # (m, 2, 3): the person's deformed edges
            rhs_edges = (edges * self._sqrt_w[:, None, None]).reshape(-1, 3)
            target = self.neutral + d[j]
            x = self._solve(self._g.T @ rhs_edges + self._anchor * target)
            out[j] = x - self.neutral
        return out


def deformation_transfer(template_neutral: NDArray[np.floating], template_deltas: NDArray[np.floating],
                         neutral: NDArray[np.floating], faces: NDArray[np.int64]) -> NDArray[np.float64]:
    """The one-call form of :class:`DeformationTransfer`: (k, n, 3) deltas for ``neutral``."""
    return DeformationTransfer(template_neutral, neutral, faces).transfer(template_deltas)


def adapt_template(template_neutral: NDArray[np.floating], template_deltas: NDArray[np.floating],
                   neutral: NDArray[np.floating], faces: NDArray[np.int64],
                   method: str = "deformation") -> NDArray[np.float64]:
    """The template's deltas for ``neutral`` by ``method`` (:data:`TRANSFERS`)."""
    if method == "deformation":
        return deformation_transfer(template_neutral, template_deltas, neutral, faces)
    if method == "similarity":
        return similarity_transfer(template_neutral, template_deltas, neutral)
    raise ValueError(f"method: expected one of {TRANSFERS}, got {method!r}")
