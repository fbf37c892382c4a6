"""Metric face geometry: head pose and metric landmarks from image landmarks.

Camera model: a pinhole with the principal point at the image centre and a focal length from the
vertical field of view (default 63 degrees, as MediaPipe's face geometry uses). Camera frame:
OpenGL-style, cm, +x right, +y up, +z toward the viewer (the camera looks down -z).

The Face Mesh network gives each landmark's image position and a relative depth ``z`` in the same
pixel scale as ``x``. At face depth ``d0`` one pixel spans ``d0 / f`` cm, so landmark i lies at depth
``d_i = d0 * (1 + z_i / f)`` and at ``d_i * ((u - cx) / f, -(v - cy) / f, -1)``: every lifted point is
``d0`` times a ray point ``q_i`` that the image alone fixes. A weighted similarity fit of the canonical
face's rigid landmarks to the ``q_i`` therefore gives the rotation, and its scale ``s`` gives the depth
``d0 = 1 / s`` at which the face has its canonical metric size: one closed-form solve, no iteration
over depth. Metric landmarks are ``R^T (d0 q_i - t)``: cm in the face frame, the same size at any
distance. Robustness to expression: the fit is iteratively re-weighted (Tukey's biweight on the
residuals), so an opening jaw or raised brows do not tilt the head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .canonical import NUM_VERTICES, load_canonical_face
from .procrustes import robust_similarity_one, weighted_similarity
from .validation import check_range, check_vertices

#: Landmarks with the 10 iris points after the 468 mesh points.
NUM_WITH_IRIS = 478
#: MediaPipe's default vertical field of view for face geometry (degrees).
DEFAULT_VERTICAL_FOV_DEG = 63.0
#: Tukey biweight cut-off (cm) for residuals of the rigid fit: landmark noise is ~0.05-0.1 cm and
#: expression moves non-rigid points by 0.5-2 cm, so 0.5 cm keeps the first and rejects the second.
ROBUST_CUTOFF_CM = 0.5
#: Re-weighting rounds; the weights settle in two or three.
ROBUST_ITERATIONS = 4
#: The live path stops re-weighting early once no weight moves by more than this (weights are in [0, 1]).
ROBUST_SETTLED = 1e-3


@dataclass
class GeometryResult:
    """Metric geometry for T frames.

    Attributes
    ----------
    metric : (T, 468, 3) float64
        Landmarks in cm in the face frame (+y up, +z toward the viewer); NaN where no face.
    pose : (T, 4, 4) float64
        Face frame -> camera frame, cm; NaN where no face.
    scale : (T,) float64
        Image pixels per cm at the face's depth (``f / d0``); NaN where no face.
    found : (T,) bool
    iris : (T, 10, 3) float64
        The 10 iris points (468-477 of the landmark network: the subject's right iris centre and
        rim, then the left) in cm in the face frame; NaN where no face or when the landmarks have
        no iris points (468-point input).
    """

    metric: NDArray[np.float64]
    pose: NDArray[np.float64]
    scale: NDArray[np.float64]
    found: NDArray[np.bool_]
    iris: NDArray[np.float64] | None = None

    @property
    def rotation(self) -> NDArray[np.float64]:
        return self.pose[:, :3, :3]

    @property
    def translation(self) -> NDArray[np.float64]:
        return self.pose[:, :3, 3]


def focal_from_fov(height: int, vertical_fov_deg: float) -> float:
    """Focal length in pixels for an image ``height`` pixels tall."""
    return (height / 2.0) / math.tan(math.radians(vertical_fov_deg) / 2.0)


class FaceGeometry:
    """Pose and metric landmarks for one camera, with the reference face and weights precomputed.

    Parameters
    ----------
    width, height
        Image size in pixels.
    vertical_fov_deg
        Camera vertical field of view in degrees (ignored if ``focal_px`` is given).
    focal_px
        Focal length in pixels.
    reference
        (468, 3) cm reference shape in the face frame; default the canonical face. Pass the user's own
        neutral (from a capture) to refine.
    rigid_weights
        (468,) weights of the rigid fit; default the canonical face's.
    """

    def __init__(self, width: int, height: int, vertical_fov_deg: float = DEFAULT_VERTICAL_FOV_DEG,
                 focal_px: float | None = None, reference: NDArray[np.floating] | None = None,
                 rigid_weights: NDArray[np.floating] | None = None) -> None:
        self.width = int(check_range("width", width, 1))
        self.height = int(check_range("height", height, 1))
        if focal_px is None:
            focal_px = focal_from_fov(self.height, check_range("vertical_fov_deg", vertical_fov_deg, 1.0, 179.0))
        self.focal = check_range("focal_px", focal_px, 1e-6)
        face = load_canonical_face() if reference is None or rigid_weights is None else None
        self.reference = (face.vertices.copy() if reference is None
                          else check_vertices("reference", reference, NUM_VERTICES))
        w = face.rigid_weights if rigid_weights is None else np.asarray(rigid_weights, np.float64)
        if w.shape != (NUM_VERTICES,) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"rigid_weights: expected ({NUM_VERTICES},) non-negative, not all zero, got {w.shape}")
        self.rigid_weights = w
        self._rigid = np.flatnonzero(w > 0)
        self._ref_rigid = np.ascontiguousarray(self.reference[self._rigid])
        self._w_rigid = np.ascontiguousarray(w[self._rigid])

    def rays(self, landmarks: NDArray[np.floating]) -> NDArray[np.float64]:
        """Ray points ``q`` (T, 468, 3): the lifted landmarks at unit face depth."""
        lm = np.asarray(landmarks, np.float64)
        cx, cy, f = self.width / 2.0, self.height / 2.0, self.focal
        depth = 1.0 + lm[..., 2] / f
        q = np.empty(lm.shape, np.float64)
        q[..., 0] = (lm[..., 0] - cx) / f * depth
        q[..., 1] = -(lm[..., 1] - cy) / f * depth
        q[..., 2] = -depth
        return q

    def solve_sequence(self, landmarks: NDArray[np.floating], robust: bool = True) -> GeometryResult:
        """Pose and metric landmarks for (T, 478, 3), (T, 468, 3), (478, 3) or (468, 3) image landmarks
        (NaN rows = no face). The pose comes from the 468 mesh points; the iris points, when given,
        are carried into the face frame with them."""
        lm = np.asarray(landmarks, np.float64)
        single = lm.ndim == 2
        if single:
            lm = lm[None]
        if lm.ndim != 3 or lm.shape[1:] not in ((NUM_VERTICES, 3), (NUM_WITH_IRIS, 3)):
            raise ValueError(f"landmarks: expected (T, {NUM_WITH_IRIS}, 3) or (T, {NUM_VERTICES}, 3) image pixels, "
                             f"got {lm.shape}")
        t_all = len(lm)
        has_iris = lm.shape[1] == NUM_WITH_IRIS
        found = np.isfinite(lm[:, :NUM_VERTICES]).all(axis=(1, 2))
        metric = np.full((t_all, NUM_VERTICES, 3), np.nan)
        pose = np.full((t_all, 4, 4), np.nan)
        scale = np.full(t_all, np.nan)
        iris = np.full((t_all, NUM_WITH_IRIS - NUM_VERTICES, 3), np.nan)
        if found.any():
            q = self.rays(lm[found])
            if len(q) == 1:  # the live path: one frame, plain matrix products
                s, rot, t = self._fit_one(q[0], robust)
                s, rot, t = np.array([s]), rot[None], t[None]
            else:
                s, rot, t = self._fit_many(q, robust)
            d0 = 1.0 / s
            # metric = R^T (d0 q - d0 t): the landmarks in the face frame, cm
            face = np.einsum("tji,tnj->tni", rot, d0[:, None, None] * (q - t[:, None]))
            metric[found] = face[:, :NUM_VERTICES]
            if has_iris:
                iris[found] = face[:, NUM_VERTICES:]
            p = np.zeros((len(q), 4, 4))
            p[:, :3, :3] = rot
            p[:, :3, 3] = d0[:, None] * t
            p[:, 3, 3] = 1.0
            pose[found] = p
            scale[found] = self.focal * s
        return GeometryResult(metric, pose, scale, found, iris)

    def _fit_many(self, q: NDArray[np.float64], robust: bool):
        idx = self._rigid
        ref = self.reference[idx]
        w0 = self.rigid_weights[idx]
        w = np.broadcast_to(w0, (len(q), len(idx))).copy()
        rounds = ROBUST_ITERATIONS if robust else 1
        for it in range(rounds):
            s, rot, t = weighted_similarity(ref, q[:, idx], w)
            if it == rounds - 1:
                break
            # residuals in cm: the fitted reference vs the lifted landmarks, both at depth 1/s
            pred = s[:, None, None] * np.einsum("tij,nj->tni", rot, ref) + t[:, None]
            r = np.linalg.norm(q[:, idx] - pred, axis=2) / s[:, None]
            w = w0 * (1.0 - np.clip(r / ROBUST_CUTOFF_CM, 0.0, 1.0) ** 2) ** 2
        return s, rot, t

    def _fit_one(self, q: NDArray[np.float64], robust: bool):
        # the live path, compiled (procrustes.robust_similarity_one): the same fits as _fit_many
        s, rot, t = robust_similarity_one(self._ref_rigid, np.ascontiguousarray(q[self._rigid]), self._w_rigid,
                                          ROBUST_CUTOFF_CM, ROBUST_ITERATIONS if robust else 1, ROBUST_SETTLED)
        return s, rot, t

    def project(self, metric: NDArray[np.floating], pose: NDArray[np.floating]) -> NDArray[np.float64]:
        """Inverse of :meth:`solve_sequence` for one frame: (468, 3) cm face frame -> image landmarks.

        ``z`` follows the network's convention: ``(d_i / d0 - 1) * f`` pixels, with ``d0`` the depth
        of the face-frame origin.
        """
        m = check_vertices("metric", metric)
        pose = np.asarray(pose, np.float64)
        cam = m @ pose[:3, :3].T + pose[:3, 3]
        d = -cam[:, 2]
        d0 = -pose[2, 3]
        f, cx, cy = self.focal, self.width / 2.0, self.height / 2.0
        return np.stack([cam[:, 0] / d * f + cx, -cam[:, 1] / d * f + cy, (d / d0 - 1.0) * f], axis=1)


def metric_landmarks(landmarks: NDArray[np.floating], width: int, height: int,
                     vertical_fov_deg: float = DEFAULT_VERTICAL_FOV_DEG) -> GeometryResult:
    """One-call form of :class:`FaceGeometry` for (T, 468, 3) image landmarks."""
    return FaceGeometry(width, height, vertical_fov_deg).solve_sequence(landmarks)
