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
