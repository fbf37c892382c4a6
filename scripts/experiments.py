#!/usr/bin/env python3
"""The paper's blendshape experiments: the sweep in scripts/experiments.toml, then Figure 11's tiles.

1. The sweep (:mod:`facemorph.sweep`, on Ray): ``results.csv`` and its plots, ``error_over_time.png``
   (the paper's Figure 10: fit error over time, ticks where shapes were added), ``rms_vs_shapes.png``
   (held-out RMS and the closed-lip gap error against the number of shapes, default vs paper policy)
   and ``heatmap.png`` (held-out RMS over settings x clips).
2. ``tolerance_sweep.png``: the paper policy's models from the sweep at tolerances 2, 10 and 50 cm^2,
   per-vertex error heat maps on the most neutral and most extreme frame of the first clip (Figure 11).

Input: the clips the config names (the shared clips); without them, the demo clip, made on the fly.
Usage: python scripts/experiments.py [CONFIG.toml] [-o OUT_DIR]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from facemorph import sweep  # noqa: E402
from facemorph.blendshapes import BlendshapeModel, fit_sequence  # noqa: E402
from facemorph.metrics import rms_mm  # noqa: E402
from facemorph.render import MeshRenderer, error_image  # noqa: E402

TILE_TOLERANCES = ("2.0", "10.0", "50.0")


def main(argv=None) -> int:
    import cv2

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", type=Path, default=Path(__file__).with_suffix(".toml"))
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results" / "experiments")
    args = parser.parse_args(argv)
    config = sweep.load_config(args.config)
    present = [i for i in config.inputs if (config.base / i).exists()]
    if not present:
        from facemorph.demo import make_demo_clip, write_clip

        present = [str(write_clip(Path(tempfile.mkdtemp()) / "demo.mp4", make_demo_clip()))]
    config = replace(config, inputs=present)
    result = sweep.run(config, args.output)
    with open(result.table) as fh:
        rows = list(csv.DictReader(fh))

    # Figure 11: the first clip's extreme and neutral frames under the paper policy's models
    data = sweep.load_input(config.inputs[0], config.base, {})
    metric, faces = data["frames"], data["faces"]
    dist = rms_mm(metric, np.broadcast_to(data["neutral"], metric.shape))
    picks = {"most neutral": int(np.argmin(dist)), "most extreme": int(np.argmax(dist))}
    renderer = MeshRenderer((320, 260))
    tiles_rows = []
    for r in rows:
        if r["input"] != config.inputs[0] or r["policy"] != "paper" or r["tolerance_sse"] not in TILE_TOLERANCES:
            continue
        model = BlendshapeModel.load(args.output / "runs" / f"{r['run']}_model.npz")
        fit = fit_sequence(model, metric[list(picks.values())])
        tiles = []
        for (label, i), w in zip(picks.items(), fit.weights, strict=True):
            err = np.linalg.norm(metric[i] - model.evaluate(np.nan_to_num(w.astype(np.float64))), axis=1)
            tiles.append(error_image(renderer, metric[i], faces, err,
                                     f"tol {float(r['tolerance_sse']):g} cm2, {model.n_shapes} shapes, {label}"))
        tiles_rows.append(np.hstack(tiles))
    written = [*result.plots]
    if tiles_rows:
        written.append(args.output / "tolerance_sweep.png")
        cv2.imwrite(str(written[-1]), cv2.cvtColor(np.vstack(tiles_rows), cv2.COLOR_RGB2BGR))
    print(f"wrote {result.table} and {', '.join(str(p) for p in written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
