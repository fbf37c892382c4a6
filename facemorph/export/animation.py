"""Per-frame animation tracks ready for export: gaps filled, weights in [0, 1], pose split."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation


def hold_gaps(values: NDArray[np.floating]) -> NDArray[np.float64]:
    """Fill rows with NaN by holding the last valid row (leading gaps take the first valid row).

    Frames without a face are held, never zeroed: a zero weight would snap the character to neutral.
    """
    v = np.array(values, np.float64)
    ok = np.isfinite(v.reshape(len(v), -1)).all(axis=1)
    if not ok.any():
        return np.zeros_like(v)
    idx = np.where(ok, np.arange(len(v)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(ok))
    return v[idx]


def pose_tracks(pose: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(T, 4) unit quaternions (x, y, z, w; sign-continuous) and (T, 3) translations (cm) from (T, 4, 4)."""
    p = hold_gaps(pose)
    if not np.isfinite(p).all():
        p = np.broadcast_to(np.eye(4), p.shape).copy()
    return continuous_quaternions(Rotation.from_matrix(p[:, :3, :3]).as_quat()), p[:, :3, 3].copy()


def continuous_quaternions(quat: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T, 4) quaternions flipped where needed so consecutive ones share a hemisphere (interpolation
    then takes the short way)."""
    quat = np.array(quat, np.float64)
    for i in range(1, len(quat)):
        if quat[i] @ quat[i - 1] < 0:
            quat[i] = -quat[i]
    return quat


def weight_track(weights: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T, k) weights with gaps held and values clamped to [0, 1]."""
    return np.clip(hold_gaps(weights), 0.0, 1.0)


def gaze_quaternions(gaze: NDArray[np.floating]) -> NDArray[np.float64]:
    """(2, T, 4) unit quaternions (x, y, z, w; sign-continuous) of each eye's rotation ``R_y(yaw)
    R_x(pitch)`` (facemorph.gaze) from (T, 2, 2) gaze in radians; gaps held, none at all -> identity."""
    from ..gaze import gaze_rotation

    g = hold_gaps(gaze)
    if not np.isfinite(g).all():
        g = np.zeros_like(g)
    return np.stack([continuous_quaternions(Rotation.from_matrix(gaze_rotation(g[:, e, 0], g[:, e, 1])).as_quat())
                     for e in range(g.shape[1])])
