"""Per-frame face tracking: detect once, then follow the face with its own landmarks.

MediaPipe's rule: while the face-presence score holds and the ROI stays in the image, the next ROI
comes from this frame's landmarks and the detector does not run. When the track is lost, the same
frame is re-detected. A frame without a face gives NaN landmarks and ``found = False``: never stale
or made-up numbers.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..sources import Frame, FrameSource, prefetch
from ..tolerances import LOGIT_CLIP
from .detector import MIN_SCORE, Detection, FaceDetector
from .networks import NUM_LANDMARKS, NUM_MESH, LandmarkNet, LegacyLandmarkNet
from .roi import Roi, crop, crop_points_to_image, roi_from_landmarks

log = logging.getLogger(__name__)

#: MediaPipe's face-presence threshold on the landmark network's sigmoid score.
MIN_PRESENCE = 0.5
ORIENTATIONS = ("none", "auto")
#: The landmark networks the tracker can run: FaceLandmarker's (478 points, the default) and the
#: replaced 468-point Face Mesh (benchmarks only; its iris rows are NaN).
LANDMARK_MODELS = {"face_landmarks_detector": LandmarkNet, "face_landmark_v1": LegacyLandmarkNet}


@dataclass
class FrameLandmarks:
    """One face in one frame.

    Attributes
    ----------
    landmarks : (478, 3) float32
        Image pixels (x, y; z in the x scale): the 468 mesh points, then the 10 iris points
        (468-472 the subject's right iris: centre, then its rim; 473-477 the left); NaN when no face.
    presence : float
        Face-presence score in [0, 1]; 0 when no face.
    roi : (4,) float64
        The crop used: centre x, centre y, side (pixels), rotation (radians); NaN when no face.
    timestamp : float
        Seconds.
    detected : bool
        The detector ran on this frame (the track was new or lost).
    tongue_out : float
        The landmark network's tongue-out score in [0, 1]; NaN when no face.
    """

    landmarks: NDArray[np.float32]
    presence: float
    roi: NDArray[np.float64]
    timestamp: float
    detected: bool
    tongue_out: float = float("nan")

    @property
    def found(self) -> bool:
        return bool(np.isfinite(self.landmarks[0, 0]))

    @classmethod
    def empty(cls, timestamp: float, detected: bool) -> FrameLandmarks:
        return cls(np.full((NUM_LANDMARKS, 3), np.nan, np.float32), 0.0,
                   np.full(4, np.nan), timestamp, detected, float("nan"))


def _sigmoid(logit: float) -> float:
    return 1.0 / (1.0 + math.exp(-min(max(logit, -LOGIT_CLIP), LOGIT_CLIP)))


def _rotation_maps(w: int, h: int) -> list[tuple[int, NDArray[np.float64]]]:
    """(degrees clockwise, 2x3 affine: rotated-image point -> original point) per orientation."""
    return [
        (0, np.array([[1.0, 0, 0], [0, 1.0, 0]])),
        (90, np.array([[0, 1.0, 0], [-1.0, 0, h]])),
        (180, np.array([[-1.0, 0, w], [0, -1.0, h]])),
        (270, np.array([[0, -1.0, w], [1.0, 0, 0]])),
    ]


class FaceTracker:
    """Face detection plus FaceLandmarker's 478 landmarks with ROI tracking.

    Parameters
    ----------
    max_faces
        Faces to track; the first slot holds the largest face when the track starts, and keeps
        following that face.
    min_presence, min_detection
        Score thresholds in [0, 1].
    orientation
        ``"none"``: faces are assumed roughly upright (within the detector's +-45 degrees; the
        tracker itself follows any roll). ``"auto"``: when nothing is found upright, also search the
        image turned by 90, 180 and 270 degrees.
    threads
        Intra-op threads per network.
    flush_denormals
        Faster networks on onnxruntime (~9%), but it then leaves flush-to-zero set on the calling
        thread: use it on a thread of its own (the capture does).
    backend
        ``"auto"``, ``"onnxruntime"`` or ``"openvino"`` (:mod:`facemorph.landmarks.networks`).
    landmark_model
        A key of :data:`LANDMARK_MODELS`.
    """

    def __init__(self, max_faces: int = 1, min_presence: float = MIN_PRESENCE,
                 min_detection: float = MIN_SCORE, orientation: str = "none", threads: int = 1,
                 model_folder=None, flush_denormals: bool = False, backend: str | None = None,
                 landmark_model: str = "face_landmarks_detector") -> None:
        if max_faces < 1:
            raise ValueError(f"max_faces: expected >= 1, got {max_faces}")
        if orientation not in ORIENTATIONS:
            raise ValueError(f"orientation: expected one of {ORIENTATIONS}, got {orientation!r}")
        self.max_faces = int(max_faces)
        self.min_presence = float(min_presence)
        self.orientation = orientation
        if landmark_model not in LANDMARK_MODELS:
            raise ValueError(f"landmark_model: expected one of {sorted(LANDMARK_MODELS)}, got {landmark_model!r}")
        self.detector = FaceDetector(min_detection, threads, model_folder, flush_denormals, backend)
        self.mesh = LANDMARK_MODELS[landmark_model](model_folder, threads, flush_denormals, backend)
        self._crop = np.zeros((self.mesh.size, self.mesh.size, 3), np.uint8)
        self._rois: list[Roi | None] = [None] * self.max_faces
        self._last_centre: list[NDArray[np.float64] | None] = [None] * self.max_faces
        self.detector_runs = 0

    def reset(self) -> None:
        """Forget the tracks (e.g. after a cut in the video)."""
        self._rois = [None] * self.max_faces
        self._last_centre = [None] * self.max_faces

    def landmarks_in(self, image: NDArray[np.uint8], roi: Roi) -> tuple[NDArray[np.float32], float, float]:
        """Run the landmark network on one ROI: (478, 3) image landmarks, the presence score and the
        tongue-out score."""
        size = self.mesh.size
        crop(image, roi, size, self._crop)
        points, logit, tongue = self.mesh(self._crop)
        return crop_points_to_image(points, roi, size), _sigmoid(logit), tongue

    def detect(self, image: NDArray[np.uint8]) -> list[Detection]:
        """Detections in image coordinates, with the orientation search when enabled."""
        import cv2

        self.detector_runs += 1
        h, w = image.shape[:2]
        maps = _rotation_maps(w, h) if self.orientation == "auto" else _rotation_maps(w, h)[:1]
        codes = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}
        best: list[Detection] = []
        for degrees, m in maps:
            found = self.detector(image if degrees == 0 else cv2.rotate(image, codes[degrees]))
            if found and degrees:
                found = [Detection(m[:, :2] @ d.center + m[:, 2],
                                   d.size[::-1].copy() if degrees in (90, 270) else d.size,
                                   d.keypoints @ m[:, :2].T + m[:, 2], d.score) for d in found]
            # BlazeFace also fires, weaker and with wrong keypoints, on turned faces: keep the
            # orientation whose best face scores highest.
            if found and (not best or found[0].score > best[0].score):
                best = found
        return best

    def _pick(self, detections: list[Detection], slot: int, taken: list[NDArray[np.float64]]) -> Detection | None:
        free = [d for d in detections if all(np.linalg.norm(d.center - c) > 0.5 * d.size.max() for c in taken)]
        if not free:
            return None
        last = self._last_centre[slot]
        if last is not None:  # the same face again: the one nearest where the track was lost
            return min(free, key=lambda d: float(np.linalg.norm(d.center - last)))
        return max(free, key=lambda d: float(d.size.prod()))

    def process_all(self, image: NDArray[np.uint8], timestamp: float = 0.0) -> list[FrameLandmarks]:
        """Every face slot for one RGB uint8 image (h, w, 3)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image: expected (h, w, 3) uint8 RGB, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        results: list[FrameLandmarks | None] = [None] * self.max_faces
        for slot, roi in enumerate(self._rois):
            if roi is None:
                continue
            if roi.inside(w, h):
                lm, presence, tongue = self.landmarks_in(image, roi)
                if presence >= self.min_presence:
                    results[slot] = FrameLandmarks(lm, presence, roi.as_array(), timestamp, False, tongue)
                    self._rois[slot] = roi_from_landmarks(lm[:NUM_MESH])
                    self._last_centre[slot] = np.array([roi.cx, roi.cy])
                    continue
            self._rois[slot] = None
        detected = False
        if any(r is None for r in results):
            detections = self.detect(image)
            detected = True
            taken = [np.array([r.roi[0], r.roi[1]]) for r in results if r is not None]
            for slot in range(self.max_faces):
                if results[slot] is not None:
                    continue
                det = self._pick(detections, slot, taken)
                if det is None:
                    continue
                detections = [d for d in detections if d is not det]
                roi = det.roi()
                lm, presence, tongue = self.landmarks_in(image, roi)
                if presence < self.min_presence:
                    continue
                results[slot] = FrameLandmarks(lm, presence, roi.as_array(), timestamp, True, tongue)
                self._rois[slot] = roi_from_landmarks(lm[:NUM_MESH])
                self._last_centre[slot] = np.array([roi.cx, roi.cy])
                taken.append(self._last_centre[slot])
        return [r if r is not None else FrameLandmarks.empty(timestamp, detected) for r in results]

    def __call__(self, image: NDArray[np.uint8], timestamp: float = 0.0) -> FrameLandmarks:
        """The primary face (slot 0) for one image."""
        return self.process_all(image, timestamp)[0]


@dataclass
class LandmarkTrack:
    """Landmarks of one face over a clip.

    Attributes
    ----------
    landmarks : (T, 478, 3) float32
        Image pixels (468 mesh points, then 10 iris points); NaN rows where there is no face.
    presence : (T,) float32
    timestamps : (T,) float64
        Seconds.
    rois : (T, 4) float64
    detected : (T,) bool
        Frames on which the detector ran.
    width, height : int
        Image size in pixels.
    seconds : float
        Wall time spent (decode + inference).
    tongue_out : (T,) float32
        The landmark network's tongue-out score in [0, 1]; NaN where there is no face.
    """

    landmarks: NDArray[np.float32]
    presence: NDArray[np.float32]
    timestamps: NDArray[np.float64]
    rois: NDArray[np.float64]
    detected: NDArray[np.bool_]
    width: int
    height: int
    seconds: float = 0.0
    tongue_out: NDArray[np.float32] | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.tongue_out is None:
            self.tongue_out = np.full(len(self.landmarks), np.nan, np.float32)

    @property
    def found(self) -> NDArray[np.bool_]:
        return np.isfinite(self.landmarks[:, 0, 0])

    def arrays(self) -> dict[str, NDArray]:
        """The npz layout of ``facemorph landmarks``."""
        return {"landmarks": self.landmarks, "presence": self.presence, "timestamps": self.timestamps,
                "rois": self.rois, "detected": self.detected, "tongue_out": self.tongue_out,
                "width": np.int64(self.width), "height": np.int64(self.height)}


def track_landmarks(frames: FrameSource | Iterable[Frame], tracker: FaceTracker | None = None,
                    on_frame: Callable[[Frame, FrameLandmarks], None] | None = None,
                    decode_thread: bool = True, **tracker_args) -> LandmarkTrack:
    """Track the primary face through every frame: the one-call form of :class:`FaceTracker`.

    Parameters
    ----------
    frames
        A :class:`~facemorph.sources.FrameSource` or any iterable of frames.
    tracker
        A tracker to reuse (its networks are loaded once); else one is made from ``tracker_args``.
    on_frame
        Called with each frame and its result (progress bars, previews).
    decode_thread
        Decode on a second thread beside inference.
    """
    tracker = tracker or FaceTracker(**tracker_args)
    rows: list[FrameLandmarks] = []
    width = height = 0
    t0 = time.perf_counter()
    for frame in (prefetch(frames) if decode_thread else frames):
        result = tracker(frame.image, frame.timestamp)
        height, width = frame.image.shape[:2]
        rows.append(result)
        if on_frame is not None:
            on_frame(frame, result)
    seconds = time.perf_counter() - t0
    t = len(rows)
    return LandmarkTrack(
        landmarks=np.stack([r.landmarks for r in rows]) if t else np.zeros((0, NUM_LANDMARKS, 3), np.float32),
        presence=np.array([r.presence for r in rows], np.float32),
        timestamps=np.array([r.timestamp for r in rows], np.float64),
        rois=np.stack([r.roi for r in rows]) if t else np.zeros((0, 4)),
        detected=np.array([r.detected for r in rows], bool),
        width=width, height=height, seconds=seconds,
        tongue_out=np.array([r.tongue_out for r in rows], np.float32),
    )
