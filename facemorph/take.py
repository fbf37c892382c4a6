"""The per-frame record of a take while it is captured: fixed-size column blocks, and a spill file.

:class:`TakeRows` holds the session's per-frame columns in blocks of ``BLOCK`` rows: numpy columns,
never copied or freed while capturing, so memory grows by exactly the rows written (a doubling array's
freed copies would stay in the allocator's heap, and lists of small arrays cost five times as much).
About ``8 + 1 + 4 k + 128 + 32 + 8 g + 4 * 57`` bytes a frame: an hour at 30 fps with 60 shapes is
~70 MB. The weights and group-error columns widen as the model grows: a block made before a shape
existed has no column for it (read back as NaN).

:class:`FrameStore` keeps every frame's metric landmarks in a temporary file for the final refit, so
an hour's take (~600 MB) never sits in memory.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .landmarks.arkit import ARKIT_NAMES

#: Fixed-width columns: name -> (per-row shape, dtype). NaN-filled; ``found``/``fitted`` are False.
FIXED_COLUMNS: dict[str, tuple[tuple[int, ...], type]] = {
    "timestamps": ((), np.float64),
    "rms_mm": ((), np.float64),
    "max_mm": ((), np.float64),
    "sse_cm2": ((), np.float64),
    "signal_mm": ((), np.float64),
    "found": ((), np.bool_),
    "fitted": ((), np.bool_),
    "pose": ((4, 4), np.float64),
    "arkit": ((len(ARKIT_NAMES),), np.float32),
    "tongue_out": ((), np.float32),
    "gaze": ((2, 2), np.float32),
}
#: Columns whose width follows the model: shapes (k) and vertex groups (g).
GROWING_COLUMNS: dict[str, type] = {"weights": np.float32, "group_rms_mm": np.float64}


class TakeRows:
    """The per-frame results of a take (see the module doc). ``fitted`` marks rows with a fit (the
    others have no face, or wait for the neutral)."""

    BLOCK = 4096

    def __init__(self) -> None:
        self.n = 0
        self._blocks: list[dict[str, NDArray]] = []

    def __len__(self) -> int:
        return self.n

    def _new_block(self, k: int, g: int) -> dict[str, NDArray]:
        b = self.BLOCK
        block: dict[str, NDArray] = {}
        for key, (shape, dtype) in FIXED_COLUMNS.items():
            block[key] = np.zeros((b, *shape), dtype) if dtype is np.bool_ else np.full((b, *shape), np.nan, dtype)
        block["weights"] = np.full((b, k), np.nan, GROWING_COLUMNS["weights"])
        block["group_rms_mm"] = np.full((b, g), np.nan, GROWING_COLUMNS["group_rms_mm"])
        return block

    def _slot(self, row: int) -> tuple[dict[str, NDArray], int]:
        return self._blocks[row // self.BLOCK], row % self.BLOCK

    @staticmethod
    def _widen(block: dict[str, NDArray], key: str, width: int) -> NDArray:
        col = block[key]
        if col.shape[1] < width:
            wide = np.full((len(col), width), np.nan, col.dtype)
            wide[:, : col.shape[1]] = col
            block[key] = col = wide
        return col

    def append(self, t: float, found: bool) -> int:
        """A new row at time ``t`` (s); returns its index."""
        if self.n == len(self._blocks) * self.BLOCK:
            last = self._blocks[-1] if self._blocks else None
            k = last["weights"].shape[1] if last else 0
            g = last["group_rms_mm"].shape[1] if last else 1
            self._blocks.append(self._new_block(k, g))
        block, i = self._slot(self.n)
        block["timestamps"][i] = t
        block["found"][i] = found
        self.n += 1
        return self.n - 1

    def set_fit(self, row: int, res, pose: NDArray[np.float64]) -> None:
        """A :class:`~facemorph.blendshapes.solver.FitResult` and its head pose for ``row``."""
        block, i = self._slot(row)
        w, g = np.asarray(res.weights), np.asarray(res.group_rms_mm)
        col = self._widen(block, "weights", len(w))
        col[i] = np.nan
        col[i, : len(w)] = w
        col = self._widen(block, "group_rms_mm", len(g))
        col[i] = np.nan
        col[i, : len(g)] = g
        block["pose"][i] = pose
        block["rms_mm"][i], block["max_mm"][i], block["sse_cm2"][i] = res.rms_mm, res.max_mm, res.sse_cm2
        block["fitted"][i] = True

    def set(self, key: str, row: int, value) -> None:
        block, i = self._slot(row)
        block[key][i] = value

    def get(self, key: str, row):
        """One row's value, or several rows' (an index array)."""
        rows = np.asarray(row)
        if rows.ndim == 0:
            block, i = self._slot(int(rows))
            return block[key][i]
        return self[key][rows]

    def last(self, key: str):
        return self.get(key, self.n - 1)

    def __getitem__(self, key: str) -> NDArray:
        """The whole column for the filled rows (a new array; NaN where a block lacks a column)."""
        if not self._blocks:
            return self._new_block(0, 1)[key][:0].copy()
        parts = [b[key] for b in self._blocks]
        if key in GROWING_COLUMNS:
            width = max(p.shape[1] for p in parts)
            parts = [p if p.shape[1] == width else np.pad(p, ((0, 0), (0, width - p.shape[1])),
                                                          constant_values=np.nan) for p in parts]
        return np.concatenate(parts)[: self.n]

    def load(self, s) -> None:
        """Start from a saved :class:`~facemorph.session.Session`'s rows (resume)."""
        k = s.model.n_shapes
        fitted = s.found & np.isfinite(s.weights).all(axis=1) if k else s.found.copy()
        for row in range(s.n_frames):
            self.append(float(s.timestamps[row]), bool(s.found[row]))
        for start in range(0, s.n_frames, self.BLOCK):
            block = self._blocks[start // self.BLOCK]
            sl = slice(start, min(start + self.BLOCK, s.n_frames))
            n = sl.stop - sl.start
            self._widen(block, "weights", k)[:n, :k] = s.weights[sl]
            g = s.group_rms_mm.shape[1]
            self._widen(block, "group_rms_mm", g)[:n, :g] = s.group_rms_mm[sl]
            block["pose"][:n] = s.pose[sl]
            block["fitted"][:n] = fitted[sl]
            for key in ("rms_mm", "max_mm", "sse_cm2"):
                block[key][:n] = getattr(s, key)[sl]
            for key in ("signal_mm", "arkit", "tongue_out", "gaze"):
                value = getattr(s, key, None)
                if value is not None:
                    block[key][:n] = value[sl]


class FrameStore:
    """Per-frame arrays of one fixed shape, spilled to a temporary file (bounded memory on long takes)."""

    def __init__(self, shape: tuple[int, ...], folder: Path | None = None) -> None:
        self._file = tempfile.TemporaryFile(dir=folder, prefix="facemorph-frames-")
        self.shape = tuple(shape)
        self.count = 0

    def append(self, frame: NDArray[np.floating]) -> None:
        self._file.write(np.asarray(frame, np.float32).tobytes())
        self.count += 1

    def blocks(self, size: int = 1024) -> Iterator[NDArray[np.float32]]:
        """The stored frames in order, ``size`` at a time."""
        self._file.flush()
        self._file.seek(0)
        frame_bytes = int(np.prod(self.shape)) * 4
        try:
            for start in range(0, self.count, size):
                n = min(size, self.count - start)
                data = np.frombuffer(self._file.read(n * frame_bytes), np.float32)
                yield data.reshape(n, *self.shape)
        finally:
            self._file.seek(0, 2)

    def close(self) -> None:
        self._file.close()
