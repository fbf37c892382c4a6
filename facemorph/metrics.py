"""Measures of landmarks, meshes and fits, as benchmarks and test suites use them.

Units: inputs in the library's units (image pixels for image landmarks, cm for metric geometry);
distances out in mm, ratios as plain fractions. Left/Right are the subject's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .validation import as_array


def rms_mm(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64] | float:
    """Root-mean-square vertex distance, mm, of ``actual`` against ``expected`` (cm): (T,) for
    (T, n, 3) meshes, a float for (n, 3)."""
    a = as_array("actual", actual, np.float64)
    b = as_array("expected", expected, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3) or a.shape[-1] != 3:
        raise ValueError(f"actual, expected: expected two (n, 3) or (T, n, 3) meshes of one shape, got "
                         f"{a.shape} and {b.shape}")
    e = 10.0 * np.sqrt(((a - b) ** 2).sum(axis=-1).mean(axis=-1))
    return float(e) if a.ndim == 2 else e


def _image_landmarks(name: str, landmarks, min_points: int = 468) -> NDArray[np.float64]:
    lm = as_array(name, landmarks, np.float64)
    if lm.ndim == 2:
        lm = lm[None]
    if lm.ndim != 3 or lm.shape[2] not in (2, 3) or lm.shape[1] < min_points:
        raise ValueError(f"{name}: expected (T, >= {min_points}, 2 or 3) landmarks, got {lm.shape}")
    return lm


def eye_aperture(landmarks: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T, 2) eye aperture of the subject's left and right eye: the lid gap (landmarks 386-374, 159-145)
    over the eye width (263-362, 33-133), from (T, >= 468, 2 or 3) image landmarks (x, y used); NaN
    where there is no face. About 0.25-0.35 open, under 0.1 closed."""
    from .landmarks.arkit import indices

    lm = _image_landmarks("landmarks", landmarks)[..., :2]
    ap = indices().aperture
    out = []
    for side in ("left", "right"):
        lids, corners = ap[side]["lids"], ap[side]["corners"]
        gap = np.linalg.norm(lm[:, lids[0]] - lm[:, lids[1]], axis=1)
        width = np.linalg.norm(lm[:, corners[0]] - lm[:, corners[1]], axis=1)
        out.append(gap / np.where(width > 0, width, np.nan))
    return np.stack(out, axis=1)


def blink_depth(aperture: NDArray[np.floating]) -> NDArray[np.float64]:
    """Per eye, the smallest aperture over the median one, from (T, 2) :func:`eye_aperture`: near 0
    when the lids close, near 1 when they never move (NaN frames ignored)."""
    a = as_array("aperture", aperture, np.float64)
    if a.ndim != 2:
        raise ValueError(f"aperture: expected (T, eyes), got {a.shape}")
    return np.nanmin(a, axis=0) / np.nanmedian(a, axis=0)


def inter_ocular_px(landmarks: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T,) distance between the outer eye corners 33 and 263 (image pixels)."""
    lm = _image_landmarks("landmarks", landmarks)
    return np.linalg.norm(lm[:, 33, :2] - lm[:, 263, :2], axis=1)


def landmark_nme(actual: NDArray[np.floating], expected: NDArray[np.floating],
                 points: slice | NDArray[np.int64] = slice(0, 468)) -> NDArray[np.float64]:
    """(T,) normalised mean error of ``actual`` image landmarks against ``expected``: the mean 2D
    distance over ``points`` divided by the inter-ocular distance of ``expected`` (NaN where either
    has no face)."""
    a = _image_landmarks("actual", actual)
    b = _image_landmarks("expected", expected)
    if len(a) != len(b):
        raise ValueError(f"actual, expected: expected the same number of frames, got {len(a)} and {len(b)}")
    return np.linalg.norm(a[:, points, :2] - b[:, points, :2], axis=2).mean(axis=1) / inter_ocular_px(b)


def iris_centre_error(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T,) mean distance of the two iris centres (landmarks 468 and 473) from ``expected``'s, over
    its inter-ocular distance (a fraction; 0.03 = 3%)."""
    a = _image_landmarks("actual", actual, 478)
    b = _image_landmarks("expected", expected, 478)
    if len(a) != len(b):
        raise ValueError(f"actual, expected: expected the same number of frames, got {len(a)} and {len(b)}")
    centres = [468, 473]
    d = np.linalg.norm(a[:, centres, :2] - b[:, centres, :2], axis=2).mean(axis=1)
    return d / inter_ocular_px(b)


def pearson_r(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Pearson correlation of two (T,) series over the frames where both are finite; NaN when either
    is constant there."""
    x, y = as_array("a", a, np.float64).ravel(), as_array("b", b, np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"a, b: expected the same length, got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(x[ok], y[ok])[0, 1])
