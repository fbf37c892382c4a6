"""Face detection and the 468-point Face Mesh on onnxruntime.

- :mod:`~facemorph.landmarks.networks`: the onnxruntime adapter (sessions, float32 tensors);
- :mod:`~facemorph.landmarks.detector`: BlazeFace short-range decoding, anchors and weighted NMS;
- :mod:`~facemorph.landmarks.roi`: rotated square regions of interest and their crop transforms;
- :mod:`~facemorph.landmarks.tracker`: per-frame tracking, re-detection and the one-call
  :func:`~facemorph.landmarks.tracker.track_landmarks`.

Image coordinates: pixels, origin at the top-left corner of the image, +x right, +y down, pixel
centres at ``i + 0.5`` (MediaPipe's normalised coordinate times the image size). ``z`` is in the same
pixel scale as ``x``, smaller toward the camera. Images are RGB ``uint8``. Left/Right are the subject's:
landmark 263 is the subject's left eye's outer corner, at larger image x in an un-mirrored image.
"""

from __future__ import annotations

from .tracker import FaceTracker, FrameLandmarks, LandmarkTrack, track_landmarks

__all__ = ["FaceTracker", "FrameLandmarks", "LandmarkTrack", "track_landmarks"]
