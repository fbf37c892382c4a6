"""Drawing landmarks over frames, for previews (``--preview``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray


def mesh_edges(faces: NDArray[np.int64]) -> NDArray[np.int64]:
    """Unique undirected edges (e, 2) of a triangle list."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def draw_landmarks(image: NDArray[np.uint8], landmarks: NDArray[np.floating],
                   edges: NDArray[np.int64] | None = None, colour=(0, 255, 128)) -> NDArray[np.uint8]:
    """A copy of the RGB image with the mesh (edges, else points) drawn; unchanged when NaN."""
    import cv2

    out = image.copy()
    if not np.all(np.isfinite(landmarks[:, :2])):
        return out
    # cv2 pixel centres are integers; ours are at +0.5. 4 fractional bits for sub-pixel lines.
    pts = np.round((landmarks[:, :2] - 0.5) * 16).astype(np.int32)
    if edges is not None and len(edges):
        lines = pts[edges]
        cv2.polylines(out, list(lines), False, colour, 1, cv2.LINE_AA, shift=4)
    else:
        for p in pts:
            cv2.circle(out, (int(p[0]), int(p[1])), 16, colour, -1, cv2.LINE_AA, shift=4)
    return out


def draw_eyes(image: NDArray[np.uint8], landmarks: NDArray[np.floating], gaze: NDArray[np.floating] | None = None,
              colour=(255, 200, 0)) -> NDArray[np.uint8]:
    """Draw each iris (its circle, from the 478 landmarks' iris points, in place) and, with ``gaze``
    (2, 2) yaw and pitch in radians (facemorph.gaze), an arrow of the gaze: the face-frame direction
    laid on the image along the eye line (263 - 33) and its perpendicular, one eye width long."""
    import cv2

    from .gaze import EYES, IRIS_ROWS, gaze_rotation

    lm = np.asarray(landmarks, np.float64)
    if lm.shape[0] < 478 or not np.isfinite(lm[468:, :2]).all():
        return image
    ex = lm[263, :2] - lm[33, :2]
    length = float(np.linalg.norm(ex))
    if length <= 0:
        return image
    ex /= length
    up = np.array([ex[1], -ex[0]])  # the face's +y on the image (image y grows downward)
    for e, side in enumerate(EYES):
        pts = lm[468:][IRIS_ROWS[side], :2]
        c = pts[0]
        r = float(np.linalg.norm(pts[1:] - c, axis=1).mean())
        cv2.circle(image, tuple(np.round((c - 0.5) * 16).astype(int)), round(r * 16), colour, 1, cv2.LINE_AA, 4)
        if gaze is not None and np.isfinite(gaze[e]).all():
            d = gaze_rotation(gaze[e, 0], gaze[e, 1])[:, 2]
            tip = c + 0.45 * length * (d[0] * ex + d[1] * up)
            cv2.arrowedLine(image, tuple(np.round((c - 0.5) * 16).astype(int)),
                            tuple(np.round((tip - 0.5) * 16).astype(int)), colour, 1, cv2.LINE_AA, 4, 0.25)
    return image


class VideoWriter:
    """An mp4 writer for RGB frames (OpenCV's mp4v codec, which every build has)."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]) -> None:
        import cv2

        self.path = Path(path)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps or 30.0), size)
        if not self._writer.isOpened():
            raise ValueError(f"{self.path}: cannot write video here")

    def write(self, rgb: NDArray[np.uint8]) -> None:
        import cv2

        self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        self._writer.release()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
