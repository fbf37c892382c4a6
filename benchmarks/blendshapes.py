#!/usr/bin/env python3
"""Blendshape generation against ground truth: the ICT-FaceKit rig performed at 468 points.

Ground truth: ICT neutral + sum_j w_j(t) * (expression_j - neutral), sampled at the ICT vertices that
correspond to facemorph's 468-vertex face (benchmarks/ict.py), with random sparse smooth trajectories
(1 to 4 of the 53 shapes active at a time, weights in [0, 1]), Gaussian landmark noise of 0.5 mm per
coordinate, 1500 frames at 30 fps. The model is generated online on the first two thirds; the last
third is held out and fitted with the model frozen. Errors are against the noise-free truth.

Compared in the same run: the default policy, the paper policy (tolerances 2, 10, 50 cm^2) and the
PCA bound (an offline SVD of the training deltas with the same number of shapes, fitted unbounded).

Usage: python benchmarks/blendshapes.py [--frames 1500] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import shared_data, table, write_results
from benchmarks.ict import canonical_correspondences, load_ict
from facemorph.blendshapes import BlendshapeModel, BoundedSolver, GenerationSettings, autogen, fit_sequence
from facemorph.canonical import load_canonical_face
from facemorph.metrics import lip_gap_error_mm, pca_reconstruction, rms_mm
from facemorph.synthetic import sparse_trajectories

NOISE_CM = 0.05


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    data = shared_data()
    if data is None:
        print("skipped: ../shared/data is absent (set FACEMORPH_SHARED to its path)")
        return 0
    rig = load_ict(data)
    idx = canonical_correspondences(rig)
    faces = load_canonical_face().faces
    rng = np.random.default_rng(args.seed)
    t = args.frames
    w = sparse_trajectories(t, len(rig.names), rng, 30.0, max_active=4)
    neutral_true = rig.neutral[idx]
    clean = neutral_true + np.einsum("tk,knc->tnc", w, rig.deltas[:, idx])
    noisy = clean + rng.normal(0, NOISE_CM, clean.shape)
    split = 2 * t // 3
    train, test, test_clean = noisy[:split], noisy[split:], clean[split:]

    rows = []
    runs = [("default", GenerationSettings()), ("default max 30", GenerationSettings(max_shapes=30))]
    runs += [(f"paper sse={tol:g}", GenerationSettings(policy="paper", tolerance_sse=tol)) for tol in (2.0, 10.0, 50.0)]
    models = {}
    for name, settings in runs:
        t0 = time.perf_counter()
        model, _fit = autogen(train, faces, settings=settings)
        gen_s = time.perf_counter() - t0
        held = fit_sequence(model, test)
        recon = model.evaluate(held.weights.astype(np.float64))
        e = rms_mm(recon, test_clean)
        gap, n_closed = lip_gap_error_mm(recon, test_clean, neutral_true)
        models[name] = (model, float(np.median(e)))
        rows.append({"method": name, "shapes": model.n_shapes, "held-out RMS median mm": round(float(np.median(e)), 3),
                     "held-out RMS mean mm": round(float(e.mean()), 3), "p95 mm": round(float(np.quantile(e, 0.95)), 3),
                     "closed-lip gap err mm": round(gap, 3), "closed frames": n_closed,
                     "online us/frame": round(1e6 * gen_s / split, 1)})
    neutral_est = models["default"][0].neutral
    for k in sorted({models[name][0].n_shapes for name in ("default", "default max 30", "paper sse=10")}):
        recon = pca_reconstruction(train, test, neutral_est, k)
        e = rms_mm(recon, test_clean)
        gap, n_closed = lip_gap_error_mm(recon, test_clean, neutral_true)
        rows.append({"method": f"PCA bound k={k}", "shapes": k, "held-out RMS median mm": round(float(np.median(e)), 3),
                     "held-out RMS mean mm": round(float(e.mean()), 3), "p95 mm": round(float(np.quantile(e, 0.95)), 3),
                     "closed-lip gap err mm": round(gap, 3), "closed frames": n_closed, "online us/frame": ""})

    # fit speed at k = 50, n = 468, one core: the true ICT shapes as a frozen model
    k = 50
    model50 = BlendshapeModel(neutral=neutral_true, faces=faces, group_weights=np.ones((1, 468)), group_names=["face"],
                              deltas=rig.deltas[:k, idx], names=rig.names[:k], shape_group=np.zeros(k, np.int64))
    solver = BoundedSolver(model50)
    best = np.inf
    for _ in range(3):
        solver.reset()
        t0 = time.perf_counter()
        for f in test:
            solver.solve(f)
        best = min(best, (time.perf_counter() - t0) / len(test))
    a = model50.effective_deltas().reshape(k, -1).T
    t0 = time.perf_counter()
    for f in test[:40]:
        lsq_linear(a, (f - neutral_true).reshape(-1), bounds=(0, 1))
    lsq = (time.perf_counter() - t0) / 40
    cols = ["method", "shapes", "held-out RMS median mm", "held-out RMS mean mm", "p95 mm", "closed-lip gap err mm",
            "closed frames", "online us/frame"]
    print(table(rows, cols))
    print(f"\nfit at k={k}, n=468: {1e6 * best:.1f} us/frame (best of 3); scipy lsq_linear: {1e6 * lsq:.0f} us/frame "
          f"({lsq / best:.0f}x slower)")
    d, p10 = models["default"], models["paper sse=10"]
    pca_def = next(r for r in rows if r["method"] == f"PCA bound k={d[0].n_shapes}")["held-out RMS median mm"]
    print(f"default / PCA bound at the same k: {d[1] / pca_def:.2f} (target <= 1.25)")
    print(f"default shapes / paper (sse=10) shapes: {d[0].n_shapes}/{p10[0].n_shapes}, "
          f"RMS {d[1]:.3f} vs {p10[1]:.3f} mm")
    path = write_results("blendshapes", {"rows": rows, "fit_us_k50": 1e6 * best, "lsq_linear_us_k50": 1e6 * lsq,
                                         "frames": t, "noise_mm_per_coordinate": NOISE_CM * 10})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
