"""Laplacian regularisation of new blendshapes, and the lip-contact constraint.

A captured delta carries landmark noise (~0.5 mm per vertex) on top of the expression, which is
smooth over the face. Implicit smoothing removes the noise and keeps the expression:

    (M + lam * K) d_s = M d          (order 1, K = -cotmatrix, M = Voronoi mass; libigl)
    (M + lam * K M^-1 K) d_s = M d   (order 2: the bi-Laplacian, gentler on the signal)

``lam`` has units of area (cm^2 for order 1, cm^4 for order 2); its square root is roughly the
length scale removed. The system is factorised once per mesh and reused for every shape.

The mesh has holes at the lips, so smoothing treats the upper and lower lip independently, and any
per-shape processing can move them apart: the paper's gaping lips. The contact constraint restores,
at each inner-lip vertex pair that is closed in the frame, the pair's relative displacement of the
raw delta, so every combination of such shapes keeps closed lips closed.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import splu

from ..canonical import load_canonical_face

#: Default smoothing strength for the 468 face: about a 0.3 cm length scale, below the ~1 cm scale of
#: expression features and above the ~0.1-0.2 cm landmark spacing noise.
DEFAULT_LAMBDA_CM2 = 0.1
#: An inner-lip pair counts as closed when its gap is at most the neutral's gap plus this (cm): the
#: network's neutral lips are 1.5-2.3 mm apart, and a parted mouth opens by several mm.
LIP_CONTACT_CM = 0.1
#: On frames with closed lips, the fit weighs each inner-lip pair's gap vector this much against one
#: vertex's position (:class:`.solver.BoundedSolver`): benchmarks/blendshapes.py, held-out lip-gap
#: error in [0, 1] with 1 against 0: d9 0.55 -> 0.47 mm at the same RMS. With the overdrive
#: (generation.OVERDRIVE = 3) d9's closed lips part more: 0.55 mm at 1, 0.49 at 1.5, 0.45 at 2 (where
#: ict-sparse reaches 1.000x the PCA bound); from 3 the synthetic sets' RMS rises.
LIP_FIT_WEIGHT = 1.5
#: Up to this many vertices the smoothing is one precomputed dense operator (M + lam K)^-1 M, in
#: float32 (the 468 face: 0.9 MB, ~32 us a delta); above it, a sparse LU solve.
DENSE_MAX_VERTICES = 2000


def laplacian_operators(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """(K, M): the positive semi-definite cotangent stiffness and the Voronoi mass matrix (libigl)."""
    import igl

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    k = -sp.csc_matrix(igl.cotmatrix(v, f))
    m = sp.csc_matrix(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI))
    return k, m


class LaplacianSmoother:
    """Implicit Laplacian smoothing of per-vertex deltas on one mesh, factorised once.

    Parameters
    ----------
    vertices, faces
        The mesh (the model's neutral), cm.
    lam
        Smoothing strength (cm^2 for order 1, cm^4 for order 2); 0 disables smoothing.
    order
        1 (Laplacian) or 2 (bi-Laplacian).
    """

    def __init__(self, vertices: NDArray[np.float64], faces: NDArray[np.int64], lam: float = DEFAULT_LAMBDA_CM2,
                 order: int = 1) -> None:
        if order not in (1, 2):
            raise ValueError(f"order: expected 1 or 2, got {order}")
        if lam < 0:
            raise ValueError(f"lam: expected >= 0, got {lam}")
        self.lam, self.order = float(lam), order
        self.stiffness, self.mass = laplacian_operators(vertices, faces)
        # vertices no triangle references have zero mass: keep them fixed (identity rows)
        diag = self.mass.diagonal()
        lonely = diag <= 0
        self.mass = sp.diags(np.where(lonely, 1.0, diag)).tocsc()
        if order == 1:
            op = self.stiffness
        else:
            inv_m = sp.diags(1.0 / self.mass.diagonal())
            op = (self.stiffness @ inv_m @ self.stiffness).tocsc()
        self._solve = self._operator = None
        if self.lam > 0:
            system = (self.mass + self.lam * op).tocsc()
            if len(vertices) <= DENSE_MAX_VERTICES:  # the 468 face: one (n, n) product
                # float32: the 468 operator (0.9 MB) then stays in L2 and the product is memory-bound:
                # 32 us against 84 us in float64 and 82 us for the sparse LU; it agrees to 2e-7 cm
                self._operator = np.linalg.solve(system.toarray(), self.mass.toarray()).astype(np.float32)
            else:
                self._solve = splu(system).solve

    def __call__(self, delta: NDArray[np.float64]) -> NDArray[np.float64]:
        """Smoothed copy of a delta (n, 3)."""
        if self._operator is not None:
            return (self._operator @ np.asarray(delta, np.float32)).astype(np.float64)
        if self._solve is None:
            return np.array(delta, np.float64)
        return self._solve(np.ascontiguousarray(self.mass @ delta))

    def energy(self, delta: NDArray[np.float64]) -> float:
        """Dirichlet energy sum_i d_i^T K d_i (cm^2): how rough a delta is."""
        return float(np.einsum("ij,ij->", delta, self.stiffness @ delta))


def inner_lip_pairs() -> NDArray[np.int64]:
    """(p, 2) facing inner-lip vertices (upper, lower) of the 468 face, from the regions' chains.

    The inner-lip loop runs from corner 78 along the upper lip to corner 308 and back along the lower;
    the i-th upper vertex faces the i-th lower one (the corners are shared and excluded).
    """
    loop = load_canonical_face().regions["lips_inner"]
    half = len(loop) // 2  # each chain, corners included: 78 ... 308 | 308 ... 78
    upper = loop[1 : half - 1]
    lower = loop[half + 1 : -1][::-1]
    return np.stack([upper, lower], axis=1)


def closed_gap_limit(neutral: NDArray[np.float64], pairs: NDArray[np.int64],
                     contact_cm: float = LIP_CONTACT_CM) -> NDArray[np.float64]:
    """(p,) cm: a facing inner-lip pair is closed in a frame when its gap there is at most this, its
    gap in ``neutral`` (n, 3) cm plus ``contact_cm`` (the one test of the contact constraint, the
    fit's closed-lip term and the lip-gap metric)."""
    return np.linalg.norm(neutral[pairs[:, 0]] - neutral[pairs[:, 1]], axis=1) + contact_cm


def apply_lip_contact(delta: NDArray[np.float64], raw: NDArray[np.float64], frame: NDArray[np.float64],
                      neutral: NDArray[np.float64], pairs: NDArray[np.int64],
                      contact_cm: float = LIP_CONTACT_CM) -> NDArray[np.float64]:
    """Restore the raw delta's relative displacement at every inner-lip pair closed in ``frame``.

    A pair is closed when its gap in the frame is at most its gap in the neutral plus ``contact_cm``.
    The correction is split equally between the two lips, so the pair's midpoint keeps the processed
    (smoothed) motion.
    """
    if len(pairs) == 0 or pairs.max() >= len(frame):
        return np.array(delta, np.float64)
    out = np.array(delta, np.float64)
    up, lo = pairs[:, 0], pairs[:, 1]
    closed = np.linalg.norm(frame[up] - frame[lo], axis=1) <= closed_gap_limit(neutral, pairs, contact_cm)
    if not closed.any():
        return out
    up, lo = up[closed], lo[closed]
    err = (raw[up] - raw[lo]) - (out[up] - out[lo])
    out[up] += err / 2
    out[lo] -= err / 2
    return out
