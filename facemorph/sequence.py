"""Mesh sequences on disk: ``SEQ.npz`` with ``frames`` (T, n, 3) cm, ``faces`` (m, 3), optional ``neutral``.

The output of ``facemorph landmarks INPUT --metric`` is one too: its ``metric`` (T, 468, 3) cm in the
face frame are the frames, on the canonical face's triangles, and its NaN rows are the frames without
a face (gaps, by that file's own convention).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .files import load_npz, save_npz
from .validation import check_faces, check_vertices


@dataclass
class MeshSequence:
    """``frames`` (T, n, 3) float64 cm (all-NaN frames are gaps), ``faces`` (m, 3) int64, ``neutral`` or None."""

    frames: NDArray[np.float64]
    faces: NDArray[np.int64]
    neutral: NDArray[np.float64] | None = None

    def save(self, path: str | Path) -> Path:
        arrays = {"frames": self.frames, "faces": self.faces}
        if self.neutral is not None:
            arrays["neutral"] = self.neutral
        return save_npz(path, arrays)


def load_sequence(path: str | Path, allow_gaps: bool = False) -> MeshSequence:
    """Read and validate a mesh sequence; ``ValueError`` naming the file and the problem.

    Frames with some NaN coordinates are always refused; whole-NaN frames (no face) only pass with
    ``allow_gaps`` (always, in a landmarks file: see the module doc).
    """
    data = load_npz(path)
    if "frames" not in data and "landmarks" in data:  # facemorph landmarks' file
        if "metric" not in data:
            raise ValueError(f"{path}: landmarks in image pixels, no mesh sequence; write them with "
                             "`facemorph landmarks INPUT --metric` (cm in the face frame), or capture the clip")
        from .canonical import load_canonical_face

        data = {"frames": data["metric"], "faces": load_canonical_face().faces}
        allow_gaps = True
    if "frames" not in data or "faces" not in data:
        raise ValueError(f"{path}: expected arrays 'frames' (T, n, 3) and 'faces' (m, 3), got {sorted(data)}")
    frames = np.asarray(data["frames"])
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"{path}: frames: expected shape (T, n, 3), got {frames.shape}")
    if not np.issubdtype(frames.dtype, np.floating):
        raise ValueError(f"{path}: frames: expected floating-point cm, got {frames.dtype}")
    if len(frames) == 0 or frames.shape[1] == 0:
        raise ValueError(f"{path}: frames: the sequence is empty ({frames.shape})")
    frames = frames.astype(np.float64)
    n = frames.shape[1]
    finite = np.isfinite(frames)
    whole = ~finite.any(axis=(1, 2))
    partial = ~finite.all(axis=(1, 2)) & ~whole
    if partial.any():
        raise ValueError(f"{path}: frames: {int(partial.sum())} frames have NaN or inf coordinates "
                         f"(first at frame {int(np.argmax(partial))})")
    if whole.any() and not allow_gaps:
        raise ValueError(f"{path}: frames: {int(whole.sum())} frames are all NaN (first at frame "
                         f"{int(np.argmax(whole))}); pass --gaps to treat them as frames without a face")
    if whole.all():
        raise ValueError(f"{path}: frames: every frame is NaN")
    try:
        faces = check_faces("faces", data["faces"], n)
        neutral = check_vertices("neutral", data["neutral"], n) if "neutral" in data else None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return MeshSequence(frames, faces, neutral)
