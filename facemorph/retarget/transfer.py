"""Dense deformation transfer: carry displacements known at a few hundred correspondences onto every
vertex of a target mesh.

The source (the 468-vertex captured face, or any sparse point set) moves by ``d_i`` at points that
correspond to target vertices ``c_i``. The target's displacement field ``x`` minimises a smoothness
energy on the target surface with ``x[c_i]`` fixed:

- ``order=2`` (default): biharmonic, ``x^T L M^-1 L x`` with libigl's cotangent Laplacian L and Voronoi
  mass M. Smooth (C1) across the constraints, so sparse samples give a smooth field.
- ``order=1``: harmonic, ``-x^T L x``; cheaper, with kinks at the constraints.

The source displacements are first brought into the target frame by the similarity that best maps
the source points onto the corresponding target vertices (so a target in metres or turned sideways
gets deltas in its own units and axes). The quadratic is factorised once (:mod:`.quadratic`,
CHOLMOD's supernodal Cholesky) and every shape is one back-substitution (all shapes and all three
coordinates go in one right-hand side).

Vertices the correspondences cannot reach stay still (``far="still"``) or follow the best rigid motion
of the constrained points (``far="rigid"``): whole components without a correspondence (eyeballs,
teeth, a stray part), unreferenced vertices, and vertices farther than ``falloff x far_distance`` from
every correspondence (the back of the head). Between ``far_distance`` and that, the motion fades out:
those vertices stay free but are pulled toward their far value with a weight rising smoothly from
zero (a hard wall at ``far_distance`` bends the field sharply there: 13.6% against 12.4% mean error
on the ICT benchmark, ``benchmarks/scan_transfer.py``). Duplicate vertices (a UV seam) are solved
once and share the result; degenerate triangles are left out of the Laplacian. The target's vertex
order and count are never changed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..memory import ordinary_pages
from ..meshio import MeshReport, inspect_mesh
from ..procrustes import weighted_similarity
from ..validation import as_array, check_faces, check_vertices
from .quadratic import FixedQuadratic

log = logging.getLogger(__name__)

FAR_MODES = ("still", "rigid")
#: Default reach of the correspondences on the target, as a multiple of their median spacing (the
#: median distance from a correspondence to its nearest neighbour). Beyond it a vertex is "far".
FAR_SPACINGS = 6.0
#: Vertices between ``far_distance`` and ``FALLOFF x far_distance`` from the correspondences fade out
#: (1: a hard wall at ``far_distance``).
FALLOFF = 2.0
#: The fade's full pull toward the far value, in units of ``mass / far_distance**4`` (the biharmonic
#: energy's scale, so the fade does not depend on the mesh's units or density). Measured on the ICT
#: benchmark: 10-300 all within 0.2 points of each other.
FALLOFF_STIFFNESS = 30.0


@dataclass(frozen=True)
class TransferReport:
    """What one :class:`DeformationTransfer` set-up found and cost."""

    mesh: MeshReport
    n_constrained: int
    n_far: int
    n_free: int
    scale: float  # target units per source unit
    far_distance: float  # target units
    factor_seconds: float
    n_fading: int = 0  # free nodes between far_distance and falloff x far_distance


def solve_nodes(rep: MeshReport, faces: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                                                    NDArray[np.int64]]:
    """What a transfer solves on: the merged, referenced vertices ("nodes"). Returns the nodes (their
    first vertex index), each vertex's node (-1: unreferenced), and the good faces in node indices."""
    node_of = rep.representative
    referenced = np.ones(rep.n_vertices, bool)
    referenced[rep.unreferenced] = False
    nodes = np.unique(node_of[referenced])
    local = np.full(rep.n_vertices, -1, np.int64)
    local[nodes] = np.arange(len(nodes))
    return nodes, local, local[node_of[faces[rep.good_faces]]]


def constraint_average(constraint_node: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], Any]:
    """Several correspondences on one node have their displacements averaged: the constrained nodes
    (c',), each correspondence's slot among them (c,), and the (c', c) averaging matrix (sparse)."""
    import scipy.sparse as sp

    cnodes, slot = np.unique(constraint_node, return_inverse=True)
    counts = np.bincount(slot, minlength=len(cnodes)).astype(np.float64)
    average = sp.csr_matrix((1.0 / counts[slot], (slot, np.arange(len(slot)))), shape=(len(cnodes), len(slot)))
    return cnodes, slot, average


def default_far_distance(constrained: NDArray[np.float64]) -> float:
    """:data:`FAR_SPACINGS` x the median nearest-neighbour spacing of the constrained positions (c, 3)."""
    from scipy.spatial import cKDTree

    spacing = cKDTree(constrained).query(constrained, k=2)[0][:, 1] if len(constrained) > 1 else np.ones(1)
    return FAR_SPACINGS * float(np.median(spacing))


def nodes_to_vertices(z: NDArray[np.float64], rep: MeshReport, local: NDArray[np.int64]) -> NDArray[np.float64]:
    """(k, n, 3) every vertex's value from the solve nodes' ``z`` (n_nodes, k, 3): duplicates share their
    node's, unreferenced vertices get zero."""
    out = np.zeros((z.shape[1], rep.n_vertices, 3))
    has = local[rep.representative] >= 0
    out[:, has] = z[local[rep.representative[has]]].transpose(1, 0, 2)
    return out


class DeformationTransfer:
    """Precomputed transfer onto one target mesh; :meth:`transfer` maps any number of shapes.

    Parameters
    ----------
    target_vertices : (n, 3) float64, the target neutral, any units.
    target_faces : (m, 3) int64, triangles (quads must be split before; :func:`facemorph.meshio.read_mesh`
        does it).
    target_index : (c,) int64, the target vertex of each correspondence.
    source_points : (c, 3) float64, the source's neutral at the correspondences (source units, cm for a
        facemorph model). Used for the similarity source -> target.
    order : 1 (harmonic) or 2 (biharmonic).
    far : "still" or "rigid", for the vertices the correspondences do not reach.
    far_distance : target units; vertices farther than this from every correspondence fade out, and
        beyond ``falloff`` times it they are "far". Default ``FAR_SPACINGS`` x the median spacing of the
        correspondences; ``inf`` turns it off.
    falloff : >= 1, where the fade ends, in multiples of ``far_distance`` (1: no fade, a hard edge).
    """

    @ordinary_pages()
    def __init__(self, target_vertices: ArrayLike, target_faces: ArrayLike, target_index: ArrayLike,
                 source_points: ArrayLike, order: int = 2, far: str = "still",
                 far_distance: float | None = None, falloff: float = FALLOFF) -> None:
        import igl
        import scipy.sparse as sp
        from scipy.spatial import cKDTree

        t0 = time.perf_counter()
        v = check_vertices("target_vertices", target_vertices)
        f = check_faces("target_faces", target_faces, len(v))
        idx = as_array("target_index", target_index, np.int64).reshape(-1)
        src = check_vertices("source_points", source_points, len(idx))
        if len(idx) < 3:
            raise ValueError(f"target_index: expected at least 3 correspondences, got {len(idx)}")
        if idx.min() < 0 or idx.max() >= len(v):
            raise ValueError(f"target_index: expected indices in [0, {len(v)}), got {idx.min()}..{idx.max()}")
        if order not in (1, 2, 3):
            raise ValueError(f"order: expected 1 (harmonic), 2 (biharmonic) or 3 (triharmonic), got {order!r}")
        if far not in FAR_MODES:
            raise ValueError(f"far: expected one of {FAR_MODES}, got {far!r}")
        if not np.isfinite(falloff) or falloff < 1:
            raise ValueError(f"falloff: expected a finite number >= 1 (multiples of far_distance), got {falloff!r}")
        self.n = len(v)
        self._v = v
        self.order, self.far = order, far
        rep = inspect_mesh(v, f)
        self.mesh = rep
        s, r, t = weighted_similarity(src, v[idx], np.ones(len(idx)))
        self._scale, self._rotation = float(s), r
        resid = np.linalg.norm(s * src @ r.T + t - v[idx], axis=1)
        log.info("transfer: similarity source -> target scale %.4g, residual median %.3g target units",
                 s, float(np.median(resid)))

        nodes, local, faces = solve_nodes(rep, f)
        node_of = rep.representative
        vn = v[nodes]
        self._constraint_node = local[node_of[idx]]
        if (self._constraint_node < 0).any():
            bad = idx[self._constraint_node < 0][:5]
            raise ValueError(f"target_index: correspondences on unreferenced vertices (e.g. {bad.tolist()})")
        cnodes, self._slot, self._average = constraint_average(self._constraint_node)

        # far nodes: in a component with no correspondence, or out of reach
        comp = rep.component[nodes]
        reached = np.isin(comp, rep.component[nodes[cnodes]])
        cpos = vn[cnodes]
        self.far_distance = float(default_far_distance(cpos) if far_distance is None else far_distance)
        if self.far_distance <= 0:
            raise ValueError(f"far_distance: expected > 0 target units, got {self.far_distance!r}")
        dist = cKDTree(cpos).query(vn)[0]
        far_nodes = np.flatnonzero((~reached) | (dist > falloff * self.far_distance))
        far_nodes = np.setdiff1d(far_nodes, cnodes)
        self._cnodes, self._far_nodes = cnodes, far_nodes
        self._nodes, self._local = nodes, local
        known = np.concatenate([cnodes, far_nodes]).astype(np.int64)

        lap = -igl.cotmatrix(vn, faces)  # positive semi-definite
        mass = np.asarray(igl.massmatrix(vn, faces, igl.MASSMATRIX_TYPE_VORONOI).diagonal())
        q = lap
        if order > 1:
            m_diag = mass.copy()
            m_diag[m_diag <= 0] = np.min(m_diag[m_diag > 0]) if (m_diag > 0).any() else 1.0
            step = sp.diags(1.0 / m_diag) @ lap
            for _ in range(order - 1):
                q = q @ step
            q = 0.5 * (q + q.T)
        # the fade: a pull sum_i w_i |x_i - far value|^2, w smoothstep from far_distance to its end
        fade = np.zeros(len(nodes))
        if falloff > 1 and np.isfinite(self.far_distance):
            u = np.clip((dist - self.far_distance) / ((falloff - 1) * self.far_distance), 0.0, 1.0)
            fade = FALLOFF_STIFFNESS / self.far_distance**4 * mass * u * u * (3 - 2 * u)
            fade[cnodes] = 0.0
            fade[far_nodes] = 0.0
        fading = np.flatnonzero(fade > 0)
        self._fading, self._fade = fading, fade[fading]
        q = (q + sp.diags(fade)).tocsc() if len(fading) else q.tocsc()
        # isolated nodes (on no good face) have no energy: fix them with the far ones
        isolated = np.flatnonzero(np.asarray(abs(q).sum(axis=1)).ravel() == 0)
        isolated = np.setdiff1d(isolated, known)
        if len(isolated):
            far_nodes = np.union1d(far_nodes, isolated)
            self._far_nodes = far_nodes
            known = np.concatenate([cnodes, far_nodes]).astype(np.int64)
        self._known = known
        try:
            self._solve = FixedQuadratic(q, known)
        except ValueError as err:
            raise ValueError(f"target mesh: the smoothness system could not be factorised (degenerate mesh?): "
                             f"{err}") from None
        self._n_nodes = len(nodes)
        self.report = TransferReport(rep, len(cnodes), len(far_nodes), len(nodes) - len(known), self._scale,
                                     self.far_distance, time.perf_counter() - t0, len(fading))
        log.info("transfer: %s; %d constrained, %d far, %d free nodes (%d fading); factorised in %.2f s",
                 rep.summary(), len(cnodes), len(far_nodes), self.report.n_free, len(fading),
                 self.report.factor_seconds)

    @ordinary_pages()
    def transfer(self, deltas: ArrayLike) -> NDArray[np.float64]:
        """Target deltas (k, n, 3), target units and axes, from source deltas (k, c, 3) at the correspondences."""
        y_c = self._constrained(deltas)
        k = y_c.shape[1] // 3
        y_far = np.zeros((len(self._far_nodes), k * 3))
        if self.far == "rigid" and len(self._far_nodes):
            y_far = self._rigid_far(y_c.reshape(-1, k, 3)).reshape(len(self._far_nodes), k * 3)
        y = np.vstack([y_c, y_far])
        b = None  # no linear term: the fade pulls toward zero
        if self.far == "rigid" and len(self._fading):  # the fade pulls toward the rigid motion
            b = np.zeros((self._n_nodes, k * 3))
            pos = self._v[self._nodes[self._fading]]
            b[self._fading] = -self._fade[:, None] * self._rigid_at(y_c.reshape(-1, k, 3), pos).transpose(
                1, 0, 2).reshape(len(pos), k * 3)
        z = self._solve.solve(b, y)
        out = nodes_to_vertices(z.reshape(self._n_nodes, k, 3), self.mesh, self._local)
        if self.far == "rigid" and len(self.mesh.unreferenced):
            unref = self.mesh.unreferenced
            out[:, unref] = self._rigid_at(y_c.reshape(-1, k, 3), self._v[unref])
        return out

    def rigid_at(self, deltas: ArrayLike, positions: ArrayLike) -> NDArray[np.float64]:
        """(k, p, 3) the displacement at ``positions`` (target units) of the best rigid motion of the
        correspondences under source deltas (k, c, 3): what ``far="rigid"`` gives far vertices."""
        y_c = self._constrained(deltas)
        return self._rigid_at(y_c.reshape(len(y_c), -1, 3), check_vertices("positions", positions))

    def _constrained(self, deltas: ArrayLike) -> NDArray[np.float64]:
        """(n_c, k * 3) the source deltas (k, c, 3) in the target frame, averaged per constrained node."""
        d = as_array("deltas", deltas, np.float64)
        d = d[None] if d.ndim == 2 else d
        if d.ndim != 3 or d.shape[1:] != (self._average.shape[1], 3):
            raise ValueError(f"deltas: expected shape (k, {self._average.shape[1]}, 3), got {d.shape}")
        moved = self._scale * d @ self._rotation.T
        return self._average @ moved.transpose(1, 0, 2).reshape(moved.shape[1], len(d) * 3)

    def _rigid_far(self, y_c: NDArray[np.float64]) -> NDArray[np.float64]:
        pos = self._v[self._nodes[self._far_nodes]]
        return self._rigid_at(y_c, pos).transpose(1, 0, 2)

    def _rigid_at(self, y_c: NDArray[np.float64], positions: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k, p, 3) displacement at ``positions`` of the best rigid motion of the constrained nodes."""
        base = self._v[self._nodes[self._cnodes]]
        k = y_c.shape[1]
        _s, r, t = weighted_similarity(np.broadcast_to(base, (k, *base.shape)),
                                      base[None] + y_c.transpose(1, 0, 2), np.ones((k, len(base))), scale=False)
        return np.einsum("kij,pj->kpi", r, positions) + t[:, None] - positions[None]


def transfer_deltas(target_vertices: ArrayLike, target_faces: ArrayLike, target_index: ArrayLike,
                    source_points: ArrayLike, deltas: ArrayLike, **kwargs) -> NDArray[np.float64]:
    """One call: :class:`DeformationTransfer` (kwargs) then :meth:`~DeformationTransfer.transfer`."""
    return DeformationTransfer(target_vertices, target_faces, target_index, source_points, **kwargs).transfer(deltas)
