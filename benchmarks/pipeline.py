#!/usr/bin/env python3
"""Whole-pipeline throughput: landmarks, geometry, filtering, fit and generation, on the shared clips.

In one run, per clip: facemorph's full capture with decode excluded (pre-decoded frames) and included
(from the file), ``--live`` on the file (real-time playback: frames dropped), and MediaPipe 0.10.14's
legacy FaceMesh on the same pre-decoded frames, landmarks only (the seed paper's engine; its own venv,
see benchmarks/landmarks.py). The paper reports ~20 frames/s on 8 cores for its pipeline.

Usage: python benchmarks/pipeline.py [--max-frames N]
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
from benchmarks.landmarks import mediapipe_python
from facemorph.capture import capture
from facemorph.sources import Frame, FrameSource, open_source

PAPER_FPS = 20.0


def main(argv=None) -> int:
    args = max_frames_args(__doc__, argv)
    data = shared_or_skip()
    if data is None:
        return 0
    py = mediapipe_python()
    rows = []
    for clip in sorted((data / "videos").glob("*.mp4")):
        decoded = [f for f in open_source(clip, max_frames=args.max_frames)]
        t = len(decoded)
        src = FrameSource(clip.name, 30.0, t, False, iter([Frame(f.image, f.timestamp, f.index) for f in decoded]))
        t0 = time.perf_counter()
        s_mem = capture(src, None)
        fps_mem = t / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        capture(clip, None, max_frames=args.max_frames)
        fps_file = t / (time.perf_counter() - t0)
        live = capture(clip, None, live=True, max_frames=args.max_frames)
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "frames.npy", np.stack([f.image for f in decoded]))
            subprocess.run([str(py), str(ROOT / "benchmarks" / "_mediapipe_worker.py"), str(Path(tmp) / "frames.npy"),
                            str(Path(tmp) / "mp.npz")], check=True, stderr=subprocess.DEVNULL)
            mp_fps = t / float(np.load(Path(tmp) / "mp.npz")["seconds"])
        stages = s_mem.provenance["stats"]["fps_by_stage"]
        rows.append({"clip": clip.name, "frames": t, "shapes": s_mem.model.n_shapes,
                     "facemorph fps (decoded)": round(fps_mem, 1), "facemorph fps (with decode)": round(fps_file, 1),
                     "mediapipe landmarks-only fps": round(mp_fps, 1), "ratio": round(fps_mem / mp_fps, 2),
                     "live dropped": live.provenance["stats"]["dropped"],
                     "stage fps L/G/F": f"{stages['landmarks']}/{stages['geometry']}/{stages['fit']}"})
    cols = ["clip", "frames", "shapes", "facemorph fps (decoded)", "facemorph fps (with decode)",
            "mediapipe landmarks-only fps", "ratio", "live dropped", "stage fps L/G/F"]
    print(table(rows, cols))
    print(f"\nthe paper: ~{PAPER_FPS:g} frames/s on 8 cores")
    print(f"wrote {write_results('pipeline', {'rows': rows, 'paper_fps': PAPER_FPS})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
