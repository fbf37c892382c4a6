"""Rotated square regions of interest, as MediaPipe's face pipeline builds them.

A :class:`Roi` is a square of side ``size`` pixels centred at ``(cx, cy)`` and rotated by
``rotation`` radians (positive turns the crop's +x axis toward the image's +y, i.e. clockwise on
screen). Coordinates follow :mod:`facemorph.landmarks` (pixel centres at ``i + 0.5``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: MediaPipe enlarges the face box (detection or landmarks) by this factor to make the crop.
ROI_SCALE = 1.5

#: Landmarks whose line sets the crop rotation: the subject's right and left eye outer corners.
ROTATION_LANDMARKS = (33, 263)


@dataclass(frozen=True)
class Roi:
    cx: float
    cy: float
    size: float
    rotation: float

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.cx, self.cy, self.size, self.rotation], np.float64)

    def crop_to_image(self, crop_size: int) -> NDArray[np.float64]:
        """(2, 3) affine taking crop coordinates (0..crop_size) to image coordinates (both pixel-centre +0.5)."""
        k = self.size / crop_size
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        lin = np.array([[c * k, -s * k], [s * k, c * k]])
        half = crop_size / 2.0
        t = np.array([self.cx, self.cy]) - lin @ np.array([half, half])
        return np.hstack([lin, t[:, None]])

    def inside(self, width: int, height: int) -> bool:
        """Whether the centre lies in the image: MediaPipe drops the track when it does not."""
        return 0.0 <= self.cx <= width and 0.0 <= self.cy <= height


def normalize_angle(angle: float) -> float:
    return angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))


def roi_from_box(center: NDArray[np.floating], box_size: NDArray[np.floating],
                 start: NDArray[np.floating], end: NDArray[np.floating], scale: float = ROI_SCALE) -> Roi:
    """The square ROI around an axis-aligned box, rotated so that ``start -> end`` becomes horizontal.

    Parameters
    ----------
    center, box_size
        Box centre ``(2,)`` and ``(width, height)`` in pixels.
    start, end
        Two points ``(2,)`` in pixels (right eye, then left eye) that set the rotation.
    scale
        Enlargement of the longer box side.
    """
    rotation = normalize_angle(-math.atan2(-(float(end[1]) - float(start[1])), float(end[0]) - float(start[0])))
    size = float(max(box_size[0], box_size[1])) * scale
    return Roi(float(center[0]), float(center[1]), size, rotation)


def roi_from_landmarks(landmarks: NDArray[np.floating], scale: float = ROI_SCALE) -> Roi:
    """The next frame's ROI from this frame's (468, 3) image landmarks (MediaPipe's tracking rule)."""
    xy = landmarks[:, :2]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    a, b = ROTATION_LANDMARKS
    return roi_from_box((lo + hi) / 2.0, hi - lo, xy[a], xy[b], scale)


def warp_matrix(roi: Roi, crop_size: int) -> NDArray[np.float64]:
    """The matrix for ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)``: crop pixel -> image pixel.

    OpenCV puts pixel centres at integers, this module at ``i + 0.5``; the shift is folded in.
    """
    m = roi.crop_to_image(crop_size)
    m[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
    return m


def crop(image: NDArray[np.uint8], roi: Roi, crop_size: int, out: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Warp the ROI of ``image`` into the preallocated ``out`` (crop_size, crop_size, 3)."""
    import cv2

    cv2.warpAffine(image, warp_matrix(roi, crop_size), (crop_size, crop_size), dst=out,
                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return out


def crop_points_to_image(points: NDArray[np.floating], roi: Roi, crop_size: int) -> NDArray[np.float32]:
    """Map (N, 3) crop points (x, y, z in crop pixels) to image pixels; z scales like x."""
    m = roi.crop_to_image(crop_size)
    out = np.empty((points.shape[0], 3), np.float32)
    out[:, :2] = points[:, :2] @ m[:, :2].T + m[:, 2]
    out[:, 2] = points[:, 2] * (roi.size / crop_size)
    return out
