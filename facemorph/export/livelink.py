"""Live Link Face CSV: Epic's 63 columns (timecode, count, 52 ARKit blendshapes, head and eyes).

Written when the shapes carry ARKit names: a capture with the ARKit rig (the default), or a session
retargeted onto an ARKit rig such as ICT-FaceKit. ``TongueOut``, which the rig has no shape for (no
landmark sees the tongue), is the landmark network's own tongue-out score. Names match
case-insensitively, with ``_L``/``_R`` accepted for ``Left``/``Right``;
where a rig splits an ARKit shape in two (ICT's ``browInnerUp_L``/``_R``, ``cheekPuff_L``/``_R``)
the halves are averaged. Head yaw, pitch and roll are radians; the eye columns are each eye's gaze
(yaw, pitch in radians in the face frame, roll 0; facemorph.gaze), 0 when the session has none.
"""

from __future__ import annotations

import csv as _csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..files import atomic_write
from ..names import name_matrix
from .animation import hold_gaps, pose_tracks

ARKIT_52 = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)
EXTRA = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
         "RightEyePitch", "RightEyeRoll")
HEADER = ("Timecode", "BlendShapeCount", *ARKIT_52, *EXTRA)
#: Fewer matching names than this and the shapes are not an ARKit rig.
MIN_MATCHES = 10


def arkit_columns(names: list[str]) -> dict[int, list[int]]:
    """ARKit column index -> the shape indices that drive it (averaged; facemorph.names)."""
    a = name_matrix(list(names), list(ARKIT_52))
    return {j: np.flatnonzero(a[j]).tolist() for j in range(len(ARKIT_52)) if a[j].any()}


def livelink_values(session) -> np.ndarray:
    """(T, 52) the session's ARKit channels in Live Link Face's order (:data:`ARKIT_52`), NaN where
    there is no face: each channel the mean of the shapes that carry its name; ``TongueOut``, which
    no rig shape carries, the landmark network's tongue-out score when the session has it.
    ``ValueError`` when the shapes are not ARKit-named."""
    columns = arkit_columns(session.model.names)
    if len(columns) < MIN_MATCHES:
        raise ValueError(f"shapes: only {len(columns)} of the 52 ARKit names found in the model; Live Link "
                         "Face CSV needs ARKit-named shapes (capture with the ARKit rig, or retarget onto an "
                         "ARKit rig first)")
    out = np.nan_to_num(np.asarray(session.weights, np.float64)) @ name_matrix(session.model.names, list(ARKIT_52)).T
    tongue = ARKIT_52.index("TongueOut")
    if tongue not in columns and getattr(session, "tongue_out", None) is not None:
        out[:, tongue] = np.nan_to_num(np.asarray(session.tongue_out, np.float64))
    out[~np.asarray(session.found, bool)] = np.nan
    return out


def write_livelink_csv(path: str | Path, session, fps: float | None = None) -> Path:
    """Write the session as a Live Link Face CSV; ``ValueError`` when the shapes are not ARKit-named."""
    values = np.clip(hold_gaps(livelink_values(session)), 0.0, 1.0)
    quat, _ = pose_tracks(session.pose)
    ypr = Rotation.from_quat(quat).as_euler("YXZ")  # yaw about +y, pitch about +x, roll about +z
    eyes = eye_columns(session)
    if fps is None:
        dt = np.diff(session.timestamps)
        fps = float(1.0 / np.median(dt)) if len(dt) else 30.0
    path = Path(path)
    with atomic_write(path, "w") as fh:
        out = _csv.writer(fh, lineterminator="\n")
        out.writerow(HEADER)
        for i in range(session.n_frames):
            t = float(session.timestamps[i] - session.timestamps[0])
            frame = t * fps
            hh, mm, ss = int(t // 3600), int(t % 3600 // 60), int(t % 60)
            code = f"{hh:02d}:{mm:02d}:{ss:02d}:{int(frame % fps):02d}.{round((frame % 1) * 1000) % 1000:03d}"
            out.writerow([code, 61, *(f"{v:.6f}" for v in values[i]), *(f"{a:.6f}" for a in ypr[i]),
                          *(f"{a:.6f}" for a in eyes[i])])
    return path


def eye_columns(session) -> np.ndarray:
    """(T, 6): LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, ... in radians (gaps held; zeros
    without gaze). The same rotations as the head's columns: yaw about +y, pitch about +x."""
    from .animation import hold_gaps

    out = np.zeros((session.n_frames, 6))
    gaze = getattr(session, "gaze", None)
    if gaze is not None and np.isfinite(gaze).any():
        g = hold_gaps(gaze)
        out[:, [0, 1]] = g[:, 0]
        out[:, [3, 4]] = g[:, 1]
    return out
