#!/usr/bin/env python3
"""The personal ARKit rig: does facemorph's Live Link Face output mean what MediaPipe's scores mean?

Per clip (the shared clips and the demo's synthetic clip), on landmarks computed once (cached in
benchmarks/.cache) and fitted by each variant in the same run:

- **facemorph, ARKit rig** (the default capture): the ICT-derived template adapted to the person,
  refined toward the data, correctives on top; its Live Link Face channels as written by ``export``;
- **MediaPipe's scores on the adapted template**: the reference's 52 scores driving the person's
  adapted template (no refinement, no correctives): what a generic network's reading costs in geometry;
- **today's route**: a capture without the rig (the paper's generator), retargeted onto ICT-FaceKit by
  automatic registration and whole-expression matching (``retarget --auto``), as before the rig.

Figures: the correlation of each Live Link channel with MediaPipe FaceLandmarker's score (tasks API,
VIDEO mode, its own venv) over the channels that move in the reference (std > 0.05), as the median,
the blinks (the lower of the two) and the worst; the fit RMS median (mm); the correctives added. On the
demo, each known field's best named channel (jawOpen; mouthSmile*; browInnerUp, browOuterUp*;
eyeBlink*) against the known weight.

Usage: python benchmarks/arkit_rig.py [--max-frames N] [--variants default,score0.3,...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import demo_clip, shared_clips, shared_data, table, write_results
from benchmarks.landmarks import CACHE, run_facemorph, run_mediapipe
from facemorph import metrics
from facemorph.blendshapes.template import load_arkit_template
from facemorph.capture import CaptureSettings, capture_landmarks
from facemorph.export.livelink import ARKIT_52
from facemorph.landmarks.arkit import ARKIT_NAMES
from facemorph.sources import open_source

#: Settings of each facemorph variant (CaptureSettings fields).
VARIANTS = {
    "default": {},
    "geometry alone": {"score_prior": 0.0},
    "score prior 0.5": {"score_prior": 0.5},
    "similarity transfer": {"rig_transfer": "similarity"},
    "threshold 2 mm": {"threshold_mm": 2.0},
    "neutral as captured": {"relax_neutral": False},
}
#: A channel "moves" in the reference when its score's std passes this.
MOVING_STD = 0.05
#: The demo's fields and the named channels that stand for each.
DEMO_CHANNELS = {"jaw_open": ("jawOpen",), "smile": ("mouthSmileLeft", "mouthSmileRight"),
                 "brow_raise": ("browInnerUp", "browOuterUpLeft", "browOuterUpRight"),
                 "blink": ("eyeBlinkLeft", "eyeBlinkRight")}


def livelink(session) -> np.ndarray:
    """(T, 52) the session's Live Link Face ARKit columns, as export writes them (NaN where no face)."""
    from facemorph.export.livelink import livelink_values

    return livelink_values(session)


def reference_columns(arkit: np.ndarray) -> np.ndarray:
    """(T, 52) MediaPipe's scores in Live Link Face's column order (TongueOut: NaN, MediaPipe has none)."""
    from facemorph.names import name_key as canonical_name

    index = {canonical_name(n): i for i, n in enumerate(ARKIT_NAMES)}
    out = np.full((len(arkit), len(ARKIT_52)), np.nan)
    for j, name in enumerate(ARKIT_52):
        i = index.get(canonical_name(name))
        if i is not None:
            out[:, j] = arkit[:, i]
    return out


def meaning(ours: np.ndarray, ref: np.ndarray) -> dict:
    """Correlations over the channels that move in the reference."""
    moving = [j for j in range(ref.shape[1]) if np.nanstd(ref[:, j]) > MOVING_STD]
    rs = {ARKIT_52[j]: metrics.pearson_r(ours[:, j], ref[:, j]) for j in moving}
    vals = np.array([v if np.isfinite(v) else 0.0 for v in rs.values()])
    blink = [rs.get(n, np.nan) for n in ("EyeBlinkLeft", "EyeBlinkRight")]
    worst = min(rs, key=lambda n: rs[n] if np.isfinite(rs[n]) else -2) if rs else ""
    return {"moving": len(moving), "median r": round(float(np.median(vals)), 3) if len(vals) else None,
            "blink r": round(float(np.nanmin(blink)), 3), "worst": f"{worst} {rs.get(worst, np.nan):.2f}",
            "_rs": rs}


def template_rms(session, ref_arkit: np.ndarray) -> float:
    """RMS median (mm) of MediaPipe's scores driving the person's adapted template (no correctives)."""
    from facemorph.blendshapes.template import arkit_rig

    model, _ = arkit_rig(session.model.neutral, session.model.faces)
    col = [ARKIT_NAMES.index(n) for n in model.names]
    ok = session.found & np.isfinite(ref_arkit).all(axis=1) & np.isfinite(session.metric[:, 0, 0])
    recon = model.evaluate(ref_arkit[ok][:, col].astype(np.float64))
    return float(np.median(metrics.rms_mm(recon, session.metric[ok].astype(np.float64))))


def todays_route(lm, arkit, size, ict_model, ict_index) -> np.ndarray:
    """The capture without the rig, retargeted onto ICT by matching (retarget --auto): (T, 52)."""
    from facemorph.retarget.rigs import match_rigs, retarget_session

    s = capture_landmarks(zip(np.arange(len(lm)) / 30.0, lm, arkit, strict=True), size, rig="none")
    cmap = match_rigs(s.model, ict_model, np.arange(s.model.n_vertices), ict_index)
    return livelink(retarget_session(s, cmap, ict_model))


def clip_inputs(clip: Path, max_frames: int | None):
    """The clip's landmarks and ARKit scores from facemorph's landmark stage, and MediaPipe
    FaceLandmarker's scores, computed once per clip, landmark models and frame count (cached)."""
    import hashlib

    from facemorph.models import MODELS

    key = hashlib.sha256(f"{clip.name}{clip.stat().st_size}{max_frames}{MODELS['face_landmarks_detector'].onnx_sha256}"
                         .encode()).hexdigest()[:12]
    path = CACHE / f"rig_inputs_{clip.stem[:20]}_{key}.npz"
    if not path.is_file():
        frames = np.stack([f.image for f in open_source(clip, max_frames=max_frames)])
        lm, arkit, _ = run_facemorph(frames, "face_landmarks_detector")
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "f.npy", frames)
            ref_arkit = run_mediapipe("landmarker", Path(tmp) / "f.npy")["arkit"]
        np.savez(path, lm=lm, arkit=arkit, ref=ref_arkit, size=np.array([frames.shape[2], frames.shape[1]]))
    d = np.load(path)
    return d["lm"], d["arkit"], d["ref"], (int(d["size"][0]), int(d["size"][1]))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, from: " + ", ".join(VARIANTS))
    parser.add_argument("--no-baselines", action="store_true", help="skip today's route (it loads ICT)")
    args = parser.parse_args(argv)
    data = shared_data()
    if data is None:
        print("../shared/data is absent (set FACEMORPH_SHARED): only the demo clip, and no ICT baseline")
    clips = [*shared_clips(data), demo_clip(CACHE)]
    ict = None
    if data is not None and not args.no_baselines:
        from facemorph.retarget.rigs import correspondences, load_rig

        ict_model = load_rig(data / "ict_facekit")
        tpl = load_arkit_template()
        from facemorph.blendshapes import BlendshapeModel
        from facemorph.canonical import load_canonical_face

        src = BlendshapeModel(tpl.neutral, load_canonical_face().faces, np.ones((1, 468)), ["face"])
        _, ict_index, _ = correspondences(src, ict_model.neutral, ict_model.faces,
                                          landmarks68=data / "ict_facekit" / "vertex_indices.json")
        ict = (ict_model, ict_index)
    rows = []
    for clip in clips:
        lm, arkit, ref_arkit, size = clip_inputs(clip, args.max_frames)
        ref = reference_columns(ref_arkit)
        truth = np.load(CACHE / "demo_truth.npz") if clip.name == "demo_clip.mp4" else None
        stream = list(zip(np.arange(len(lm)) / 30.0, lm, arkit, strict=True))
        for name in args.variants.split(","):
            settings = CaptureSettings(keep_landmarks=True, **VARIANTS[name])
            s = capture_landmarks(stream, size, settings=settings)
            ours = livelink(s)
            m = meaning(ours, ref)
            row = {"clip": clip.stem[:22], "variant": f"facemorph rig ({name})", "moving": m["moving"],
                   "median r": m["median r"], "blink r": m["blink r"], "worst": m["worst"],
                   "RMS mm": round(s.summary()["rms_mm_median"], 3),
                   "correctives": sum(n.startswith("corrective_") for n in s.model.names)}
            if truth is not None:
                w = truth["weights"][: s.n_frames]
                fields = list(truth["names"])
                best = []
                for field, channels in DEMO_CHANNELS.items():
                    j = fields.index(field)
                    best.append(max(metrics.pearson_r(s.weights[:, s.model.names.index(c)], w[:, j])
                                    for c in channels if c in s.model.names))
                row["demo fields r (jaw/smile/brow/blink)"] = "/".join(f"{b:.2f}" for b in best)
            rows.append(row)
            if name == "default":
                rows.append({"clip": clip.stem[:22], "variant": "MediaPipe scores on the adapted template",
                             "median r": 1.0, "blink r": 1.0, "RMS mm": round(template_rms(s, ref_arkit), 3),
                             "correctives": 0})
        if ict is not None:
            m = meaning(todays_route(lm, arkit, size, *ict), ref)
            rows.append({"clip": clip.stem[:22], "variant": "today: no rig, retarget --auto onto ICT",
                         "moving": m["moving"], "median r": m["median r"], "blink r": m["blink r"],
                         "worst": m["worst"]})
    cols = ["clip", "variant", "moving", "median r", "blink r", "worst", "RMS mm", "correctives",
            "demo fields r (jaw/smile/brow/blink)"]
    print(table(rows, cols))
    print(f"\nwrote {write_results('arkit_rig', {'rows': rows})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
