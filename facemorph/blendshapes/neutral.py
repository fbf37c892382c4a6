"""Robust neutral estimation from a mesh sequence."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Share of the candidate frames, closest to their median shape, that are averaged into the neutral.
NEUTRAL_FRACTION = 0.2


def estimate_neutral(frames: NDArray[np.float64], candidates: slice | None = None,
                     fraction: float = NEUTRAL_FRACTION) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The neutral B0 (n, 3) and the frame indices averaged into it.

    A single frame as B0 puts its noise into every reconstruction. Instead: take the per-vertex median
    of the candidate frames (default all), keep the ``fraction`` of frames closest to it (the most
    neutral-looking, since expressions are departures from rest) and average them, which also averages
    the landmark noise down. Frames with NaN are ignored.
    """
    t = len(frames)
    idx = np.arange(t)[candidates] if candidates is not None else np.arange(t)
    idx = idx[np.isfinite(frames[idx]).all(axis=(1, 2))]
    if len(idx) == 0:
        raise ValueError("frames: no finite frame to estimate the neutral from")
    sub = frames[idx]
    med = np.median(sub, axis=0)
    dist = np.sqrt(((sub - med) ** 2).sum(axis=2).mean(axis=1))
    keep = idx[np.argsort(dist, kind="stable")[: max(1, round(fraction * len(idx)))]]
    return frames[np.sort(keep)].mean(axis=0), np.sort(keep)
