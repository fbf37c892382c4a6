#!/usr/bin/env python3
"""Many clips: `facemorph batch` on Ray with 1 and 2 workers against a shell loop of `facemorph capture`.

The data set is the shared clips, each ``--copies`` times under different names (a small data set
of real clips; same content, so the work per copy is the same). All three ways run in the same run,
from the command line, start-up included (the loop pays a process and the networks per clip, the
batch pays Ray's start once and the networks once per worker). Reported: wall time, clips per
minute, frames per second and the ratio to the loop; then a paper estimate for MEAD on 100 nodes
from the measured per-frame cost.

Usage: python benchmarks/batch.py [--copies 3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import shared_clips, shared_data, table, write_results

#: MEAD (Wang et al. 2020), for the estimate: 60 actors; per actor 8 emotions x 3 intensities x 30
#: sentences + 40 neutral sentences, each filmed from 7 views; clips of about 3.5 s at 30 fps.
MEAD_CLIPS = 60 * (8 * 3 * 30 + 40) * 7
MEAD_FRAMES_PER_CLIP = 105
MEAD_MB_PER_CLIP = 1.5


def exe() -> str:
    found = shutil.which("facemorph", path=str(Path(sys.executable).parent))
    return found or "facemorph"


def run_loop(clips: list[Path], out: Path) -> float:
    """A shell loop of `facemorph capture`, one process per clip."""
    out.mkdir(parents=True)
    script = "\n".join(f'"{exe()}" capture "{c}" -o "{out / (c.stem + ".npz")}" --force || true' for c in clips)
    t0 = time.perf_counter()
    subprocess.run(["bash", "-c", script], check=True, capture_output=True)
    return time.perf_counter() - t0


def run_batch(folder: Path, out: Path, workers: int) -> tuple[float, dict]:
    t0 = time.perf_counter()
    proc = subprocess.run([exe(), "batch", str(folder), "-o", str(out), "--workers", str(workers), "--json"],
                          capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"facemorph batch failed: {proc.stderr.strip()[-500:]}")
    return seconds, json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=3, help="times each shared clip is in the data set")
    args = parser.parse_args(argv)
    data = shared_data()
    if data is None:
        print("skipped: ../shared/data is absent (set FACEMORPH_SHARED to its path)")
        return 0
    import cv2

    sources = shared_clips(data)
    frames = {c: int(cv2.VideoCapture(str(c)).get(cv2.CAP_PROP_FRAME_COUNT)) for c in sources}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = tmp / "clips"
        folder.mkdir()
        clips = []
        for k in range(args.copies):
            for c in sources:
                link = folder / f"{c.stem}_copy{k}{c.suffix}"
                shutil.copyfile(c, link)
                clips.append(link)
        total_frames = sum(frames[c] for c in sources) * args.copies
        rows, results = [], {}
        loop = run_loop(clips, tmp / "loop")
        results["loop"] = loop
        for workers in (1, 2):
            seconds, totals = run_batch(folder, tmp / f"batch{workers}", workers)
            if totals["ok"] != len(clips):
                raise SystemExit(f"batch with {workers} workers: {totals}")
            results[f"batch{workers}"] = seconds
        for name, label in (("loop", "shell loop of facemorph capture"), ("batch1", "facemorph batch, 1 worker"),
                            ("batch2", "facemorph batch, 2 workers")):
            s = results[name]
            rows.append({"way": label, "clips": len(clips), "frames": total_frames, "wall s": round(s, 1),
                         "clips/min": round(60 * len(clips) / s, 1), "frames/s": round(total_frames / s, 1),
                         "x loop": round(results["loop"] / s, 2)})
    print(table(rows, list(rows[0])))
    # the estimate: the 2-worker throughput per core, on 100 nodes of this machine's kind (2 cores)
    per_core_fps = total_frames / results["batch2"] / 2
    mead_frames = MEAD_CLIPS * MEAD_FRAMES_PER_CLIP
    nodes, cores = 100, 2
    hours = mead_frames / (per_core_fps * nodes * cores) / 3600
    read_gb = MEAD_CLIPS * MEAD_MB_PER_CLIP / 1000
    estimate = {"mead_clips": MEAD_CLIPS, "mead_frames": mead_frames, "per_core_frames_per_s": round(per_core_fps, 1),
                "nodes": nodes, "cores_per_node": cores, "hours": round(hours, 2),
                "input_gb": round(read_gb), "input_mb_per_s": round(read_gb * 1000 / (hours * 3600), 1)}
    print(f"\nMEAD on {nodes} nodes of {cores} cores: {MEAD_CLIPS} clips, {mead_frames / 1e6:.1f} M frames at "
          f"{per_core_fps:.0f} frames/s per core -> {hours:.1f} h; the clips ({read_gb:.0f} GB) read at "
          f"{estimate['input_mb_per_s']} MB/s in all from shared storage")
    path = write_results("batch", {"rows": rows, "mead_estimate": estimate, "copies": args.copies})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
