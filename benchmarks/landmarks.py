#!/usr/bin/env python3
"""The eyes and the landmark stage: facemorph against MediaPipe FaceLandmarker, on the same frames.

Per clip (the shared clips and the demo's synthetic clip), in one run on the same pre-decoded frames:

- references, in MediaPipe 0.10.14's own venv (benchmarks/.cache/venv-mediapipe, made once): FaceLandmarker
  (tasks API, VIDEO mode, blendshapes on) and legacy FaceMesh with ``refine_landmarks=True``;
- facemorph's landmark stage (FaceLandmarker's networks on onnxruntime or OpenVINO, with the ARKit
  scores) and the 468-point network it replaced (``facemorph models --legacy``).

Figures against FaceLandmarker: eye-aperture correlation r (lid gap / eye width, per eye, the lower
of the two reported), blink depth (min / median aperture; FaceLandmarker's own beside it), iris-centre
error (% of the inter-ocular distance), eyeBlink score correlation (the lower eye), mesh NME (%), and
the landmark stage's frames/s. On the demo clip the known blink weight is a second reference.

Usage: python benchmarks/landmarks.py [--max-frames N]
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (
    ROOT,
    demo_clip,
    face_landmarker_task,
    max_frames_args,
    shared_clips,
    shared_data,
    table,
    write_results,
)
from facemorph import metrics
from facemorph.landmarks import FaceTracker
from facemorph.landmarks.arkit import ARKIT_NAMES, ArkitScorer
from facemorph.landmarks.networks import resolve_backend
from facemorph.sources import open_source

MP_VENV = ROOT / "benchmarks" / ".cache" / "venv-mediapipe"
MP_VERSION = "mediapipe==0.10.14"
CACHE = ROOT / "benchmarks" / ".cache"
BLINKS = [ARKIT_NAMES.index("eyeBlinkLeft"), ARKIT_NAMES.index("eyeBlinkRight")]


def mediapipe_python() -> Path:
    py = MP_VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(MP_VENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", MP_VERSION], check=True)
    return py


def run_mediapipe(engine: str, source: Path) -> dict[str, np.ndarray]:
    """One MediaPipe engine on a clip or a frames .npy (benchmarks/_mediapipe_worker.py)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mp.npz"
        worker = ROOT / "benchmarks" / "_mediapipe_worker.py"
        cmd = [str(mediapipe_python()), str(worker), engine, str(source), str(out)]
        if engine == "landmarker":
            cmd.append(str(face_landmarker_task(CACHE)))
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
        d = np.load(out)
        return {k: d[k] for k in d.files}


def run_facemorph(frames: np.ndarray, landmark_model: str) -> tuple[np.ndarray, np.ndarray, float]:
    """The landmark stage as the capture runs it: (T, 478, 3) landmarks, (T, 52) ARKit scores (NaN for
    the legacy network), seconds."""
    tracker = FaceTracker(flush_denormals=True, landmark_model=landmark_model)
    scorer = ArkitScorer(flush_denormals=True) if landmark_model == "face_landmarks_detector" else None
    tracker(frames[0])  # warm-up, not timed
    tracker.reset()
    lm = np.empty((len(frames), 478, 3), np.float32)
    arkit = np.full((len(frames), 52), np.nan, np.float32)
    t0 = time.perf_counter()
    for i, image in enumerate(frames):
        lm[i] = tracker(image).landmarks
        if scorer is not None:
            arkit[i] = scorer(lm[i])
    return lm, arkit, time.perf_counter() - t0


def eye_figures(lm: np.ndarray, arkit: np.ndarray, ref: dict[str, np.ndarray]) -> dict:
    """The figures of one engine against the FaceLandmarker reference."""
    ap, ap_ref = metrics.eye_aperture(lm), metrics.eye_aperture(ref["landmarks"])
    r = [metrics.pearson_r(ap[:, e], ap_ref[:, e]) for e in range(2)]
    depth, depth_ref = metrics.blink_depth(ap), metrics.blink_depth(ap_ref)
    row = {"aperture r": round(min(r), 3), "blink depth": f"{depth.max():.2f} (FL {depth_ref.max():.2f})",
           "depth gap": round(float(np.max(np.abs(depth - depth_ref))), 3),
           "mesh NME %": round(100 * float(np.nanmedian(metrics.landmark_nme(lm, ref["landmarks"]))), 2)}
    if np.isfinite(lm[:, 468:]).any():
        row["iris err % IOD"] = round(100 * float(np.nanmedian(metrics.iris_centre_error(lm, ref["landmarks"]))), 2)
    if np.isfinite(arkit).any():
        row["eyeBlink r"] = round(min(metrics.pearson_r(arkit[:, j], ref["arkit"][:, j]) for j in BLINKS), 3)
    return row


def main(argv=None) -> int:
    args = max_frames_args(__doc__, argv)
    data = shared_data()
    clips = shared_clips(data)
    if data is None:
        print("../shared/data is absent (set FACEMORPH_SHARED): only the demo clip is measured")
    clips.append(demo_clip(CACHE))
    backend = resolve_backend()
    rows = []
    for clip in clips:
        frames = np.stack([f.image for f in open_source(clip, max_frames=args.max_frames)])
        t = len(frames)
        with tempfile.TemporaryDirectory() as tmp:
            npy = Path(tmp) / "frames.npy"
            np.save(npy, frames)
            ref = run_mediapipe("landmarker", npy)
            refined = run_mediapipe("refined", npy)
        engines = {"facemorph (FaceLandmarker nets)": run_facemorph(frames, "face_landmarks_detector"),
                   "facemorph before (468 net)": run_facemorph(frames, "face_landmark_v1"),
                   "MediaPipe FaceMesh refined": (refined["landmarks"], refined["arkit"], float(refined["seconds"])),
                   "MediaPipe FaceLandmarker": (ref["landmarks"], ref["arkit"], float(ref["seconds"]))}
        truth = None
        if clip.name == "demo_clip.mp4":
            truth = np.load(CACHE / "demo_truth.npz")["weights"][:t, 3]
        for name, (lm, arkit, seconds) in engines.items():
            row = {"clip": clip.stem[:22], "frames": t, "engine": name, "fps": round(t / seconds, 1)}
            if name != "MediaPipe FaceLandmarker":
                row.update(eye_figures(lm, arkit, ref))
            if truth is not None:
                ap = metrics.eye_aperture(lm)
                row["r with true blink"] = round(-min(metrics.pearson_r(ap[:, e], truth) for e in range(2)), 3)
            rows.append(row)
    cols = ["clip", "frames", "engine", "fps", "aperture r", "blink depth", "depth gap", "iris err % IOD",
            "eyeBlink r", "mesh NME %", "r with true blink"]
    print(f"facemorph backend: {backend}")
    print(table(rows, cols))
    print(f"\nwrote {write_results('landmarks', {'rows': rows, 'backend': backend})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
