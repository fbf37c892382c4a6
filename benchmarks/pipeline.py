#!/usr/bin/env python3
"""Whole-pipeline throughput against three MediaPipe runs, end to end with decode, in one run.

Per clip (the shared clips and the demo clip):

- facemorph's full capture from the file (decode, landmarks, ARKit scores, geometry, filter, gaze,
  fit and generation, the final refinement and refit; start-up included), and the same on
  pre-decoded frames; ``--live`` on the file (real-time playback: frames dropped);
- MediaPipe 0.10.14 from the same file, each decoding it with OpenCV (its own venv, see
  benchmarks/landmarks.py): legacy FaceMesh, FaceMesh with ``refine_landmarks=True``, and the tasks
  FaceLandmarker in VIDEO mode with blendshapes and matrices on.

The goals (the eyes issue): >= 1.0x FaceMesh refined and >= 2.0x FaceLandmarker. Two ratios each:
end to end (facemorph's start-up counted, MediaPipe's graph start-up not: the stricter reading, as
this benchmark always measured) and steady (both without their start-up). Also reported: how
well the personalised model captured the blinks, as the best single shape's correlation with the blink
(FaceLandmarker's mean eyeBlink score on real clips, the known blink weight on the demo).

Usage: python benchmarks/pipeline.py [--max-frames N] [--repeat R]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import demo_clip, shared_clips, shared_data, table, write_results
from benchmarks.landmarks import BLINKS, CACHE, run_mediapipe
from facemorph import metrics
from facemorph.capture import capture
from facemorph.landmarks.networks import resolve_backend
from facemorph.sources import Frame, FrameSource, open_source

PAPER_FPS = 20.0


def best_shape_r(weights: np.ndarray, signal: np.ndarray) -> float:
    """The largest correlation of any single shape's weight with ``signal`` (T,)."""
    rs = [metrics.pearson_r(weights[:, k], signal) for k in range(weights.shape[1])]
    rs = [r for r in rs if np.isfinite(r)]
    return max(rs) if rs else float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=1, help="runs per engine; the best is kept")
    args = parser.parse_args(argv)
    data = shared_data()
    if data is None:
        print("../shared/data is absent (set FACEMORPH_SHARED): only the demo clip is measured")
    clips = [*shared_clips(data), demo_clip(CACHE)]
    backend = resolve_backend()
    rows = []
    for clip in clips:
        decoded = list(open_source(clip, max_frames=args.max_frames))
        t = len(decoded)
        best: dict[str, float] = {}
        session = None

        def keep(key: str, value: float, best: dict[str, float] = best) -> None:
            best[key] = max(best.get(key, -np.inf), value)

        for _ in range(args.repeat):
            src = FrameSource(clip.name, 30.0, t, False, iter([Frame(f.image, f.timestamp, f.index) for f in decoded]))
            t0 = time.perf_counter()
            s_mem = capture(src, None)
            keep("mem", t / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            session = capture(clip, None, max_frames=args.max_frames)
            wall = time.perf_counter() - t0
            keep("file", t / wall)
            keep("file steady", t / (wall - session.provenance["stats"]["startup_s"]))
            for engine in ("facemesh", "refined", "landmarker"):
                ref = run_mediapipe(engine, clip)
                keep(engine, len(ref["landmarks"]) / float(ref["seconds"]))
                keep(f"{engine} startup", -float(ref["startup_seconds"]))  # the smallest start-up
                if engine == "landmarker":
                    fl = ref
        live = capture(clip, None, live=True, max_frames=args.max_frames)
        stages = s_mem.provenance["stats"]["fps_by_stage"]
        if clip.name == "demo_clip.mp4":
            blink = np.load(CACHE / "demo_truth.npz")["weights"][:t, 3]
        else:
            blink = np.nanmean(fl["arkit"][:t, BLINKS], axis=1)
        rows.append({
            "clip": clip.stem[:22], "frames": t, "shapes": session.model.n_shapes,
            "facemorph fps (decoded)": round(best["mem"], 1), "facemorph fps (with decode)": round(best["file"], 1),
            "FaceMesh fps": round(best["facemesh"], 1), "refined fps": round(best["refined"], 1),
            "FaceLandmarker fps": round(best["landmarker"], 1),
            "x FaceMesh": round(best["file"] / best["facemesh"], 2),
            "x refined": round(best["file"] / best["refined"], 2),
            "x FaceLandmarker": round(best["file"] / best["landmarker"], 2),
            "start-up s fm/refined/FL": f"{session.provenance['stats']['startup_s']:.2f}/"
                                        f"{-best['refined startup']:.2f}/{-best['landmarker startup']:.2f}",
            "steady x refined": round(best["file steady"] / best["refined"], 2),
            "steady x FaceLandmarker": round(best["file steady"] / best["landmarker"], 2),
            "live dropped": live.provenance["stats"]["dropped"],
            "stage fps L/A/G/F": f"{stages['landmarks']}/{stages['arkit']}/{stages['geometry']}/{stages['fit']}",
            "blink shape r": round(best_shape_r(session.weights, blink), 3),
        })
    cols = ["clip", "frames", "shapes", "facemorph fps (decoded)", "facemorph fps (with decode)", "FaceMesh fps",
            "refined fps", "FaceLandmarker fps", "x FaceMesh", "x refined", "x FaceLandmarker",
            "start-up s fm/refined/FL", "steady x refined", "steady x FaceLandmarker", "live dropped",
            "stage fps L/A/G/F", "blink shape r"]
    print(f"facemorph backend: {backend}")
    print(table(rows, cols))
    print(f"\nthe paper: ~{PAPER_FPS:g} frames/s on 8 cores")
    print(f"wrote {write_results('pipeline', {'rows': rows, 'paper_fps': PAPER_FPS, 'backend': backend})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
