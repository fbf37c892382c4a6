"""ARKit blendshape scores from the 478 image landmarks: MediaPipe's blendshape network.

The network reads 146 of the 478 landmarks as (x, y) image pixels (``data/face_landmarker/``) and
gives 52 scores in [0, 1] under MediaPipe's names: ARKit's, with ``_neutral`` first and no
``tongueOut`` (the landmark network's own tongue-out score stands in for it, see
:class:`~facemorph.landmarks.tracker.FrameLandmarks`). Left/Right are the subject's.

These scores are the generic network's reading of the face; facemorph's own rig is fitted to the
person (:mod:`facemorph.blendshapes`), and the scores serve as a reference, a prior, and a channel
of the session.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .networks import NUM_BLENDSHAPE_POINTS, NUM_LANDMARKS, BlendshapeNet


def data_dir() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "face_landmarker"


@dataclass(frozen=True)
class FaceLandmarkerIndices:
    """The index maps of ``data/face_landmarker/indices.toml`` (0-based, landmark order)."""

    blendshape_points: NDArray[np.int64]
    blendshape_names: tuple[str, ...]
    iris: dict[str, NDArray[np.int64]]
    aperture: dict[str, dict[str, NDArray[np.int64]]]


@functools.cache
def indices() -> FaceLandmarkerIndices:
    data = tomllib.loads((data_dir() / "indices.toml").read_text())
    points = np.asarray(data["blendshape_points"], np.int64)
    names = tuple(data["blendshape_names"])
    if len(points) != NUM_BLENDSHAPE_POINTS or len(names) != 52:
        raise ValueError(f"{data_dir() / 'indices.toml'}: expected {NUM_BLENDSHAPE_POINTS} points and 52 names, "
                         f"got {len(points)} and {len(names)}")
    iris = {side: np.asarray(v, np.int64) for side, v in data["iris"].items()}
    aperture = {side: {k: np.asarray(v, np.int64) for k, v in d.items()} for side, d in data["aperture"].items()}
    return FaceLandmarkerIndices(points, names, iris, aperture)


#: MediaPipe's 52 blendshape names (``_neutral`` first), the columns of ``arkit`` arrays.
ARKIT_NAMES: tuple[str, ...] = indices().blendshape_names


class ArkitScorer:
    """The blendshape network, loaded once: ``scorer(landmarks)`` gives the 52 scores of one frame.

    Parameters
    ----------
    model_folder, threads, flush_denormals, backend
        As for :class:`~facemorph.landmarks.networks.BlendshapeNet`.
    """

    def __init__(self, model_folder=None, threads: int = 1, flush_denormals: bool = False,
                 backend: str | None = None) -> None:
        self.net = BlendshapeNet(model_folder, threads, flush_denormals, backend)
        self._points = indices().blendshape_points

    def __call__(self, landmarks: NDArray[np.floating]) -> NDArray[np.float32]:
        """(52,) float32 scores in [0, 1] for (478, 3) image landmarks; NaN when there is no face."""
        lm = np.asarray(landmarks)
        if lm.shape != (NUM_LANDMARKS, 3):
            raise ValueError(f"landmarks: expected ({NUM_LANDMARKS}, 3) image pixels, got {lm.shape}")
        sub = lm[self._points, :2]
        if not np.isfinite(sub).all():
            return np.full(len(ARKIT_NAMES), np.nan, np.float32)
        return self.net(sub)


def arkit_scores(landmarks: NDArray[np.floating], scorer: ArkitScorer | None = None,
                 **scorer_args) -> NDArray[np.float32]:
    """(T, 52) float32 scores for (T, 478, 3) image landmarks (NaN rows where there is no face):
    the one-call form of :class:`ArkitScorer`."""
    lm = np.asarray(landmarks)
    if lm.ndim != 3 or lm.shape[1:] != (NUM_LANDMARKS, 3):
        raise ValueError(f"landmarks: expected (T, {NUM_LANDMARKS}, 3) image pixels, got {lm.shape}")
    scorer = scorer or ArkitScorer(**scorer_args)
    out = np.full((len(lm), len(ARKIT_NAMES)), np.nan, np.float32)
    for i, frame in enumerate(lm):
        out[i] = scorer(frame)
    return out
