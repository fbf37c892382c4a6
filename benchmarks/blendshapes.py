#!/usr/bin/env python3
"""The blendshape engine against ground truth and against the PCA bound, on three kinds of data.

Every method runs on every data set in the same run, and every table shows every row:

``ict``
    The ICT-FaceKit rig (53 expressions) at the 468 face points (benchmarks/ict.py), random sparse
    smooth trajectories (1-4 of the 53 shapes active), 0.5 mm landmark noise per coordinate, 1500
    frames: 1000 to learn from, 500 held out. The true count is 53.
``ict-sparse``
    Harder: ICT's neutral varied in identity by a smooth random displacement field (a few mm: a
    different person), 35 of the 53 expressions used, in sparse events with at most 4 active at once,
    0.5 mm noise, 1000 + 500 frames. The true count is 35, and the true rig's own bounded fit is the
    oracle.
``clip:<name>``
    The shared real clips' metric landmarks (the capture's geometry and filter, no rig), first half
    to learn from, second half held out; errors against the observed landmarks (no truth).

Methods: facemorph's default policy (and the same model fitted with signed weights, generated shapes
down to -1: an analysis fit, not an animation one), the paper's policy (tolerances 10 and 50 cm^2), and as
references the PCA bound (an offline SVD of the training frames with as many shapes as the method
kept, fitted unbounded to the held-out frames), the same with the default vertex groups apart (each
group's own components, the strongest k of all: what shapes confined to the groups could reach
without bounds) and, where known, the oracle. Figures: shapes kept, held-out RMS median (mm, against
the clean truth where there is one), its ratios to the two PCA references with the same number of
shapes, the closed-lip gap error (mm), and the generation's cost per training frame (the online pass
and the end of the take's refinement and pruning, over the training frames).
Then the bounded fit's cost per frame at k = 50 against scipy's lsq_linear, in the same run.

Each synthetic set is drawn once per seed (``--seeds``, default 0, 1 and 2: the figures move from
draw to draw by more than the goals' margins, so every table shows every draw).

Usage: python benchmarks/blendshapes.py [--seeds 0,1,2] [--no-clips]
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import shared_clips, shared_data, table, write_results
from benchmarks.ict import canonical_correspondences, load_ict
from benchmarks.landmarks import CACHE
from facemorph.blendshapes import BlendshapeModel, BoundedSolver, GenerationSettings, autogen, fit_sequence
from facemorph.blendshapes.groups import preset_groups
from facemorph.blendshapes.regularise import LIP_FIT_WEIGHT
from facemorph.canonical import load_canonical_face
from facemorph.metrics import group_pca_reconstruction, lip_gap_error_mm, pca_reconstruction, rms_mm
from facemorph.synthetic import sparse_trajectories

NOISE_CM = 0.05
#: The identity variation of ict-sparse: a smooth field of this RMS (cm), length scale IDENTITY_SCALE_CM.
IDENTITY_CM = 0.3
IDENTITY_SCALE_CM = 4.0
SPARSE_SHAPES = 35
#: The signed fit's lower bound for generated shapes (fit_sequence's reverse): a reference row that
#: says how much of the gap to the PCA bound is the sign of its coefficients. From 1 to 3 the
#: held-out figures are the same (2026-12-17).
SIGNED_REVERSE = 1.0
METHODS = {
    "default": GenerationSettings(),
    "default, fitted without the closed-lip term": GenerationSettings(lip_fit=0.0),
    "default, fitted in [0, 1] (no overdrive)": GenerationSettings(overdrive=1.0),
    "default, growth across groups (--join-growth)": GenerationSettings(join_growth=True),
    "paper, tolerance 10 cm^2": GenerationSettings(policy="paper", tolerance_sse=10.0),
    "paper, tolerance 50 cm^2": GenerationSettings(policy="paper", tolerance_sse=50.0),
}


def ict_at_landmarks(data: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """ICT's neutral (468, 3) and deltas (53, 468, 3) at the face points (cached)."""
    import hashlib

    src = data / "ict_facekit" / "generic_neutral_mesh.obj"
    key = hashlib.sha256(f"{src.stat().st_size}{src.stat().st_mtime_ns}".encode()).hexdigest()[:10]
    path = CACHE / f"ict_at_landmarks_{key}.npz"
    if not path.is_file():
        rig = load_ict(data)
        idx = canonical_correspondences(rig)
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez(path, neutral=rig.neutral[idx], deltas=rig.deltas[:, idx], names=np.array(rig.names))
    d = np.load(path)
    return d["neutral"], d["deltas"], [str(n) for n in d["names"]]


def identity_field(neutral: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(468, 3) a smooth random displacement of RMS :data:`IDENTITY_CM`: Gaussian kernels of width
    :data:`IDENTITY_SCALE_CM` around 12 random vertices with random vectors."""
    centres = neutral[rng.choice(len(neutral), 12, replace=False)]
    d2 = ((neutral[:, None] - centres[None]) ** 2).sum(axis=2)
    field = np.exp(-d2 / (2 * IDENTITY_SCALE_CM**2)) @ rng.normal(size=(12, 3))
    return field * IDENTITY_CM / np.sqrt((field**2).sum(axis=1).mean())


def synthetic_sets(data: Path, seed: int) -> dict[str, dict]:
    neutral, deltas, names = ict_at_landmarks(data)
    rng = np.random.default_rng(seed)
    sets = {}
    t = 1500
    w = sparse_trajectories(t, len(names), rng, 30.0, max_active=4)
    clean = neutral + np.einsum("tk,knc->tnc", w, deltas)
    sets["ict"] = {"clean": clean, "noisy": clean + rng.normal(0, NOISE_CM, clean.shape), "neutral": neutral,
                   "true_shapes": len(names), "oracle": (deltas, neutral)}
    person = neutral + identity_field(neutral, rng)
    used = np.sort(rng.choice(len(names), SPARSE_SHAPES, replace=False))
    w = sparse_trajectories(t, SPARSE_SHAPES, rng, 30.0, max_active=4, hold_s=(0.3, 1.2))
    clean = person + np.einsum("tk,knc->tnc", w, deltas[used])
    sets["ict-sparse"] = {"clean": clean, "noisy": clean + rng.normal(0, NOISE_CM, clean.shape), "neutral": person,
                          "true_shapes": SPARSE_SHAPES, "oracle": (deltas[used], person)}
    return sets


def clip_sets(data: Path) -> dict[str, dict]:
    """The shared clips' metric landmarks through the capture's geometry and filter (no rig)."""
    from benchmarks.arkit_rig import clip_inputs
    from facemorph.capture import CaptureSettings, capture_landmarks

    out = {}
    for clip in shared_clips(data):
        lm, _, _, size = clip_inputs(clip, None)
        stream = [(i / 30.0, lm[i]) for i in range(len(lm))]
        s = capture_landmarks(stream, size, settings=CaptureSettings(rig="none", keep_landmarks=True,
                                                                    relax_neutral=False))
        metric = s.metric[s.found].astype(np.float64)
        out[f"clip:{clip.stem.split('_level')[0]}"] = {"clean": metric, "noisy": metric, "neutral": s.model.neutral,
                                         "true_shapes": None, "oracle": None}
    return out


@functools.cache
def group_labels() -> np.ndarray:
    """(468,) int: each vertex's strongest vertex group of the default preset (its soft weights'
    argmax; a preset is defined on the canonical face, so once for every set)."""
    _, weights = preset_groups(GenerationSettings().groups)
    return np.argmax(weights, axis=0)


def pca_bounds(train: np.ndarray, test: np.ndarray, test_clean: np.ndarray, neutral: np.ndarray,
               k: int) -> tuple[float, float]:
    """The held-out RMS medians (mm) of the PCA bound with ``k`` components, whole face and with the
    default vertex groups apart (:func:`facemorph.metrics.group_pca_reconstruction`)."""
    if not k:
        return np.nan, np.nan
    whole = np.median(rms_mm(pca_reconstruction(train, test, neutral, k), test_clean))
    apart = np.median(rms_mm(group_pca_reconstruction(train, test, neutral, group_labels(), k), test_clean))
    return float(whole), float(apart)


def evaluate(name: str, ds: dict, faces: np.ndarray, settings: GenerationSettings | None,
             reverses: tuple[float, ...] = (0.0,)) -> list[dict]:
    """One model generated from the training frames, fitted to the held-out ones once per value of
    ``reverses`` (0: weights >= 0, as exported; above: a signed fit, ``fit_sequence``'s ``reverse``)."""
    noisy, clean = ds["noisy"], ds["clean"]
    split = 2 * len(noisy) // 3 if name.startswith("ict") else len(noisy) // 2
    train, test, test_clean = noisy[:split], noisy[split:], clean[split:]
    t0 = time.perf_counter()
    model, _ = autogen(train, faces, settings=settings)
    online = (time.perf_counter() - t0) / split
    fit_settings = settings or GenerationSettings()
    k = model.n_shapes
    pca, grouped = pca_bounds(train, test, test_clean, model.neutral, k)
    rows = []
    for reverse in reverses:
        held = fit_sequence(model, test, lip_fit=fit_settings.lip_fit, overdrive=fit_settings.overdrive,
                            reverse=reverse)
        recon = model.evaluate(np.nan_to_num(held.weights.astype(np.float64)))
        e = rms_mm(recon, test_clean)
        gap, closed = lip_gap_error_mm(recon, test_clean, ds["neutral"])
        rows.append({"shapes": k, "rms": float(np.median(e)), "pca": pca, "grouped": grouped,
                     "ratio": float(np.median(e) / pca) if k else np.nan, "gap": gap, "closed": closed,
                     "us": 1e6 * online})
    return rows


def oracle_row(name: str, ds: dict, faces: np.ndarray) -> dict:
    deltas, neutral = ds["oracle"]
    k = len(deltas)
    model = BlendshapeModel(neutral, faces, np.ones((1, 468)), ["face"], deltas, [f"s{j}" for j in range(k)],
                            np.zeros(k, np.int64))
    split = 2 * len(ds["noisy"]) // 3
    held = fit_sequence(model, ds["noisy"][split:])
    recon = model.evaluate(held.weights.astype(np.float64))
    e = rms_mm(recon, ds["clean"][split:])
    pca, grouped = pca_bounds(ds["noisy"][:split], ds["noisy"][split:], ds["clean"][split:], neutral, k)
    gap, closed = lip_gap_error_mm(recon, ds["clean"][split:], neutral)
    return {"shapes": k, "rms": float(np.median(e)), "pca": pca, "grouped": grouped,
            "ratio": float(np.median(e) / pca), "gap": gap, "closed": closed, "us": None}


def fit_speed(neutral: np.ndarray, deltas: np.ndarray, faces: np.ndarray, frames: np.ndarray) -> dict:
    """The bounded fit per frame at k = 50 (one core, warm-started as a capture runs it), against
    scipy's lsq_linear on the same frames; and the largest weight difference between the two."""
    from threadpoolctl import threadpool_limits

    k = 50
    model = BlendshapeModel(neutral, faces, np.ones((1, 468)), ["face"], deltas[:k], [f"s{j}" for j in range(k)],
                            np.zeros(k, np.int64))
    solver = BoundedSolver(model, l2=0.0)
    with threadpool_limits(1):
        best = np.inf
        for _ in range(3):
            solver.reset()
            t0 = time.perf_counter()
            for f in frames:
                solver.solve(f)
            best = min(best, (time.perf_counter() - t0) / len(frames))
        many = lips = np.inf
        lip_solver = BoundedSolver(model, l2=0.0, lip_weight=LIP_FIT_WEIGHT)
        for _ in range(3):  # offline: every frame at once, vectorised (the final refit's path)
            t0 = time.perf_counter()
            solver.solve_many(frames)
            many = min(many, (time.perf_counter() - t0) / len(frames))
            t0 = time.perf_counter()
            lip_solver.solve_many(frames)  # the final refit's problem: closed-lip frames with the gap term
            lips = min(lips, (time.perf_counter() - t0) / len(frames))
        a = model.effective_deltas().reshape(k, -1).T
        t0 = time.perf_counter()
        diff = 0.0
        for f in frames[:40]:
            ref = lsq_linear(a, (f - neutral).reshape(-1), bounds=(0, 1), method="bvls", tol=1e-12).x
            diff = max(diff, float(np.abs(solver.solve(f) - ref).max()))
        lsq = (time.perf_counter() - t0) / 40
    return {"us": 1e6 * best, "batch_us": 1e6 * many, "lip_batch_us": 1e6 * lips, "lsq_us": 1e6 * lsq,
            "max_weight_diff": diff}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2",
                        help="draws of the synthetic sets, comma-separated (seed 0's are named ict and "
                             "ict-sparse, the others' 'ict seed S')")
    parser.add_argument("--no-clips", action="store_true", help="the synthetic sets only")
    args = parser.parse_args(argv)
    data = shared_data()
    if data is None:
        print("skipped: ../shared/data is absent (set FACEMORPH_SHARED to its path)")
        return 0
    try:
        seeds = [int(t) for t in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    faces = load_canonical_face().faces
    sets = {}
    for seed in seeds:
        tag = "" if seed == 0 else f" seed {seed}"
        sets.update({f"{name}{tag}": ds for name, ds in synthetic_sets(data, seed).items()})
    first_ict = next(name for name in sets if name.startswith("ict") and not name.startswith("ict-sparse"))
    if not args.no_clips:
        sets.update(clip_sets(data))
    rows = []
    for name, ds in sets.items():
        for method, settings in METHODS.items():
            reverses = (0.0, SIGNED_REVERSE) if method == "default" else (0.0,)
            plain, *signed = evaluate(name, ds, faces, settings, reverses)
            rows.append({"data": name, "method": method, **plain})
            for r in signed:  # the same model
                rows.append({"data": name, "method": f"default, signed fit (weights down to -{SIGNED_REVERSE:g})", **r})
        if ds["oracle"] is not None:
            rows.append({"data": name, "method": "oracle: the true rig, bounded fit", **oracle_row(name, ds, faces)})
        print(f"{name} done", file=sys.stderr)
    out = []
    for r in rows:
        true = sets[r["data"]]["true_shapes"]
        out.append({"data": r["data"], "method": r["method"], "shapes": r["shapes"],
                    "shapes / true": "" if true is None else round(r["shapes"] / true, 2),
                    "held-out RMS median mm": round(r["rms"], 3), "PCA bound (same k) mm": round(r["pca"], 3),
                    "x PCA bound": round(r["ratio"], 2),
                    "PCA, groups apart (same k) mm": round(r["grouped"], 3),
                    "x groups apart": round(r["rms"] / r["grouped"], 2), "lip gap err mm": round(r["gap"], 3),
                    "generation ms/frame": "" if r["us"] is None else round(r["us"] / 1000, 2)})
    print(table(out, list(out[0])))
    neutral, deltas, _ = ict_at_landmarks(data)
    speed = fit_speed(neutral, deltas, faces, sets[first_ict]["noisy"][1000:1300])
    print(f"\nfit at k=50, n=468, one core: {speed['us']:.1f} us/frame (best of 3; all frames at once "
          f"{speed['batch_us']:.1f}, with the closed-lip term {speed['lip_batch_us']:.1f}); scipy lsq_linear (BVLS) "
          f"{speed['lsq_us']:.0f} us/frame ({speed['lsq_us'] / speed['us']:.0f}x slower); largest weight "
          f"difference {speed['max_weight_diff']:.1e}")
    path = write_results("blendshapes", {"rows": out, "fit": speed, "seeds": seeds,
                                         "noise_mm_per_coordinate": NOISE_CM * 10})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
