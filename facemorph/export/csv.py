"""CSV export: one row per frame, the timestamp, every weight by name, head rotation and translation."""

from __future__ import annotations

import csv as _csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..files import atomic_write
from .animation import hold_gaps, pose_tracks, weight_track

GAZE_COLUMNS = ("gaze_left_yaw_rad", "gaze_left_pitch_rad", "gaze_right_yaw_rad", "gaze_right_pitch_rad")


def write_csv(path: str | Path, session) -> Path:
    """Columns: ``time_s``, ``face_found``, one per shape (weights >= 0, past 1 where the fit
    overdrives; gaps held), then
    ``head_rx_deg, head_ry_deg, head_rz_deg`` (XYZ Euler, degrees) and ``head_tx_cm, head_ty_cm,
    head_tz_cm`` (face frame -> camera frame), and when the session has gaze ``gaze_left_yaw_rad,
    gaze_left_pitch_rad, gaze_right_yaw_rad, gaze_right_pitch_rad`` (facemorph.gaze; gaps held)."""
    weights = weight_track(session.weights) if session.model.n_shapes else np.zeros((session.n_frames, 0))
    quat, trans = pose_tracks(session.pose)
    euler = Rotation.from_quat(quat).as_euler("xyz", degrees=True)
    gaze = getattr(session, "gaze", None)
    has_gaze = gaze is not None and np.isfinite(gaze).any()
    gaze_cols = hold_gaps(gaze).reshape(session.n_frames, 4) if has_gaze else np.zeros((session.n_frames, 0))
    path = Path(path)
    with atomic_write(path, "w") as fh:
        w = _csv.writer(fh, lineterminator="\n")
        w.writerow(["time_s", "face_found", *session.model.names, "head_rx_deg", "head_ry_deg", "head_rz_deg",
                    "head_tx_cm", "head_ty_cm", "head_tz_cm", *(GAZE_COLUMNS if has_gaze else ())])
        for i in range(session.n_frames):
            w.writerow([f"{session.timestamps[i]:.6f}", int(session.found[i]), *(f"{x:.6f}" for x in weights[i]),
                        *(f"{x:.4f}" for x in euler[i]), *(f"{x:.4f}" for x in trans[i]),
                        *(f"{x:.5f}" for x in gaze_cols[i])])
    return path
