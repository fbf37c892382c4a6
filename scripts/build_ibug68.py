"""Build data/canonical_face/ibug68.toml: the canonical-face vertex nearest to each iBUG-68 landmark.

The ICT-FaceKit neutral (../shared/data/ict_facekit) carries the 68 iBUG / Multi-PIE landmarks as
vertex indices. The canonical face is aligned to it (similarity from seven landmarks, then trimmed
ICP; benchmarks/ict.py) and each landmark takes the nearest canonical vertex of the matching part:
the jaw outline among the face oval, the eyes among their contours, the outer and inner lips among
their chains; brows and nose among all vertices. Only the resulting indices are committed.

Run: ``python scripts/build_ibug68.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from common import shared_data  # noqa: E402
from ict import align_canonical, load_ict  # noqa: E402

from facemorph.canonical import load_canonical_face  # noqa: E402

# Corners are pinned by meaning (MediaPipe's topology), since the meshes' neutral mouths and eyes
# differ by millimetres: iBUG 36/39 = the subject's right eye outer/inner corner, 42/45 the left eye's
# inner/outer, 48/54 and 60/64 the outer and inner mouth corners, 30 the nose tip.
PINNED = {36: 33, 39: 133, 42: 362, 45: 263, 48: 61, 54: 291, 60: 78, 64: 308, 30: 1}
PARTS = [  # (iBUG landmarks, canonical regions to pick from; None = all vertices)
    (range(0, 17), ("face_oval",)),
    (range(17, 27), None),
    (range(27, 36), None),
    ((37, 38), ("right_eye_upper_lid",)),
    ((40, 41), ("right_eye_lower_lid",)),
    ((43, 44), ("left_eye_upper_lid",)),
    ((46, 47), ("left_eye_lower_lid",)),
    (range(49, 54), ("upper_lip",)),
    (range(55, 60), ("lower_lip",)),
    ((61, 62, 63), ("upper_lip",)),
    ((65, 66, 67), ("lower_lip",)),
]


def main() -> int:
    shared = shared_data()
    if shared is None:
        print("../shared/data is absent: nothing to build from")
        return 1
    rig = load_ict(shared)
    face = load_canonical_face()
    moved = align_canonical(rig)
    out = np.zeros(68, np.int64)
    for rng, regions in PARTS:
        pool = np.arange(len(moved)) if regions is None else np.flatnonzero(face.region_mask(*regions))
        if regions is not None and regions[0].endswith("lip") and rng[0] in (49, 55):
            pool = np.intersect1d(pool, face.regions["lips_outer"])  # the outer chain only
        elif regions is not None and regions[0].endswith("lip"):
            pool = np.intersect1d(pool, face.regions["lips_inner"])
        for i in rng:
            p = rig.neutral[rig.landmarks68[i]]
            out[i] = pool[np.argmin(np.linalg.norm(moved[pool] - p, axis=1))]
    for i, v in PINNED.items():
        out[i] = v
    dist = np.linalg.norm(moved[out] - rig.neutral[rig.landmarks68], axis=1) * 10
    lines = [
        "# iBUG-68 (Multi-PIE) landmark -> canonical-face vertex (0-based, into canonical_face.obj).",
        "# Index i of `vertices` is iBUG landmark i (0-based: 0-16 jaw, 17-26 brows, 27-35 nose, 36-41 the",
        "# subject's right eye, 42-47 left eye, 48-59 outer lips, 60-67 inner lips).",
        "# Built by scripts/build_ibug68.py from the ICT-FaceKit neutral's landmark vertices after aligning",
        "# the canonical face to it; do not edit by hand.",
        f"# Distance from each chosen vertex to the ICT landmark: median {np.median(dist):.1f} mm, "
        f"max {dist.max():.1f} mm.",
        "vertices = [",
    ]
    lines += ["    " + ", ".join(str(v) for v in out[i:i + 17]) + "," for i in range(0, 68, 17)]
    lines.append("]")
    path = ROOT / "data" / "canonical_face" / "ibug68.toml"
    path.write_text("\n".join(lines) + "\n")
    print(f"wrote {path}; median {np.median(dist):.1f} mm, max {dist.max():.1f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
