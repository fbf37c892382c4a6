"""Runs MediaPipe 0.10.14 on a clip or on pre-decoded frames (inside its own venv: benchmarks/.cache/venv-mediapipe).

Usage: python _mediapipe_worker.py ENGINE INPUT OUT.npz [TASK_FILE]

ENGINE: ``facemesh`` (legacy FaceMesh), ``refined`` (FaceMesh with refine_landmarks=True: the iris
model refines the eyes and adds the 10 iris points), ``landmarker`` (the tasks API FaceLandmarker in
VIDEO mode with blendshapes and transformation matrices on; needs TASK_FILE, the face_landmarker.task
bundle). INPUT: a video file (decoded here with OpenCV, and the decode is timed: end to end) or a
FRAMES.npy of (T, h, w, 3) uint8 RGB (pre-decoded: landmarks only).

OUT.npz: ``landmarks`` (T, 478, 3) float32 in pixels (NaN = no face; the plain FaceMesh fills 468 and
leaves the iris rows NaN; z scaled by the image width, as x), ``arkit`` (T, 52) float32 (landmarker
only; NaN otherwise), ``seconds`` (wall time of the loop, first frame included, graph start-up not),
``startup_seconds`` (creating the graph, models included).
"""

import sys
import time

import cv2
import mediapipe as mp
import numpy as np


def frames_of(source: str):
    if source.endswith(".npy"):
        for f in np.load(source, mmap_mode="r"):
            yield np.ascontiguousarray(f)
        return
    cap = cv2.VideoCapture(source)
    while True:
        ok, bgr = cap.read()
        if not ok:
            return
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def count(source: str) -> int:
    if source.endswith(".npy"):
        return len(np.load(source, mmap_mode="r"))
    return int(cv2.VideoCapture(source).get(cv2.CAP_PROP_FRAME_COUNT))


def run_facemesh(source: str, refine: bool, out: np.ndarray) -> tuple[float, float]:
    n = 478 if refine else 468
    first = next(frames_of(source))
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=refine) as m:
        m.process(first)  # the first graph in a process pays for loading the library: not timed
    t_start = time.perf_counter()
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=refine,
                                         min_detection_confidence=0.5, min_tracking_confidence=0.5) as mesh:
        t0 = time.perf_counter()
        for i, image in enumerate(frames_of(source)):
            res = mesh.process(image)
            if res.multi_face_landmarks and i < len(out):
                h, w = image.shape[:2]
                out[i, :n] = [(p.x * w, p.y * h, p.z * w) for p in res.multi_face_landmarks[0].landmark[:n]]
        return time.perf_counter() - t0, t0 - t_start


def run_landmarker(source: str, task: str, out: np.ndarray, arkit: np.ndarray) -> tuple[float, float]:
    from mediapipe.tasks import python as mpt
    from mediapipe.tasks.python import vision

    opts = vision.FaceLandmarkerOptions(base_options=mpt.BaseOptions(model_asset_path=task),
                                        running_mode=vision.RunningMode.VIDEO, num_faces=1,
                                        output_face_blendshapes=True, output_facial_transformation_matrixes=True)
    t_start = time.perf_counter()
    with vision.FaceLandmarker.create_from_options(opts) as lmk:
        t0 = time.perf_counter()
        for i, image in enumerate(frames_of(source)):
            res = lmk.detect_for_video(mp.Image(image_format=mp.ImageFormat.SRGB, data=image), int(i * 1000 / 30))
            if res.face_landmarks and i < len(out):
                h, w = image.shape[:2]
                out[i] = [(p.x * w, p.y * h, p.z * w) for p in res.face_landmarks[0]]
                arkit[i] = [c.score for c in res.face_blendshapes[0]]
        return time.perf_counter() - t0, t0 - t_start


def main() -> int:
    engine, source, dest = sys.argv[1:4]
    t = count(source)
    out = np.full((t, 478, 3), np.nan, np.float32)
    arkit = np.full((t, 52), np.nan, np.float32)
    if engine == "landmarker":
        seconds, startup = run_landmarker(source, sys.argv[4], out, arkit)
    elif engine in ("facemesh", "refined"):
        seconds, startup = run_facemesh(source, engine == "refined", out)
    else:
        raise SystemExit(f"engine: expected facemesh, refined or landmarker, got {engine!r}")
    np.savez(dest, landmarks=out, arkit=arkit, seconds=seconds, startup_seconds=startup)
    return 0


if __name__ == "__main__":
    sys.exit(main())
