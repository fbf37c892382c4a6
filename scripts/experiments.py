#!/usr/bin/env python3
"""The blendshape experiments of the paper, as PNG plots, on a real clip through the capture pipeline.

1. ``error_over_time.png``: the generation signal and the fit error over time, the threshold line and
   markers where shapes were added (the paper's Figure 10).
2. ``tolerance_sweep.png``: the paper policy at its tolerances 2, 10 and 50 cm^2, with per-vertex error
   heat maps on the most neutral and the most extreme frame (Figure 11; dark blue 0 to red >= 1 cm).
3. ``lip_gap.png``: closed-lip gap error against the number of shapes, default vs paper policy.

Input: a clip (default: the first of ../shared/data/videos, else the demo clip, made on the fly).
Usage: python scripts/experiments.py [CLIP] [-o OUT_DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from facemorph.blendshapes import GenerationSettings, autogen, fit_sequence  # noqa: E402
from facemorph.capture import CaptureSettings, capture  # noqa: E402
from facemorph.demo import make_demo_clip, plot_error, write_clip  # noqa: E402
from facemorph.metrics import lip_gap_error_mm, rms_mm  # noqa: E402
from facemorph.render import MeshRenderer, error_image  # noqa: E402

TOLERANCES = (2.0, 10.0, 50.0)


def lip_gap_error(model, metric: np.ndarray) -> tuple[float, int]:
    """Mean |reconstructed - observed| inner-lip gap (mm) over frames whose lips are closed."""
    fit = fit_sequence(model, metric)
    recon = model.evaluate(np.nan_to_num(fit.weights.astype(np.float64)))
    return lip_gap_error_mm(recon, metric, model.neutral)


def main(argv=None) -> int:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clip", nargs="?")
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results" / "experiments")
    args = parser.parse_args(argv)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    clip = args.clip
    if clip is None:
        videos = sorted((ROOT.parent / "shared" / "data" / "videos").glob("*.mp4"))
        clip = str(videos[0]) if videos else str(write_clip(Path(tempfile.mkdtemp()) / "demo.mp4", make_demo_clip()))
    session = capture(clip, None, CaptureSettings(keep_landmarks=True))
    plot_error(session, out / "error_over_time.png", session.settings["threshold_mm"])
    metric = session.metric[session.found].astype(np.float64)
    neutral = session.model.neutral
    faces = session.model.faces
    dist = rms_mm(metric, np.broadcast_to(neutral, metric.shape)) / 10.0  # cm
    picks = {"most neutral": int(np.argmin(dist)), "most extreme": int(np.argmax(dist))}

    renderer = MeshRenderer((320, 260))
    rows = []
    for tol in TOLERANCES:
        model, _ = autogen(metric, faces, neutral, GenerationSettings(policy="paper", tolerance_sse=tol))
        fit = fit_sequence(model, metric[list(picks.values())])
        tiles = []
        for (label, i), w in zip(picks.items(), fit.weights, strict=True):
            err = np.linalg.norm(metric[i] - model.evaluate(np.nan_to_num(w.astype(np.float64))), axis=1)
            tiles.append(error_image(renderer, metric[i], faces, err,
                                     f"tol {tol:g} cm2, {model.n_shapes} shapes, {label}"))
        rows.append(np.hstack(tiles))
    cv2.imwrite(str(out / "tolerance_sweep.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    sweeps = (("default", (3.0, 2.0, 1.5, 1.0, 0.7), "o-"), ("paper", (50.0, 20.0, 10.0, 5.0, 2.0), "s--"))
    for policy, sweep, marker in sweeps:
        ks, gaps = [], []
        for value in sweep:
            settings = (GenerationSettings(threshold_mm=value) if policy == "default"
                        else GenerationSettings(policy="paper", tolerance_sse=value))
            model, _ = autogen(metric, faces, neutral, settings)
            gap, _ = lip_gap_error(model, metric)
            ks.append(model.n_shapes)
            gaps.append(gap)
        ax.plot(ks, gaps, marker, label=f"{policy} policy")
    ax.set_xlabel("number of blendshapes")
    ax.set_ylabel("closed-lip gap error (mm)")
    ax.set_title("Lips that should stay closed")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "lip_gap.png")
    names = ", ".join(str(out / n) for n in ("error_over_time.png", "tolerance_sweep.png", "lip_gap.png"))
    print(f"wrote {names} ({Path(clip).name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
