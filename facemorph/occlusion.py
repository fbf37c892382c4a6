"""A covered mouth, seen in the image: the landmark network keeps reporting a confident face (presence
1.0) with a made-up mouth under a hand, so the check looks at the pixels instead.

Lips carry edges (the lip line, the lip-skin border, teeth when open) in every expression; a hand or
another plain occluder over them does not. :func:`mouth_texture` is the mean Sobel gradient magnitude
of the mouth's bounding box (the outer lip landmarks, padded 15%), resampled to 48 x 24 px and
divided by 255. A frame whose texture falls under ``COVERED_TEXTURE_RATIO`` times the neutral's is
"covered": it is fitted (and recorded) as usual but does not grow the model.

Measured (ratio to the take's neutral): real clips 0.61-0.82 at their lowest (liveportrait_d3/d9,
MEAD happy, every frame), a plain skin-coloured block over the astronaut's mouth 0.33, the same block
with noise texture 0.55 (not caught). Hence 0.45.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .canonical import load_canonical_face

#: Mouth texture below this fraction of the neutral's marks a covered mouth (see the module doc).
COVERED_TEXTURE_RATIO = 0.45
#: Patch size (px) the mouth box is resampled to, so the measure does not depend on the face's size.
PATCH_SIZE = (48, 24)
#: Mouth boxes smaller than this (px) are too small to judge: no verdict.
MIN_BOX_PX = 6


def mouth_texture(image: NDArray[np.uint8], landmarks: NDArray[np.floating]) -> float:
    """Edge energy of the mouth region in ``image`` (h, w, 3) RGB uint8 at the landmarks (468, 3) px;
    NaN when there is no face or the mouth is too small or outside the image."""
    import cv2

    lm = np.asarray(landmarks)
    if not np.isfinite(lm[0, 0]):
        return float("nan")
    pts = lm[_lips(), :2]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * (hi - lo)
    h, w = image.shape[:2]
    x0, y0 = np.floor(lo - pad).astype(int).clip(0)
    x1, y1 = np.minimum(np.ceil(hi + pad).astype(int), [w, h])
    if x1 - x0 < MIN_BOX_PX or y1 - y0 < MIN_BOX_PX:
        return float("nan")
    grey = cv2.cvtColor(np.ascontiguousarray(image[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY)
    patch = cv2.resize(grey, PATCH_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1)
    return float(np.mean(np.hypot(gx, gy))) / 255.0


def _lips() -> NDArray[np.int64]:
    return load_canonical_face().regions["lips_outer"]
