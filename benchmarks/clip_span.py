#!/usr/bin/env python3
"""Why the real clips stay above the PCA bound: the held-out frames against the training frames' span.

For each shared clip (the capture's geometry and filter, no rig; first half to learn from, second
half held out, as ``benchmarks/blendshapes.py``), the default model is generated on the training half
and the held-out RMS median (mm, against the observed landmarks) is measured for:

- the model's bounded fit (what the blendshape table reports), and its shapes fitted unbounded (plain
  least squares on the effective deltas: the span alone, no box);
- the same number of shapes free to move the whole face, with the model's bounded weights: the
  effective deltas refitted to the training half by alternating the bounded fit and least squares
  (:data:`BOUNDED_ROUNDS` rounds, from the model's own; what the box alone allows, without the
  groups);
- the best signed model with the same shapes' vertex groups: the effective deltas ``W_j (.) D_j`` and
  unbounded weights fitted to the training half by alternating least squares, from the model's own
  shapes and from random ones (:data:`RESTARTS`, :data:`ALS_ROUNDS` rounds each), the lowest
  training error kept (what the groups alone allow, before the box and the growth's choices);
- PCA of the training displacements from the model's neutral with k (the model's count), 2k, 4k and
  every component (the training half's whole span);
- and the share of each of the first six principal components' energy in the default vertex groups
  (the strongest group of each vertex): whether the motions the bound keeps cross the groups.

Usage: python benchmarks/clip_span.py
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.blendshapes import clip_sets, group_labels
from benchmarks.common import shared_data, table, write_results
from facemorph.blendshapes import BlendshapeModel, autogen, fit_sequence
from facemorph.canonical import load_canonical_face
from facemorph.metrics import pca_reconstruction, rms_mm

#: Principal components whose group shares are reported.
COMPONENTS = 6
#: The signed, grouped reference: random starts besides the model's own shapes, and rounds of each.
RESTARTS = 3
ALS_ROUNDS = 100
#: Rounds of the bounded whole-face reference (the bounded fit is the slow half).
BOUNDED_ROUNDS = 8
#: Ridge of the per-vertex delta solve, relative (a vertex that no shape's group reaches stays solvable).
ALS_RIDGE = 1e-9


def unbounded_fit(basis: np.ndarray, frames: np.ndarray, neutral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, n, 3) the least-squares fit of (T, n, 3) frames by (k, 3n) effective deltas, and (T, k) weights."""
    coef = np.linalg.lstsq(basis.T, (frames - neutral).reshape(len(frames), -1).T, rcond=None)[0].T
    return neutral + (coef @ basis).reshape(frames.shape), coef


def grouped_signed(masks: np.ndarray, deltas: np.ndarray, train: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """(k, n, 3) deltas whose effective shapes ``masks[:, :, None] * deltas`` fit ``train`` best with
    unbounded weights: alternating least squares from ``deltas``."""
    x = train - neutral
    k = len(deltas)
    for _ in range(ALS_ROUNDS):
        _, a = unbounded_fit((masks[:, :, None] * deltas).reshape(k, -1), train, neutral)
        ata = a.T @ a
        atx = np.einsum("tk,tnc->knc", a, x)
        g = masks.T[:, :, None] * masks.T[:, None, :] * ata + ALS_RIDGE * np.trace(ata) * np.eye(k)
        deltas = np.linalg.solve(g, masks.T[:, :, None] * atx.transpose(1, 0, 2)).transpose(1, 0, 2)
    return deltas


def whole_face_bounded(model: BlendshapeModel, train: np.ndarray) -> BlendshapeModel:
    """The model's shapes freed of their vertex groups (one group, weight 1 everywhere), their deltas
    refitted to ``train`` by alternating :func:`fit_sequence` (the model's bounds) and least squares."""
    k, n0 = model.n_shapes, model.neutral
    free = BlendshapeModel(neutral=n0, faces=model.faces, group_weights=np.ones((1, model.n_vertices)),
                           group_names=["whole face"], deltas=model.effective_deltas(), names=list(model.names),
                           shape_group=np.zeros(k, np.int64))
    x = (train - n0).reshape(len(train), -1)
    for _ in range(BOUNDED_ROUNDS):
        a = np.nan_to_num(fit_sequence(free, train).weights.astype(np.float64))
        ata = a.T @ a
        deltas = np.linalg.solve(ata + ALS_RIDGE * np.trace(ata) * np.eye(k), a.T @ x)
        free = replace(free, deltas=deltas.reshape(k, -1, 3))
    return free


def median_rms(recon: np.ndarray, frames: np.ndarray) -> float:
    return float(np.median(rms_mm(recon, frames)))


def clip_row(name: str, frames: np.ndarray, faces: np.ndarray) -> dict:
    split = len(frames) // 2
    train, test = frames[:split], frames[split:]
    model, _ = autogen(train, faces)
    k, n0 = model.n_shapes, model.neutral
    held = fit_sequence(model, test)
    bounded = model.evaluate(np.nan_to_num(held.weights.astype(np.float64)))
    unbounded, _ = unbounded_fit(model.effective_deltas().reshape(k, -1), test, n0)
    free = whole_face_bounded(model, train)
    freed = median_rms(free.evaluate(np.nan_to_num(fit_sequence(free, test).weights.astype(np.float64))), test)
    masks = model.group_weights[model.shape_group]
    rng = np.random.default_rng(0)
    starts = [model.deltas] + [0.1 * rng.normal(size=model.deltas.shape) for _ in range(RESTARTS)]
    fitted = [grouped_signed(masks, d, train, n0) for d in starts]
    train_err = [median_rms(unbounded_fit((masks[:, :, None] * d).reshape(k, -1), train, n0)[0], train)
                 for d in fitted]
    best = fitted[int(np.argmin(train_err))]
    grouped = median_rms(unbounded_fit((masks[:, :, None] * best).reshape(k, -1), test, n0)[0], test)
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
            "whole-face shapes, bounded": round(freed, 3),
            "best signed, the same groups": round(grouped, 3),
            "PCA k": round(pca[1], 3), "PCA 2k": round(pca[2], 3), "PCA 4k": round(pca[4], 3),
            "PCA, the whole span": round(median_rms(pca_reconstruction(train, test, n0, full), test), 3),
            "x PCA k (bounded / unbounded / whole-face bounded / best signed)":
                f"{median_rms(bounded, test) / pca[1]:.2f} / {median_rms(unbounded, test) / pca[1]:.2f} / "
                f"{freed / pca[1]:.2f} / {grouped / pca[1]:.2f}",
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
