#!/usr/bin/env python3
"""Build data/arkit_template/: ICT-FaceKit's ARKit-style expressions sampled at the canonical face.

ICT-FaceKit (USC ICT, MIT licence; ../shared/data/ict_facekit) has a dense neutral head and 53
ARKit-style expression shapes (``*_L`` the subject's left). Each canonical-face vertex gets a point on
ICT's face surface (vertices 0..9408), through correspondences built here once:

1. The canonical face is laid onto the ICT neutral by a similarity from seven landmarks (eye and mouth
   corners, nose tip), refined by trimmed similarity ICP (benchmarks/ict.py).
2. Each vertex takes its closest point on ICT's face surface; vertices that follow the jaw (the lower
   lip and below) only on triangles that follow ICT's jawOpen, the others only off them, so a closed
   mouth's lips do not land on the other lip. ICT's face mesh does not close at the lid margin (its
   eye-opening edge goes from a 1.37 cm gap to 0.91 cm in eyeBlink; lashes and lid meshes outside
   the face close the eye), so the lids are sampled like the rest, and the rig closes each person's
   own lids when it adapts the blink (facemorph.blendshapes.template.close_lids).

Each expression's displacement is read at those points (barycentric), expressed back in the canonical
face's frame (the similarity's rotation and scale), and named as ARKit names them (MediaPipe's names:
``eyeBlinkLeft``; halves that ICT splits and ARKit does not, ``browInnerUp`` and ``cheekPuff``, are
summed). The ICT extras without an ARKit counterpart (``cheekRaiser_L/R``, ``PupilDilate_L/R``) are
left out, and ARKit's ``tongueOut`` has no counterpart in ICT (nor a landmark to see it by).

Writes data/arkit_template/arkit_template.npz (neutral (468, 3) cm, deltas (51, 468, 3) cm, names)
and names.toml (the name map). Run: python scripts/build_arkit_template.py [--shared ../shared/data]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from ict import FACE_REGION, IBUG, JAW_MOVING_CM, align_canonical, load_ict  # noqa: E402

from facemorph.canonical import load_canonical_face  # noqa: E402
from facemorph.landmarks.arkit import ARKIT_NAMES  # noqa: E402
from facemorph.procrustes import weighted_similarity  # noqa: E402

#: ICT shapes with no ARKit counterpart.
ICT_EXTRAS = ("cheekRaiser_L", "cheekRaiser_R", "PupilDilate_L", "PupilDilate_R")
#: ARKit names with no ICT counterpart.
ARKIT_MISSING = ("tongueOut",)


def arkit_name_map(ict_names: list[str]) -> dict[str, list[str]]:
    """ARKit (MediaPipe) name -> the ICT shapes summed into it."""
    side = {"_L": "Left", "_R": "Right"}
    out: dict[str, list[str]] = {}
    for name in ict_names:
        if name in ICT_EXTRAS:
            continue
        base, suffix = (name[:-2], name[-2:]) if name[-2:] in side else (name, "")
        arkit = base + side.get(suffix, "")
        if arkit not in ARKIT_NAMES:  # split in ICT, whole in ARKit
            arkit = base
        if arkit not in ARKIT_NAMES:
            raise ValueError(f"{name}: no ARKit counterpart")
        out.setdefault(arkit, []).append(name)
    return {k: out[k] for k in ARKIT_NAMES if k in out}


def correspondences(rig) -> tuple[np.ndarray, np.ndarray]:
    """Per canonical vertex: (3,) ICT vertex indices and (3,) barycentric weights on the ICT surface."""
    import igl

    face = load_canonical_face()
    src = face.vertices
    moved = align_canonical(rig)
    f = rig.faces[(rig.faces < FACE_REGION).all(axis=1)]
    v = rig.neutral
    jaw_v = np.linalg.norm(rig.deltas[rig.names.index("jawOpen")], axis=1) > JAW_MOVING_CM
    jaw_f = jaw_v[f].mean(axis=1) > 0.5
    mouth_y = src[[61, 291], 1].mean()
    lower = face.region_mask("lower_lip") | (src[:, 1] < mouth_y - 0.3)
    idx = np.zeros((len(src), 3), np.int64)
    bary = np.zeros((len(src), 3))
    for mask, tris in ((lower, f[jaw_f]), (~lower, f[~jaw_f])):
        pts = moved[mask]
        _, fi, cp = igl.point_mesh_squared_distance(pts, v, tris)
        t = tris[fi]
        bary[mask] = igl.barycentric_coordinates(cp, v[t[:, 0]], v[t[:, 1]], v[t[:, 2]])
        idx[mask] = t
    return idx, bary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=ROOT / "data" / "arkit_template")
    args = parser.parse_args(argv)
    rig = load_ict(args.shared)
    idx, bary = correspondences(rig)
    sample = (rig.neutral[idx] * bary[..., None]).sum(axis=1)
    deltas_ict = (rig.deltas[:, idx] * bary[None, ..., None]).sum(axis=2)
    # back into the canonical face's frame: the similarity canonical -> ICT, inverted
    face = load_canonical_face()
    s, rot, t = weighted_similarity(face.vertices, sample, np.ones(len(sample)))
    neutral = ((sample - t) @ rot) / s
    names_map = arkit_name_map(rig.names)
    deltas = np.stack([sum(deltas_ict[rig.names.index(n)] for n in parts) @ rot / s for parts in names_map.values()])
    args.out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out / "arkit_template.npz", neutral=neutral.astype(np.float64),
                        deltas=deltas.astype(np.float32), names=np.array(list(names_map), dtype=np.str_))
    lines = ["# ARKit name (MediaPipe's spelling; Left/Right the subject's) -> the ICT-FaceKit shapes summed into it.",
             "# Built by scripts/build_arkit_template.py; do not edit by hand.",
             f"# Not in ICT, so not in the template: {', '.join(ARKIT_MISSING)}.",
             f"# In ICT but not ARKit, left out: {', '.join(ICT_EXTRAS)}.", "", "[names]"]
    lines += [f'{k} = [{", ".join(chr(34) + p + chr(34) for p in v)}]' for k, v in names_map.items()]
    (args.out / "names.toml").write_text("\n".join(lines) + "\n")
    size = np.linalg.norm(deltas, axis=2).max(axis=1)
    print(f"wrote {args.out}: {len(names_map)} shapes; scale {s:.3f} (canonical cm -> ICT cm); "
          f"largest displacement {size.max():.2f} cm ({list(names_map)[int(size.argmax())]}); "
          f"the canonical-ICT similarity used landmarks {sorted(IBUG)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
