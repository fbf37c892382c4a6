"""A long capture with nothing lost: one hour of synthetic landmarks (108,000 frames at 30 fps) through
geometry, filtering, fitting and generation, with autosaves.

Landmarks come from ``facemorph.synthetic.landmark_stream`` (a moving head performing the expression
fields, pixel noise, 1% no-face gaps), so no video is needed. Reported: resident memory every five
simulated minutes and its growth per frame after the first five minutes, against the session's own
in-memory size per frame (the baseline: what must grow); the model size against its cap; the session
file's bytes per frame; the processing rate. ``--minutes 5`` is the test's version.

Run: ``python benchmarks/long_capture.py [--minutes 60]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def rss_mb() -> float:
    """Current resident set size, MiB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize() / 2**20


def run(minutes: float, fps: float = 30.0, autosave_s: float = 30.0) -> dict:
    from facemorph.capture import CaptureSettings, capture_landmarks
    from facemorph.synthetic import landmark_stream

    marks: list[tuple[float, float, int]] = []
    every = int(5 * 60 * fps) if minutes >= 10 else int(60 * fps)

    def on_frame(cap) -> None:
        n = len(cap._rows)
        if n % every == 0:
            marks.append((n / fps / 60.0, round(rss_mb(), 1), cap.generator.model.n_shapes if cap.generator else 0))

    settings = CaptureSettings(autosave_s=autosave_s)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "long.npz"
        t0 = time.perf_counter()
        start_rss = rss_mb()
        session = capture_landmarks(landmark_stream(minutes * 60.0, fps), (640, 480), out, settings,
                                    on_frame=on_frame, input_name="synthetic")
        wall = time.perf_counter() - t0
        size = out.stat().st_size
    t, k, g = session.n_frames, session.model.n_shapes, len(session.model.group_weights)
    per_frame_mem = 8 + 1 + 1 + 4 * k + 128 + 8 * 4 + 8 * g  # the per-frame columns in memory
    late = [m for m in marks if m[0] >= (5.0 if minutes >= 10 else 3.0)]  # after the buffers fill
    growth = (late[-1][1] - late[0][1]) * 2**20 / ((late[-1][0] - late[0][0]) * 60 * fps) if len(late) > 1 else 0.0
    return {"minutes": minutes, "frames": t, "shapes": k, "max_shapes": settings.max_shapes,
            "faces_found": int(session.found.sum()), "rms_mm_median": float(np.nanmedian(session.rms_mm)),
            "fps": round(t / wall, 1), "wall_s": round(wall, 1), "rss_start_mb": round(start_rss, 1),
            "rss_marks": marks, "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_growth_bytes_per_frame": round(growth, 1),
            "rss_growth_mb_late": round(late[-1][1] - late[0][1], 1) if len(late) > 1 else 0.0,
            "session_bytes_per_frame_in_memory": per_frame_mem,
            "growth_ratio_to_session": round(growth / per_frame_mem, 2),
            "session_file_bytes": size, "session_file_bytes_per_frame": round(size / t, 1),
            "has_landmarks": session.landmarks is not None or session.metric is not None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--json", action="store_true", help="print only the JSON result")
    args = ap.parse_args(argv)
    res = run(args.minutes)
    if args.json:
        print(json.dumps(res))
        return 0
    from common import table, write_results

    rows = [{"minute": f"{m:.0f}", "RSS MiB": f"{r:.1f}", "shapes": s} for m, r, s in res["rss_marks"]]
    print(table(rows, ["minute", "RSS MiB", "shapes"]))
    print(f"{res['frames']} frames at {res['fps']} fps ({res['wall_s']} s); {res['shapes']} shapes (cap "
          f"{res['max_shapes']}); peak RSS {res['peak_rss_mb']} MiB; "
          f"growth {res['rss_growth_bytes_per_frame']} B/frame "
          f"= {res['growth_ratio_to_session']}x the session's {res['session_bytes_per_frame_in_memory']} B/frame; "
          f"session file {res['session_file_bytes'] / 2**20:.1f} MiB ({res['session_file_bytes_per_frame']} B/frame)")
    write_results("long_capture", res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
