"""BlazeFace short-range face detection: anchors, decoding and weighted non-maximum suppression.

Follows MediaPipe's ``face_detection_short_range`` graph: a letterboxed 128x128 input, 896 SSD
anchors, boxes and six keypoints decoded against them, sigmoid scores, and weighted NMS.
Keypoints, in order: the subject's right eye, left eye, nose tip, mouth centre, right ear
tragion, left ear tragion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..tolerances import LOGIT_CLIP
from .networks import DETECTOR_SIZE, DetectorNet
from .roi import Roi, roi_from_box

#: MediaPipe's thresholds for the short-range model.
MIN_SCORE = 0.5
NMS_IOU = 0.3


def ssd_anchors(input_size: int = DETECTOR_SIZE, strides: tuple[int, ...] = (8, 16, 16, 16)) -> NDArray[np.float32]:
    """Anchor centres (896, 2) in [0, 1], as MediaPipe's SsdAnchorsCalculator (fixed anchor size).

    Layers that share a stride share a feature map; each layer contributes two anchors per cell
    (aspect ratio 1 and the interpolated scale), all with unit width and height.
    """
    anchors = []
    layer = 0
    while layer < len(strides):
        stride = strides[layer]
        same = 0
        while layer < len(strides) and strides[layer] == stride:
            same += 1
            layer += 1
        cells = math.ceil(input_size / stride)
        ys, xs = np.meshgrid((np.arange(cells) + 0.5) / cells, (np.arange(cells) + 0.5) / cells, indexing="ij")
        centres = np.stack([xs.ravel(), ys.ravel()], axis=1)
        anchors.append(np.repeat(centres, 2 * same, axis=0))
    return np.concatenate(anchors).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Detection:
    """One face: box centre and size, six keypoints, all in image pixels, and its score in [0, 1]."""

    center: NDArray[np.float64]
    size: NDArray[np.float64]
    keypoints: NDArray[np.float64]
    score: float

    def roi(self) -> Roi:
        """The landmark model's crop: rotated by the eye line, the box's long side times 1.5."""
        return roi_from_box(self.center, self.size, self.keypoints[0], self.keypoints[1])

    def iou(self, other: Detection) -> float:
        return float(box_iou(self.box()[None], other.box()[None])[0, 0])

    def box(self) -> NDArray[np.float64]:
        return np.concatenate([self.center - self.size / 2, self.center + self.size / 2])


def box_iou(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.float64]:
    """IoU between boxes (N, 4) and (M, 4) given as x0, y0, x1, y1."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def decode(regressors: NDArray[np.floating], logits: NDArray[np.floating], anchors: NDArray[np.floating],
           input_size: int = DETECTOR_SIZE, min_score: float = MIN_SCORE) -> tuple[NDArray, NDArray]:
    """Decode raw outputs to candidate boxes.

    Returns ``(values, scores)``: values (N, 16) as x_center, y_center, w, h then 6 (x, y) keypoints,
    normalised to the letterboxed input; scores (N,).
    """
    scores = 1.0 / (1.0 + np.exp(-np.clip(logits.astype(np.float64), -LOGIT_CLIP, LOGIT_CLIP)))
    keep = scores >= min_score
    raw = regressors[keep].astype(np.float64) / input_size
    anc = anchors[keep]
    raw[:, 0:2] += anc
    raw[:, 4::2] += anc[:, :1]
    raw[:, 5::2] += anc[:, 1:2]
    return raw, scores[keep].astype(np.float64)


def weighted_nms(values: NDArray[np.floating], scores: NDArray[np.floating],
                 iou_threshold: float = NMS_IOU) -> list[tuple[NDArray[np.float64], float]]:
    """MediaPipe's weighted NMS: each cluster's box and keypoints are score-weighted means."""
    order = np.argsort(-scores, kind="stable")
    values, scores = values[order], scores[order]
    boxes = np.concatenate([values[:, :2] - values[:, 2:4] / 2, values[:, :2] + values[:, 2:4] / 2], axis=1)
    alive = np.ones(len(scores), bool)
    out = []
    for i in range(len(scores)):
        if not alive[i]:
            continue
        members = alive & (box_iou(boxes[i : i + 1], boxes)[0] > iou_threshold)
        members[i] = True
        w = scores[members]
        out.append(((values[members] * w[:, None]).sum(axis=0) / w.sum(), float(scores[i])))
        alive &= ~members
    return out


class FaceDetector:
    """BlazeFace short range (FaceLandmarker's detector), with a preallocated letterbox buffer.

    Parameters
    ----------
    min_score
        Detection score threshold in [0, 1].
    threads
        Intra-op threads of the network.
    backend
        :data:`~facemorph.landmarks.networks.BACKENDS`.
    """

    def __init__(self, min_score: float = MIN_SCORE, threads: int = 1, model_folder=None,
                 flush_denormals: bool = False, backend: str | None = None) -> None:
        self.net = DetectorNet(model_folder, threads, flush_denormals, backend)
        self.anchors = ssd_anchors()
        self.min_score = min_score
        self._buffer = np.zeros((DETECTOR_SIZE, DETECTOR_SIZE, 3), np.uint8)

    def __call__(self, image: NDArray[np.uint8]) -> list[Detection]:
        """Faces in an RGB uint8 image (h, w, 3), best score first, coordinates in image pixels."""
        import cv2

        h, w = image.shape[:2]
        scale = DETECTOR_SIZE / max(h, w)
        nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
        px, py = (DETECTOR_SIZE - nw) // 2, (DETECTOR_SIZE - nh) // 2
        self._buffer.fill(0)
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        self._buffer[py : py + nh, px : px + nw] = cv2.resize(image, (nw, nh), interpolation=interp)
        regressors, logits = self.net(self._buffer)
        values, scores = decode(regressors, logits, self.anchors, min_score=self.min_score)
        # letterbox -> image pixels; the content spans (nw, nh) of the 128 square.
        sx, sy = w / nw, h / nh
        detections = []
        for v, score in weighted_nms(values, scores):
            xs = (v[0::2] * DETECTOR_SIZE - px) * sx
            ys = (v[1::2] * DETECTOR_SIZE - py) * sy
            # v[0::2] = x, w, kp x...; v[1::2] = y, h, kp y...; the size does not take the offset.
            size = np.array([v[2] * DETECTOR_SIZE * sx, v[3] * DETECTOR_SIZE * sy])
            detections.append(Detection(np.array([xs[0], ys[0]]), size,
                                        np.stack([xs[2:], ys[2:]], axis=1), score))
        return detections
