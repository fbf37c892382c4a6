"""Gaze: each eye's rotation from its iris centre and an eyeball centre, in metric geometry.

Model. Each eye is a ball that turns about its centre ``e`` (cm, face frame); the iris centre lies
``IRIS_ROTATION_RADIUS_CM`` in front of it along the gaze. The eyeball centres are found once per
take from the neutral frames, where the subject is taken to look at the camera: ``e = p - r g0``
with ``p`` the iris centre and ``g0`` the unit vector from the eye toward the camera, both in the face
frame. Per frame, the iris's offset from ``e`` across the face (x, y) gives the gaze direction; its
depth component comes from the ball (``sqrt(r^2 - dx^2 - dy^2)``), not from the network's noisier z.

Conventions. Angles are radians in the face frame (+x the subject's left, +y up, +z toward the
viewer). ``yaw`` is a right-handed rotation about +y and ``pitch`` about +x, applied as
``R_y(yaw) R_x(pitch)`` to the rest gaze +z: yaw > 0 turns the gaze toward the subject's left,
pitch > 0 turns it down (the glTF eye nodes and the head pose use the same rotations). Arrays of
gaze are (T, 2, 2): eye (``EYES``: the subject's left, then right) by (yaw, pitch); NaN where there
is no face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: The eye axis of gaze arrays: the subject's left eye, then the right (Live Link Face's order).
EYES = ("left", "right")
#: Distance from the eyeball's centre of rotation to the iris centre (cm). An adult eyeball has a
#: radius of about 1.2 cm and the iris (radius 0.585 cm) sits on it, so the iris plane lies
#: sqrt(1.2^2 - 0.585^2) = 1.05 cm in front of the centre.
IRIS_ROTATION_RADIUS_CM = 1.05
#: Rows of the (10, 3) iris block of each eye: centre and four rim points (468-472 the subject's right
#: iris, 473-477 the left).
IRIS_ROWS = {"left": slice(5, 10), "right": slice(0, 5)}


@dataclass(frozen=True)
class EyeModel:
    """The eyeball centres of one person.

    Attributes
    ----------
    centres : (2, 3) float64
        Eyeball centres (cm, face frame), in :data:`EYES` order.
    radius_cm : float
        Eyeball centre to iris centre.
    """

    centres: NDArray[np.float64]
    radius_cm: float = IRIS_ROTATION_RADIUS_CM


def iris_centres(iris: NDArray[np.floating]) -> NDArray[np.float64]:
    """(..., 2, 3) iris centres in :data:`EYES` order from (..., 10, 3) iris points: the mean of each
    eye's centre and rim points (the rim is symmetric about the centre, so the mean is the centre
    with a fifth of the noise)."""
    p = np.asarray(iris, np.float64)
    if p.shape[-2:] != (10, 3):
        raise ValueError(f"iris: expected (..., 10, 3) points, got {p.shape}")
    return np.stack([p[..., IRIS_ROWS[e], :].mean(axis=-2) for e in EYES], axis=-2)


def toward_camera(pose: NDArray[np.floating], points: NDArray[np.floating]) -> NDArray[np.float64]:
    """Unit vectors (T, 2, 3) in the face frame from each eye point (T, 2, 3) to the camera.

    ``pose`` (T, 4, 4) is face frame -> camera frame (cm); the camera sits at its frame's origin.
    """
    pose = np.asarray(pose, np.float64)
    rot, t = pose[:, :3, :3], pose[:, :3, 3]
    camera = -np.einsum("tji,tj->ti", rot, t)  # R^T (0 - t)
    v = camera[:, None, :] - np.asarray(points, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def calibrate_eyes(iris: NDArray[np.floating], pose: NDArray[np.floating],
                   radius_cm: float = IRIS_ROTATION_RADIUS_CM) -> EyeModel:
    """Eyeball centres from frames where the subject looks at the camera (the neutral frames).

    Parameters
    ----------
    iris : (T, 10, 3) float
        Iris points, cm, face frame (:attr:`facemorph.geometry.GeometryResult.iris`).
    pose : (T, 4, 4) float
        Face frame -> camera frame, cm.
    """
    p = iris_centres(iris)
    pose = np.asarray(pose, np.float64)
    if pose.shape != (len(p), 4, 4):
        raise ValueError(f"pose: expected ({len(p)}, 4, 4), got {pose.shape}")
    if not radius_cm > 0:
        raise ValueError(f"radius_cm: expected > 0 cm, got {radius_cm}")
    ok = np.isfinite(p).all(axis=(1, 2)) & np.isfinite(pose).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("iris: no frame with iris points to calibrate the eyes from")
    centres = p[ok] - radius_cm * toward_camera(pose[ok], p[ok])
    return EyeModel(np.median(centres, axis=0), float(radius_cm))


def gaze_angles(iris: NDArray[np.floating], eyes: EyeModel) -> NDArray[np.float64]:
    """(T, 2, 2) gaze (yaw, pitch) in radians per eye for (T, 10, 3) iris points (or (2, 2) for one
    frame of (10, 3)); NaN where the iris is NaN."""
    p = iris_centres(iris)
    single = p.ndim == 2
    d = (p[None] if single else p) - eyes.centres
    r = eyes.radius_cm
    # the offset across the face, kept on the ball; depth from the ball, not from the network
    dx = np.clip(d[..., 0] / r, -1.0, 1.0)
    dy = np.clip(d[..., 1] / r, -1.0, 1.0)
    norm = np.hypot(dx, dy)
    scale = np.where(norm > 1.0, 1.0 / np.maximum(norm, 1e-12), 1.0)
    gx, gy = dx * scale, dy * scale
    gz = np.sqrt(np.maximum(1.0 - gx**2 - gy**2, 0.0))
    out = direction_angles(np.stack([gx, gy, gz], axis=-1))
    return out[0] if single else out


def direction_angles(direction: NDArray[np.floating]) -> NDArray[np.float64]:
    """(..., 2) (yaw, pitch) in radians of unit gaze directions (..., 3) in the face frame: the
    inverse of ``gaze_rotation(yaw, pitch) @ (0, 0, 1)``."""
    g = np.asarray(direction, np.float64)
    if g.shape[-1:] != (3,):
        raise ValueError(f"direction: expected (..., 3) unit vectors, got {g.shape}")
    return np.stack([np.arctan2(g[..., 0], g[..., 2]), -np.arcsin(np.clip(g[..., 1], -1.0, 1.0))], axis=-1)


def gaze_rotation(yaw: NDArray[np.floating], pitch: NDArray[np.floating]) -> NDArray[np.float64]:
    """(..., 3, 3) rotation matrices ``R_y(yaw) R_x(pitch)`` for the eye nodes (radians)."""
    yaw, pitch = np.asarray(yaw, np.float64), np.asarray(pitch, np.float64)
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    zero, one = np.zeros_like(yaw), np.ones_like(yaw)
    ry = np.stack([np.stack([cy, zero, sy], -1), np.stack([zero, one, zero], -1), np.stack([-sy, zero, cy], -1)], -2)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cp, -sp], -1), np.stack([zero, sp, cp], -1)], -2)
    return ry @ rx


#: Iris radius (cm) of the synthetic eye: the adult mean, 11.7 mm across (MediaPipe Iris's constant).
IRIS_RADIUS_CM = 0.585


def iris_points_for_gaze(eyes: EyeModel, gaze: NDArray[np.floating],
                         iris_radius_cm: float = IRIS_RADIUS_CM) -> NDArray[np.float64]:
    """The inverse, for synthetic faces and tests: (T, 10, 3) iris points (centre then four rim points
    per eye, in the network's order: right eye rows 0-4, left eye rows 5-9) for (T, 2, 2) gaze."""
    g = np.asarray(gaze, np.float64)
    if g.ndim != 3 or g.shape[1:] != (2, 2):
        raise ValueError(f"gaze: expected (T, 2, 2) yaw and pitch per eye, got {g.shape}")
    rot = gaze_rotation(g[..., 0], g[..., 1])  # (T, 2, 3, 3)
    # rim points at rest in MediaPipe's order for an upright, unmirrored face: the image-right edge
    # (the subject's left, +x), the top (+y), the image-left edge (-x), the bottom (-y)
    rim = iris_radius_cm * np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    local = np.vstack([np.zeros(3), rim]) + np.array([0.0, 0.0, eyes.radius_cm])
    pts = np.einsum("teij,kj->teki", rot, local) + eyes.centres[None, :, None, :]  # (T, 2, 5, 3)
    out = np.empty((len(g), 10, 3))
    for e, name in enumerate(EYES):
        out[:, IRIS_ROWS[name]] = pts[:, e]
    return out


#: Gaze angles at which ARKit's eyeLook weights reach 1 (radians, from the rest gaze): fitted once to
#: MediaPipe FaceLandmarker's scores on the shared clips (out 33, in 46, up 33, down 28 degrees) and
#: rounded to one horizontal and one vertical value.
EYE_LOOK_FULL_YAW = np.radians(35.0)
EYE_LOOK_FULL_PITCH = np.radians(30.0)
#: The eyeLook names of each eye, in facemorph.gaze's eye order.
EYE_LOOK_NAMES = tuple(f"eyeLook{d}{side}" for side in ("Left", "Right") for d in ("Out", "In", "Up", "Down"))


def eye_look(gaze: NDArray[np.floating], rest: NDArray[np.floating]) -> dict[str, float]:
    """ARKit's eight eyeLook weights in [0, 1] from one frame's gaze (2, 2) radians, relative to the
    ``rest`` gaze (2, 2) (the neutral's, looking at the camera): for each eye, ``Out`` is a turn
    toward its own side (the left eye's +x, the right eye's -x), ``In`` toward the nose, ``Up`` and
    ``Down`` the pitch; full at :data:`EYE_LOOK_FULL_YAW` and :data:`EYE_LOOK_FULL_PITCH`. NaN gaze
    gives an empty reading."""
    g = np.asarray(gaze, np.float64) - np.asarray(rest, np.float64)
    if g.shape != (2, 2) or not np.isfinite(g).all():
        return {}
    out: dict[str, float] = {}
    for e, side in enumerate(("Left", "Right")):
        outward = g[e, 0] if side == "Left" else -g[e, 0]
        values = {"Out": outward / EYE_LOOK_FULL_YAW, "In": -outward / EYE_LOOK_FULL_YAW,
                  "Up": -g[e, 1] / EYE_LOOK_FULL_PITCH, "Down": g[e, 1] / EYE_LOOK_FULL_PITCH}
        for d, v in values.items():
            out[f"eyeLook{d}{side}"] = float(np.clip(v, 0.0, 1.0))
    return out
