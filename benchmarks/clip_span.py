#!/usr/bin/env python3
"""Why the real clips stay above the PCA bound: the held-out frames against the training frames' span.

For each shared clip (the capture's geometry and filter, no rig; first half to learn from, second
half held out, as ``benchmarks/blendshapes.py``), the default model is generated on the training half
and the held-out RMS median (mm, against the observed landmarks) is measured for:

- the model's bounded fit (what the blendshape table reports), and its shapes fitted unbounded (plain
  least squares on the effective deltas: the span alone, no box);
- PCA of the training displacements from the model's neutral with k (the model's count), 2k, 4k and
  every component (the training half's whole span);
- and the share of each of the first six principal components' energy in the default vertex groups
  (the strongest group of each vertex): whether the motions the bound keeps cross the groups.

Usage: python benchmarks/clip_span.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.blendshapes import clip_sets, group_labels
from benchmarks.common import shared_data, table, write_results
from facemorph.blendshapes import autogen, fit_sequence
from facemorph.canonical import load_canonical_face
from facemorph.metrics import pca_reconstruction, rms_mm

#: Principal components whose group shares are reported.
COMPONENTS = 6


def median_rms(recon: np.ndarray, frames: np.ndarray) -> float:
    return float(np.median(rms_mm(recon, frames)))


def clip_row(name: str, frames: np.ndarray, faces: np.ndarray) -> dict:
    split = len(frames) // 2
    train, test = frames[:split], frames[split:]
    model, _ = autogen(train, faces)
    k, n0 = model.n_shapes, model.neutral
    held = fit_sequence(model, test)
    bounded = model.evaluate(np.nan_to_num(held.weights.astype(np.float64)))
    basis = model.effective_deltas().reshape(k, -1)
    coef = np.linalg.lstsq(basis.T, (test - n0).reshape(len(test), -1).T, rcond=None)[0]
    unbounded = n0 + (coef.T @ basis).reshape(test.shape)
    full = min(len(train), 3 * train.shape[1])
    pca = {m: median_rms(pca_reconstruction(train, test, n0, min(m * k, full)), test) for m in (1, 2, 4)}
    _, s, vt = np.linalg.svd((train - n0).reshape(len(train), -1), full_matrices=False)
    labels = group_labels()
    shares = []
    for c in range(COMPONENTS):
        comp = vt[c].reshape(-1, 3)
        shares.append([float((comp[labels == g] ** 2).sum()) for g in range(labels.max() + 1)])
    return {"clip": name, "train frames": split, "shapes k": k,
            "model, bounded": round(median_rms(bounded, test), 3),
            "model's shapes, unbounded": round(median_rms(unbounded, test), 3),
            "PCA k": round(pca[1], 3), "PCA 2k": round(pca[2], 3), "PCA 4k": round(pca[4], 3),
            "PCA, the whole span": round(median_rms(pca_reconstruction(train, test, n0, full), test), 3),
            "x PCA k (bounded / unbounded)": f"{median_rms(bounded, test) / pca[1]:.2f} / "
                                             f"{median_rms(unbounded, test) / pca[1]:.2f}",
            "top components' largest group share": " ".join(f"{max(sh):.2f}" for sh in shares),
            "energy of the top components": " ".join(f"{x:.2f}" for x in (s[:COMPONENTS] ** 2 / (s**2).sum())),
            "_shares": shares}


def main(argv: list[str] | None = None) -> int:
    data = shared_data()
    if data is None:
        print("skipped: ../shared/data is absent (set FACEMORPH_SHARED to its path)")
        return 0
    faces = load_canonical_face().faces
    rows = [clip_row(name, ds["noisy"], faces) for name, ds in clip_sets(data).items()]
    columns = [c for c in rows[0] if not c.startswith("_")]
    print(table(rows, columns))
    path = write_results("clip_span", {"rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
