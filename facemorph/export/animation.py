"""Per-frame animation tracks ready for export: gaps filled, weights >= 0, pose split."""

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
    """(T, k) weights with gaps held and negatives clamped to 0. Not clamped at 1: a finished model's
    generated shapes may go past their extreme (its overdrive, ``GenerationSettings.overdrive``), and
    glTF and USD weights have no upper bound; ARKit-named streams (Live Link, VMC) clamp at 1."""
    return np.maximum(hold_gaps(weights), 0.0)


def gaze_quaternions(gaze: NDArray[np.floating]) -> NDArray[np.float64]:
    """(2, T, 4) unit quaternions (x, y, z, w; sign-continuous) of each eye's rotation ``R_y(yaw)
    R_x(pitch)`` (facemorph.gaze) from (T, 2, 2) gaze in radians; gaps held, none at all -> identity."""
    from ..gaze import gaze_rotation

    g = hold_gaps(gaze)
    if not np.isfinite(g).all():
        g = np.zeros_like(g)
    return np.stack([continuous_quaternions(Rotation.from_matrix(gaze_rotation(g[:, e, 0], g[:, e, 1])).as_quat())
                     for e in range(g.shape[1])])


def resample_times(times: NDArray[np.floating], fps: float) -> NDArray[np.float64]:
    """Sample times (T',) s at ``fps`` from the first timestamp to the last: the take keeps its duration."""
    t = np.asarray(times, np.float64)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected > 0 frames/s, got {fps}")
    if len(t) < 2:
        return t.copy()
    return t[0] + np.arange(int(np.floor((t[-1] - t[0]) * fps + 1e-9)) + 1) / fps


def resample_track(times: NDArray[np.floating], values: NDArray[np.floating],
                   new_times: NDArray[np.floating]) -> NDArray[np.float64]:
    """Linear interpolation of a per-frame track (T, ...) at ``new_times``, its gaps held first
    (:func:`hold_gaps`), so a gap never blends toward NaN or zero."""
    v = hold_gaps(values)
    flat = v.reshape(len(v), -1)
    out = np.stack([np.interp(new_times, times, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape(len(new_times), *v.shape[1:])


def resample_pose(times: NDArray[np.floating], pose: NDArray[np.floating],
                  new_times: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T', 4, 4) poses at ``new_times``: rotations by slerp, translations linearly, gaps held."""
    from scipy.spatial.transform import Slerp

    quat, trans = pose_tracks(pose)
    t = np.asarray(times, np.float64)
    out = np.tile(np.eye(4), (len(new_times), 1, 1))
    if len(t) < 2:
        out[:, :3, :3] = Rotation.from_quat(quat[:1]).as_matrix()
        out[:, :3, 3] = trans[:1]
        return out
    clamped = np.clip(new_times, t[0], t[-1])
    out[:, :3, :3] = Slerp(t, Rotation.from_quat(quat))(clamped).as_matrix()
    out[:, :3, 3] = resample_track(t, trans, clamped)
    return out


def resampled_session(session, fps: float):
    """A copy of ``session`` sampled at ``fps`` over the same duration: weights, fit errors, the
    tongue score and the gaze by linear interpolation, the pose by slerp, gaps held (a frame counts
    as found when the nearest captured frame is). What is kept per captured frame only (landmarks,
    metric landmarks, MediaPipe's scores) is left out."""
    from dataclasses import replace

    t = np.asarray(session.timestamps, np.float64)
    new_t = resample_times(t, fps)
    nearest = np.clip(np.searchsorted(t, new_t), 0, max(len(t) - 1, 0))
    prev = np.clip(nearest - 1, 0, None)
    nearest = np.where(np.abs(t[prev] - new_t) < np.abs(t[nearest] - new_t), prev, nearest)
    found = np.asarray(session.found, bool)[nearest]

    def track(values):
        return None if values is None else resample_track(t, values, new_t)

    weights = np.maximum(track(session.weights), 0.0).astype(np.float32)  # NaN stays NaN
    weights[~found] = np.nan
    return replace(session, timestamps=new_t, found=found, weights=weights, pose=resample_pose(t, session.pose, new_t),
                   rms_mm=track(session.rms_mm), max_mm=track(session.max_mm), sse_cm2=track(session.sse_cm2),
                   group_rms_mm=track(session.group_rms_mm), signal_mm=None, arkit=None,
                   tongue_out=None if session.tongue_out is None else track(session.tongue_out).astype(np.float32),
                   gaze=None if session.gaze is None else track(session.gaze).astype(np.float32),
                   landmarks=None, metric=None,
                   added_at=np.zeros(0, np.int64), neutral_frames=np.zeros(0, np.int64))
