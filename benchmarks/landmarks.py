#!/usr/bin/env python3
"""Landmark-stage throughput and agreement: facemorph (onnxruntime) vs MediaPipe 0.10.14 FaceMesh.

Both engines run on the same pre-decoded frames of each clip in ../shared/data/videos, in one run.
MediaPipe (the seed paper's engine) needs its own OpenCV distribution, so it runs in a separate venv
that this script creates once at benchmarks/.venv-mediapipe (pip install mediapipe==0.10.14).

Reports frames/s for each engine and their ratio, and the agreement with MediaPipe: the normalised
mean error (mean 2D landmark distance / distance between landmarks 33 and 263), median over frames.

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

from benchmarks.common import ROOT, max_frames_args, shared_or_skip, table, write_results
from facemorph.landmarks import FaceTracker
from facemorph.sources import open_source

MP_VENV = ROOT / "benchmarks" / ".venv-mediapipe"
MP_VERSION = "mediapipe==0.10.14"


def mediapipe_python() -> Path:
    py = MP_VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(MP_VENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", MP_VERSION], check=True)
    return py


def run_facemorph(frames: np.ndarray, threads: int) -> tuple[np.ndarray, float]:
    tracker = FaceTracker(threads=threads, flush_denormals=True)  # as the capture runs it
    tracker(frames[0])  # session warm-up, not timed
    tracker.reset()
    out = np.empty((len(frames), 468, 3), np.float32)
    t0 = time.perf_counter()
    for i, image in enumerate(frames):
        out[i] = tracker(image).landmarks
    return out, time.perf_counter() - t0


def nme(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame normalised mean error of a against the reference b (NaN where either has no face)."""
    iod = np.linalg.norm(b[:, 33, :2] - b[:, 263, :2], axis=1)
    return np.linalg.norm(a[:, :, :2] - b[:, :, :2], axis=2).mean(axis=1) / iod


def main(argv=None) -> int:
    args = max_frames_args(__doc__, argv)
    data = shared_or_skip()
    if data is None:
        return 0
    py = mediapipe_python()
    rows = []
    for clip in sorted((data / "videos").glob("*.mp4")):
        frames = np.stack([f.image for f in open_source(clip, max_frames=args.max_frames)])
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "frames.npy", frames)
            subprocess.run([str(py), str(ROOT / "benchmarks" / "_mediapipe_worker.py"),
                            str(Path(tmp) / "frames.npy"), str(Path(tmp) / "mp.npz")], check=True,
                           stderr=subprocess.DEVNULL)
            mp_out = np.load(Path(tmp) / "mp.npz")
            mp_lm, mp_s = mp_out["landmarks"], float(mp_out["seconds"])
        t = len(frames)
        mp_fps = t / mp_s
        for threads in (1, 2):
            lm, s = run_facemorph(frames, threads)
            err = nme(lm, mp_lm)
            ok = np.isfinite(err)
            row = {"clip": clip.name, "frames": t, "size": f"{frames.shape[2]}x{frames.shape[1]}",
                   "facemorph threads": threads, "facemorph fps": round(t / s, 1),
                   "mediapipe fps": round(mp_fps, 1), "ratio": round((t / s) / mp_fps, 2),
                   "NME median %": round(100 * float(np.median(err[ok])), 2) if ok.any() else "n/a",
                   "NME p95 %": round(100 * float(np.quantile(err[ok], 0.95)), 2) if ok.any() else "n/a",
                   "faces fm/mp": f"{int(np.isfinite(lm[:, 0, 0]).sum())}/{int(np.isfinite(mp_lm[:, 0, 0]).sum())}"}
            rows.append(row)
    cols = ["clip", "frames", "size", "facemorph threads", "facemorph fps", "mediapipe fps", "ratio",
            "NME median %", "NME p95 %", "faces fm/mp"]
    print(table(rows, cols))
    path = write_results("landmarks", {"rows": rows})
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
