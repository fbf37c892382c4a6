"""Runs MediaPipe 0.10.14's legacy FaceMesh on pre-decoded frames (inside its own venv).

Usage: python _mediapipe_worker.py FRAMES.npy OUT.npz
FRAMES.npy: (T, h, w, 3) uint8 RGB. OUT.npz: landmarks (T, 468, 3) float32 in pixels (NaN = no
face; z scaled by the image width, as x), seconds (wall time of the landmark loop).
"""

import sys
import time

import mediapipe as mp
import numpy as np


def main() -> int:
    frames = np.load(sys.argv[1], mmap_mode="r")
    t, h, w = frames.shape[:3]
    out = np.full((t, 468, 3), np.nan, np.float32)
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False,
                                         min_detection_confidence=0.5, min_tracking_confidence=0.5) as mesh:
        mesh.process(np.ascontiguousarray(frames[0]))  # graph start-up, not timed
        mesh.reset() if hasattr(mesh, "reset") else None
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False,
                                         min_detection_confidence=0.5, min_tracking_confidence=0.5) as mesh:
        images = [np.ascontiguousarray(f) for f in frames]
        t0 = time.perf_counter()
        for i, image in enumerate(images):
            res = mesh.process(image)
            if res.multi_face_landmarks:
                lm = res.multi_face_landmarks[0].landmark
                out[i] = [(p.x * w, p.y * h, p.z * w) for p in lm[:468]]
        seconds = time.perf_counter() - t0
    np.savez(sys.argv[2], landmarks=out, seconds=seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
