"""onnxruntime adapter for the three MediaPipe networks.

This is the only module that knows the networks' tensor layouts and float32 dtype. Each class holds
one ``InferenceSession``, created once, and preallocated input buffers; the images it takes are RGB
``uint8`` crops already warped to the network's input size.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .. import models

log = logging.getLogger(__name__)

DETECTOR_SIZE = 128
LANDMARK_SIZE = 192
IRIS_SIZE = 64
NUM_LANDMARKS = 468


def make_session(path: Path, threads: int = 1, flush_denormals: bool = False):  # -> InferenceSession
    """One CPU session with deliberate thread counts.

    ``threads`` intra-op threads (default 1: the other core decodes video and fits blendshapes);
    sequential execution, since these are chain-like convolutional graphs. ``flush_denormals`` makes
    onnxruntime set flush-to-zero/denormals-are-zero on the threads that run the network (~9% faster
    here): that processor state stays on the calling thread, so it is off by default and the capture
    turns it on for its own landmark thread.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    if flush_denormals:
        # PRelu tails produce denormals, which cost ~9% of the landmark network's time; outputs stay
        # within 1e-4 px of the TFLite interpreter either way (tests/test_models.py)
        opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class _Network:
    """An onnxruntime session plus a preallocated NCHW float32 input buffer."""

    size: int
    name: str
    scale: float
    offset: float

    def __init__(self, model_folder: Path | None = None, threads: int = 1, flush_denormals: bool = False) -> None:
        self.session = make_session(models.require_model(self.name, folder=model_folder), threads, flush_denormals)
        self.input_name = self.session.get_inputs()[0].name
        self.output_names = [o.name for o in self.session.get_outputs()]
        self._input = np.zeros((1, 3, self.size, self.size), np.float32)

    def _load(self, image: NDArray[np.uint8]) -> None:
        # HWC uint8 -> CHW float32 in place: x * scale + offset.
        np.multiply(image.transpose(2, 0, 1), self.scale, out=self._input[0], casting="unsafe")
        self._input += self.offset

    def _run(self, image: NDArray[np.uint8]) -> list[NDArray[np.float32]]:
        if image.shape != (self.size, self.size, 3) or image.dtype != np.uint8:
            raise ValueError(f"image: expected ({self.size}, {self.size}, 3) uint8, "
                             f"got {image.shape} {image.dtype}")
        self._load(image)
        return self.session.run(self.output_names, {self.input_name: self._input})


class DetectorNet(_Network):
    """BlazeFace short range: 128x128 RGB in [-1, 1] -> (896, 16) regressors, (896,) logits."""

    name = "face_detection_short_range"
    size = DETECTOR_SIZE
    scale = 2.0 / 255.0
    offset = -1.0

    def __call__(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        regressors, logits = self._run(image)
        return regressors.reshape(-1, 16), logits.reshape(-1)


class LandmarkNet(_Network):
    """Face Mesh: 192x192 RGB in [0, 1] -> (468, 3) crop pixels and the face-presence logit."""

    name = "face_landmark"
    size = LANDMARK_SIZE
    scale = 1.0 / 255.0
    offset = 0.0

    def __call__(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], float]:
        out = dict(zip(self.output_names, self._run(image), strict=True))
        return out["conv2d_20"].reshape(NUM_LANDMARKS, 3), float(out["conv2d_30"].reshape(()))


class IrisNet(_Network):
    """Iris landmarks: 64x64 RGB eye crop in [0, 1] -> (71, 3) eye contour and (5, 3) iris, crop pixels.

    The network expects a *left*-eye-shaped crop (the subject's right eye as seen in the image);
    the other eye is flipped horizontally by the caller.
    """

    name = "iris_landmark"
    size = IRIS_SIZE
    scale = 1.0 / 255.0
    offset = 0.0

    def __call__(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        out = dict(zip(self.output_names, self._run(image), strict=True))
        return out["output_eyes_contours_and_brows"].reshape(71, 3), out["output_iris"].reshape(5, 3)
