"""Retargeting against ICT-FaceKit ground truth.

1. Dense transfer. Source: ~468 ICT face vertices picked by farthest-point sampling, each of the 53
   expression deltas restricted to them. Target: the full dense ICT neutral (26,719 vertices), with the
   sampled vertices as known correspondences. All 53 shapes are transferred and compared with ICT's
   true dense shapes on the face region (vertices 0..9408): mean vertex error (mm), relative error
   (error / mean true displacement) and time, against two baselines measured in the same run: the
   nearest correspondence's displacement, and a thin-plate RBF.
2. Whole-expression matching from geometry. ICT expressions sampled at the correspondences are the
   source shapes and the dense ICT rig is the target: the solved conversion matrix should be the
   identity. Reported: the fraction of each column's mass on the right shape.

Run: ``python benchmarks/retarget.py [--samples 468]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import shared_or_skip, table, write_results
from ict import FACE_REGION, load_ict

from facemorph.retarget.matching import match_by_geometry
from facemorph.retarget.transfer import DeformationTransfer


def farthest_points(points: np.ndarray, k: int, seed: int = 0, taken: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``k`` points by farthest-point sampling, starting from a seeded random point, or, given
    ``taken`` (p, 3), from the point farthest from those (samples added to ones already there)."""
    if taken is None:
        chosen = [int(np.random.default_rng(seed).integers(len(points)))]
        dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    else:
        from scipy.spatial import cKDTree

        dist = cKDTree(taken).query(points)[0]
        chosen = [int(np.argmax(dist))]
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[0]], axis=1))
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen, np.int64)


def errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per shape: mean vertex error (mm) and relative error on the face region."""
    err = np.linalg.norm(pred[:, :FACE_REGION] - true[:, :FACE_REGION], axis=2).mean(axis=1) * 10.0
    mag = np.linalg.norm(true[:, :FACE_REGION], axis=2).mean(axis=1) * 10.0
    return err, err / np.maximum(mag, 1e-12)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=468)
    args = ap.parse_args(argv)
    shared = shared_or_skip()
    if shared is None:
        return 0
    from scipy.interpolate import RBFInterpolator
    from scipy.spatial import cKDTree

    rig = load_ict(shared)
    corr = farthest_points(rig.neutral[:FACE_REGION], args.samples)
    src_pts = rig.neutral[corr]
    src_deltas = rig.deltas[:, corr]
    rows = []
    results: dict = {"samples": args.samples, "n_target": len(rig.neutral), "shapes": len(rig.names)}

    t0 = time.perf_counter()
    dt = DeformationTransfer(rig.neutral, rig.faces, corr, src_pts)
    pred = dt.transfer(src_deltas)
    t_bi = time.perf_counter() - t0
    e_bi, r_bi = errors(pred, rig.deltas)

    t0 = time.perf_counter()
    _, nn = cKDTree(src_pts).query(rig.neutral)
    near = src_deltas[:, nn]
    t_nn = time.perf_counter() - t0
    e_nn, r_nn = errors(near, rig.deltas)

    t0 = time.perf_counter()
    rbf = RBFInterpolator(src_pts, src_deltas.transpose(1, 0, 2).reshape(len(corr), -1), kernel="thin_plate_spline")
    rb = rbf(rig.neutral[:FACE_REGION]).reshape(FACE_REGION, len(rig.names), 3).transpose(1, 0, 2)
    t_rbf = time.perf_counter() - t0
    e_rbf, r_rbf = errors(np.concatenate([rb, np.zeros((len(rb), len(rig.neutral) - FACE_REGION, 3))], 1),
                          rig.deltas)

    for name, e, r, t in (("biharmonic (facemorph)", e_bi, r_bi, t_bi), ("nearest correspondence", e_nn, r_nn, t_nn),
                          ("thin-plate RBF", e_rbf, r_rbf, t_rbf)):
        rows.append([name, f"{e.mean():.3f}", f"{100 * r.mean():.1f}%", f"{100 * np.median(r):.1f}%", f"{t:.2f}"])
        results[name] = {"mean_error_mm": float(e.mean()), "mean_relative": float(r.mean()),
                         "median_relative": float(np.median(r)), "seconds": t,
                         "per_shape_relative": dict(zip(rig.names, r.round(4).tolist(), strict=True))}
    best_base = min(r_nn.mean(), r_rbf.mean())
    results["ratio_to_best_baseline"] = float(r_bi.mean() / best_base)
    results["ratio_to_nearest"] = float(r_bi.mean() / r_nn.mean())
    cols = ["method", "mean err mm", "mean rel", "median rel", "s (53 shapes)"]
    print(table([dict(zip(cols, r, strict=True)) for r in rows], cols))
    print(f"ratio to nearest correspondence {r_bi.mean() / r_nn.mean():.2f}, to the better baseline "
          f"{r_bi.mean() / best_base:.2f} (target <= 0.6); "
          f"mean relative {100 * r_bi.mean():.1f}% (target <= 20%); time {t_bi:.2f} s (target <= 5 s)")
    worst = np.argsort(r_bi)[::-1][:5]
    print("worst shapes:", ", ".join(f"{rig.names[i]} {100 * r_bi[i]:.0f}%" for i in worst))

    # whole-expression matching: ICT sampled at the correspondences as the source, ICT dense as target
    t0 = time.perf_counter()
    cmap = match_by_geometry(src_pts, src_deltas, rig.names, rig.neutral, rig.deltas, rig.names, corr)
    t_match = time.perf_counter() - t0
    a = cmap.matrix
    mass = np.diag(a) / np.maximum(a.sum(axis=0), 1e-12)
    results["matching"] = {"mean_mass_on_right": float(mass.mean()), "min_mass_on_right": float(mass.min()),
                           "diag_mean": float(np.diag(a).mean()), "seconds": t_match,
                           "fit_error_mean": float(np.mean(cmap.fit_error))}
    print(f"whole-expression matching: mass on the right shape mean {mass.mean():.3f}, min {mass.min():.3f} "
          f"({rig.names[int(np.argmin(mass))]}); diagonal mean {np.diag(a).mean():.3f}; {t_match:.2f} s")
    write_results("retarget", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
