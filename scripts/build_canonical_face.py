#!/usr/bin/env python3
"""Build data/canonical_face/ from inputs the project may use. Re-runnable; writes only that folder.

Inputs, and where each comes from:
1. Landmark topology (which landmark is which contour): the connection lists in MediaPipe's
   Apache-2.0 wheel, ``mediapipe==0.10.14`` (``mediapipe/python/solutions/face_mesh_connections.py``),
   taken with ``pip download --no-deps`` from PyPI. Only the index chains of the face oval, lips, eyes,
   brows and nose are used; MediaPipe's mesh (OBJ) and tessellation are not.
2. Vertex positions: the project's own landmark network (facemorph.landmarks: MediaPipe
   FaceLandmarker's 478-point network, of which the 468 mesh points) run on real near-neutral faces:
   - scikit-image's ``astronaut.png`` and matplotlib's ``grace_hopper.jpg`` (public domain, in the wheels);
   - when ``--shared`` points at the shared data, the most neutral frames of each clip in
     ``videos/`` (never committed: only the averaged positions are).
3. Metric scale: the mean adult interpupillary distance, :data:`IPD_CM` (Dodgson 2004, "Variation and
   extrema of human interpupillary distance", mean 63.4 mm over 3976 adults, rounded to 6.3 cm).
4. Rigid-alignment weights: from the clips, the landmarks that move least relative to the skull across
   all (expressive) frames; without the clips, the rule-based rigid regions alone.

Usage: python scripts/build_canonical_face.py [--shared ../shared/data] [--out data/canonical_face]
"""

from __future__ import annotations

import argparse
import ast
import logging
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from facemorph.geometry import FaceGeometry  # noqa: E402
from facemorph.landmarks import FaceTracker, track_landmarks  # noqa: E402
from facemorph.procrustes import apply_similarity, weighted_similarity  # noqa: E402
from facemorph.sources import open_source, sample_image  # noqa: E402

log = logging.getLogger("build_canonical_face")

IPD_CM = 6.3
#: The landmark network's mesh points (the iris points 468-477 are not mesh vertices).
MESH_POINTS = 468
MEDIAPIPE_WHEEL = "mediapipe==0.10.14"
#: Neutral frames kept per clip, and the mouth/eye thresholds (fractions of face width) for "neutral".
FRAMES_PER_CLIP = 40
#: Radius of the head's vertical axis behind the face centroid (cm) for the cylindrical unwrap that
#: the triangulation is built in: a head is ~15 cm wide, so ~8 cm flattens the cheeks evenly.
UNWRAP_RADIUS_CM = 8.0
#: Rounds of re-lifting the samples with the perspective camera model (63 degree vertical FOV).
PERSPECTIVE_ROUNDS = 2
#: Vertical field of view assumed for the photos and clips (degrees): their cameras are unknown; 40
#: degrees is a typical webcam or phone at arm's length (MediaPipe's 63 is a wide selfie camera).
SAMPLE_FOV_DEG = 40.0
#: How far the triangulation layout parts the lips (cm); the closed neutral mouth is otherwise degenerate.
MOUTH_OPEN_CM = 0.25
#: Clearance (cm) in the layout between the inner-lip line and a lip vertex pushed out of the hole.
LAYOUT_MARGIN_CM = 0.05


def connection_lists() -> dict[str, list[tuple[int, int]]]:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", "-d", tmp,
                        MEDIAPIPE_WHEEL], check=True)
        wheel = next(Path(tmp).glob("mediapipe-*.whl"))
        with zipfile.ZipFile(wheel) as zf:
            text = zf.read("mediapipe/python/solutions/face_mesh_connections.py").decode()
    out = {}
    for node in ast.parse(text).body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Call) and node.value.args:
            name = node.targets[0].id
            arg = node.value.args[0]
            if isinstance(arg, ast.List):
                out[name] = [tuple(ast.literal_eval(e)) for e in arg.elts]
    return out


def chain(edges: list[tuple[int, int]], start: int | None = None) -> list[int]:
    """Order an edge set that forms one path or loop into a vertex sequence."""
    nbrs: dict[int, list[int]] = {}
    for a, b in edges:
        nbrs.setdefault(a, []).append(b)
        nbrs.setdefault(b, []).append(a)
    ends = [v for v, n in nbrs.items() if len(n) == 1]
    cur = start if start is not None else (min(ends) if ends else min(nbrs))
    seq, prev = [cur], None
    while True:
        nxt = [n for n in nbrs[cur] if n != prev and (n not in seq or (n == seq[0] and len(seq) > 2))]
        if not nxt or nxt[0] == seq[0]:
            return seq
        prev, cur = cur, nxt[0]
        seq.append(cur)


def lifted(landmarks: np.ndarray) -> np.ndarray:
    """Image landmarks (px, y down, z away) -> right-handed 3D, +y up, +z toward the viewer."""
    return landmarks.astype(np.float64) * np.array([1.0, -1.0, -1.0])


def generalized_procrustes(shapes: np.ndarray, weights: np.ndarray | None = None, iters: int = 10) -> np.ndarray:
    """Mean shape of (N, n, 3) after similarity-aligning every shape to it (unit RMS size)."""
    w = np.ones(shapes.shape[1]) if weights is None else weights
    mean = shapes[0] - shapes[0].mean(axis=0)
    for _ in range(iters):
        s, r, t = weighted_similarity(shapes, np.broadcast_to(mean, shapes.shape), w)
        aligned = apply_similarity(shapes, s, r, t)
        new = aligned.mean(axis=0)
        new -= new.mean(axis=0)
        new /= np.sqrt((new**2).sum(axis=1).mean())
        if np.abs(new - mean).max() < 1e-9:
            break
        mean = new
    return mean


def mouth_eye_openness(lm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: inner-lip gap and mean lid gap, as fractions of face width (shared data's measure)."""
    width = np.linalg.norm(lm[:, 234, :2] - lm[:, 454, :2], axis=1)
    mouth = np.linalg.norm(lm[:, 13, :2] - lm[:, 14, :2], axis=1) / width
    eye = (np.linalg.norm(lm[:, 159, :2] - lm[:, 145, :2], axis=1)
           + np.linalg.norm(lm[:, 386, :2] - lm[:, 374, :2], axis=1)) / 2 / width
    return mouth, eye


def collect_faces(shared: Path | None, tracker: FaceTracker) -> tuple[list[tuple], list[str], list[np.ndarray]]:
    """Near-neutral samples (image landmarks, width, height), their provenance, and all clip frames."""
    samples, provenance, clips = [], [], []
    for name in ("astronaut", "grace_hopper"):
        tracker.reset()
        image = sample_image(name)
        r = tracker(image)
        if r.found:
            samples.append((r.landmarks[:MESH_POINTS].astype(np.float64), image.shape[1], image.shape[0]))
            provenance.append(f"sample:{name}")
    videos = sorted((shared / "videos").glob("*.mp4")) if shared else []
    for video in videos:
        tracker.reset()
        track = track_landmarks(open_source(video), tracker)
        lm = track.landmarks[track.found][:, :MESH_POINTS]  # the mesh; the iris points are not vertices
        if len(lm) < 10:
            continue
        clips.append((lm, track.width, track.height))
        mouth, eye = mouth_eye_openness(lm)
        # neutral: mouth closed, eyes open at their typical level; frontal: eye corners level in depth.
        yaw = np.abs(lm[:, 33, 2] - lm[:, 263, 2]) / np.linalg.norm(lm[:, 33, :2] - lm[:, 263, :2], axis=1)
        score = mouth / np.median(mouth + 1e-6) + np.abs(eye - np.median(eye)) / np.median(eye) + 4 * yaw
        keep = np.argsort(score)[:FRAMES_PER_CLIP]
        samples.extend((lm[k].astype(np.float64), track.width, track.height) for k in keep)
        provenance.append(f"{video.name}: {len(keep)} most neutral of {len(lm)} frames")
    return samples, provenance, clips


def symmetry_map(shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left/right vertex map and the symmetrised shape, with the symmetry plane at x = 0."""
    x = shape.copy()
    # start: the plane through the eye-corner midpoint, normal along the eye line
    axis = x[263] - x[33]
    axis /= np.linalg.norm(axis)
    mid = (x[263] + x[33]) / 2
    perm = np.arange(len(x))
    for _ in range(5):
        refl = x - 2 * np.outer((x - mid) @ axis, axis)
        _, perm = linear_sum_assignment(np.linalg.norm(x[:, None] - refl[None], axis=2))
        # perm[i]: the vertex whose reflection lands on i -> the mirror partner of i
        mirrored = refl[perm]
        x = (x + mirrored) / 2
        # re-estimate the plane from partner midpoints and partner differences
        diffs = shape - shape[perm]
        u, _, _ = np.linalg.svd(diffs.T @ diffs)
        axis = u[:, 0] * np.sign(u[:, 0] @ axis)
        mid = x.mean(axis=0)
    return perm, x


def face_frame(shape: np.ndarray, oval: list[int], ipd_eyes: tuple[list[int], list[int]]) -> np.ndarray:
    """Rotate/translate/scale into the face frame: cm, +x subject's left, +y up, +z toward the viewer."""
    x = shape - shape.mean(axis=0)
    ex = x[263] - x[33]
    ex /= np.linalg.norm(ex)
    # frontal direction: normal of the plane best fitting the face outline, made orthogonal to ex
    o = x[oval] - x[oval].mean(axis=0)
    normal = np.linalg.svd(o)[2][2]
    normal -= (normal @ ex) * ex
    normal /= np.linalg.norm(normal)
    if normal @ (x[1] - x[oval].mean(axis=0)) < 0:  # nose tip (1) toward the viewer
        normal = -normal
    ey = np.cross(normal, ex)
    rot = np.stack([ex, ey, normal])
    x = x @ rot.T
    right, left = (x[idx].mean(axis=0) for idx in ipd_eyes)
    x *= IPD_CM / np.linalg.norm(left - right)
    x[:, 0] -= x[:, 0].mean()
    return x - np.array([0.0, x[:, 1].mean(), x[:, 2].mean()])


def point_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    return MplPath(poly).contains_points(points, radius=1e-9)


def unwrap(v3: np.ndarray) -> np.ndarray:
    """Cylindrical unwrap about a vertical axis UNWRAP_RADIUS_CM behind the centroid: (n, 2) cm."""
    zc = v3[:, 2].mean() - UNWRAP_RADIUS_CM
    return np.stack([UNWRAP_RADIUS_CM * np.arctan2(v3[:, 0], v3[:, 2] - zc), v3[:, 1]], axis=1)


def open_mouth_layout(uv: np.ndarray, upper_inner: list[int], lower_inner: list[int]) -> np.ndarray:
    """The 2D layout with the lips parted, so the inner-lip loop is a simple polygon.

    In the neutral mean the inner lips touch (the loop is degenerate). Vertices above the mouth line
    move up and those below move down by up to MOUTH_OPEN_CM, fading with distance from the mouth;
    only the triangulation's layout changes, never the geometry.
    """
    corners = {upper_inner[0], upper_inner[-1]}
    mid_y = np.interp(uv[:, 0], *zip(*sorted((uv[i, 0], uv[i, 1]) for i in upper_inner + lower_inner), strict=False))
    centre = uv[list(corners)].mean(axis=0)
    half_w = np.abs(uv[list(corners), 0] - centre[0]).max()
    side = np.sign(uv[:, 1] - mid_y)
    side[[i for i in upper_inner if i not in corners]] = 1.0
    side[[i for i in lower_inner if i not in corners]] = -1.0
    side[list(corners)] = 0.0
    fall = np.clip(1 - ((uv[:, 0] - centre[0]) / half_w) ** 2, 0, 1) * np.exp(-((uv[:, 1] - mid_y) / 1.5) ** 2)
    out = uv.copy()
    out[:, 1] += side * MOUTH_OPEN_CM * fall
    # Where the lips curl inward, a lip vertex can project inside the inner-lip line: put it just
    # outside, on its own side, so the hole loop bounds no vertex.
    loop = upper_inner + lower_inner[::-1][1:-1]
    inside = point_in_polygon(out, out[loop]) & ~np.isin(np.arange(len(out)), loop)
    for chain_ids, sign in ((upper_inner, 1.0), (lower_inner, -1.0)):
        xs, ys = out[chain_ids, 0], out[chain_ids, 1]
        order = np.argsort(xs)
        fix = inside & (side == sign)
        out[fix, 1] = np.interp(out[fix, 0], xs[order], ys[order]) + sign * LAYOUT_MARGIN_CM
    return out


def unfold_lips(v: np.ndarray, upper_inner: list[int], lower_inner: list[int]) -> tuple[np.ndarray, dict[int, float]]:
    """Move lip vertices that project inside the inner-lip loop out to the nearer lip line.

    The network's neutral mean puts a few lip vertices between the upper and lower inner-lip lines
    (the lip curls inward there), which would fold the surface and leave them inside the mouth hole.
    Each is set LAYOUT_MARGIN_CM beyond the nearer line; returns the vertices and {index: shift, cm}.
    """
    v = v.copy()
    moved: dict[int, float] = {}
    lines = []
    for chain_ids in (upper_inner, lower_inner):
        order = np.argsort(v[chain_ids, 0])
        lines.append((v[chain_ids, 0][order], v[chain_ids, 1][order]))
    lo_x, hi_x = v[upper_inner[0], 0], v[upper_inner[-1], 0]
    for i in sorted(set(range(len(v))) - set(upper_inner) - set(lower_inner)):
        if not min(lo_x, hi_x) < v[i, 0] < max(lo_x, hi_x):
            continue
        up, lo = (float(np.interp(v[i, 0], xs, ys)) for xs, ys in lines)
        if lo < v[i, 1] < up:
            new = up + LAYOUT_MARGIN_CM if up - v[i, 1] <= v[i, 1] - lo else lo - LAYOUT_MARGIN_CM
            moved[i] = round(new - float(v[i, 1]), 4)
            v[i, 1] = new
    return v, moved


def triangulate(v3: np.ndarray, oval: list[int], holes: list[list[int]],
                lips: tuple[list[int], list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Constrained Delaunay (Shewchuk's Triangle via libigl) in a cylindrical unwrap of the face."""
    import igl.triangle

    uv = open_mouth_layout(unwrap(v3), *lips)
    loops = [oval, *holes]
    edges = np.array([(loop[i], loop[(i + 1) % len(loop)]) for loop in loops for i in range(len(loop))], np.int64)
    hole_points = np.array([uv[h].mean(axis=0) for h in holes])
    inside = point_in_polygon(uv, uv[oval])
    on_oval = np.isin(np.arange(len(uv)), oval)
    if not np.all(inside | on_oval):
        raise RuntimeError(f"{np.count_nonzero(~(inside | on_oval))} vertices outside the face oval")
    v2, f, *_ = igl.triangle.triangulate(uv, edges, hole_points, flags="pYYQ")
    if len(v2) != len(uv):
        raise RuntimeError(f"the triangulation added {len(v2) - len(uv)} vertices")
    return f.astype(np.int64), uv


def rigid_weights(mean: np.ndarray, clips: list[np.ndarray], rule: np.ndarray) -> tuple[np.ndarray, str]:
    """Per-vertex weights in [0, 1]: how little each landmark moves relative to the skull."""
    if not clips:
        return rule.astype(np.float64), "rule: forehead, nose bridge and temples (no clips available)"
    w = rule.astype(np.float64)
    for _ in range(3):
        motion = []
        for frames in clips:
            s, r, t = weighted_similarity(frames, np.broadcast_to(mean, frames.shape), w)
            aligned = apply_similarity(frames, s, r, t)
            # per clip, motion about the clip's own mean: identity differences do not count
            motion.append(np.sqrt(((aligned - aligned.mean(axis=0)) ** 2).sum(axis=2).mean(axis=0)))
        m = np.mean(motion, axis=0)
        m0 = np.quantile(m, 0.25)
        w = np.exp(-((m / m0) ** 2))
        w = np.where(w >= 0.05, w, 0.0)
    return w / w.max(), (f"data: exp(-(m/m0)^2) of each landmark's RMS motion m (cm) after alignment, "
                         f"m0 = 25th percentile = {m0:.3f} cm, over {sum(len(c) for c in clips)} clip frames; "
                         "weights under 0.05 set to 0")


def regions_from_layout(v: np.ndarray, c: dict[str, list[int]]) -> dict[str, tuple[list[int], str]]:
    """Named regions, each with the rule that chose it."""
    n = len(v)
    xy = v[:, :2]
    oval = c["face_oval"]
    lips_outer = c["lips_upper_outer"] + c["lips_lower_outer"][::-1]
    lips_inner = c["lips_upper_inner"] + c["lips_lower_inner"][::-1]
    r: dict[str, tuple[list[int], str]] = {}
    r["face_oval"] = (oval, "MediaPipe FACEMESH_FACE_OVAL, ordered as a loop")
    r["lips_outer"] = (lips_outer, "FACEMESH_LIPS outer chains: corner 61 along the upper lip to 291, "
                                   "back along the lower")
    r["lips_inner"] = (lips_inner, "FACEMESH_LIPS inner chains: corner 78 along the upper lip to 308, "
                                   "back along the lower")
    upper_poly = np.array(c["lips_upper_outer"] + c["lips_upper_inner"][::-1])
    lower_poly = np.array(c["lips_lower_outer"] + c["lips_lower_inner"][::-1])
    for name, poly, rule in (("upper_lip", upper_poly, "between the upper outer and upper inner lip chains"),
                             ("lower_lip", lower_poly, "between the lower outer and lower inner lip chains")):
        ids = set(np.flatnonzero(point_in_polygon(xy, xy[poly])).tolist()) | set(poly.tolist())
        r[name] = (sorted(ids), f"vertices on or inside the polygon {rule}")
    for side, eye, brow in (("left", "left_eye", "left_eyebrow"), ("right", "right_eye", "right_eyebrow")):
        upper, lower = c[f"{eye}_upper"], c[f"{eye}_lower"]
        loop = upper + lower[::-1][1:-1]
        r[f"{eye}_contour"] = (loop, f"FACEMESH_{eye.upper()} as a loop: the lid margins of the subject's {side} eye")
        r[f"{eye}_upper_lid"] = (upper, "the upper chain of the eye contour, outer to inner corner")
        r[f"{eye}_lower_lid"] = (lower, "the lower chain of the eye contour, outer to inner corner")
        centre, size = xy[loop].mean(axis=0), np.ptp(xy[loop], axis=0)
        d = np.linalg.norm((xy - centre) / (size * np.array([0.85, 1.6])), axis=1)
        r[f"{eye}_region"] = (sorted(set(np.flatnonzero(d <= 1.0).tolist()) | set(loop)),
                              "the eye contour plus the vertices within an ellipse of 0.85x its width and "
                              "1.6x its height about its centre (lids and the skin around them)")
        r[f"{brow}"] = (c[brow], f"FACEMESH_{brow.upper()}: both chains of the subject's {side} brow")
    brows = r["left_eyebrow"][0] + r["right_eyebrow"][0]
    brow_low = xy[brows, 1].min()
    inside_oval = point_in_polygon(xy, xy[oval]) | np.isin(np.arange(n), oval)
    r["forehead"] = (np.flatnonzero(inside_oval & (xy[:, 1] > xy[brows, 1].max())).tolist(),
                     "inside the face oval and above the highest brow vertex")
    r["nose"] = (sorted(set(c["nose"])), "FACEMESH_NOSE: bridge, tip, alae and the nostrils' base")
    nose = np.array(r["nose"][0])
    half_nose = np.abs(xy[nose, 0]).max()
    mouth_y = xy[[61, 291], 1].mean()
    lower_lid_y = xy[c["left_eye_lower"] + c["right_eye_lower"], 1].min()
    cheek = inside_oval & (xy[:, 1] < lower_lid_y) & (xy[:, 1] > mouth_y) & (np.abs(xy[:, 0]) > half_nose * 1.1)
    cheek &= ~np.isin(np.arange(n), oval)
    for side, sign in (("left", 1), ("right", -1)):
        r[f"{side}_cheek"] = (np.flatnonzero(cheek & (sign * xy[:, 0] > 0)).tolist(),
                              f"inside the oval, below the lower lids, above the mouth corners, beyond 1.1x the "
                              f"nose's half width on the subject's {side} (x {'>' if sign > 0 else '<'} 0)")
    jaw = [i for i in oval if xy[i, 1] < mouth_y]
    r["jaw_line"] = (jaw, "face-oval vertices below the mouth corners' height")
    lid_y = xy[c["left_eye_lower"] + c["right_eye_lower"], 1].mean()
    bridge = np.flatnonzero((np.abs(xy[:, 0]) < 0.9) & (xy[:, 1] > lid_y) & (xy[:, 1] < brow_low))
    r["nose_bridge"] = (bridge.tolist(), "|x| < 0.9 cm, between the lower lids' mean height and the lowest brow vertex")
    temples = [i for i in oval if brow_low - 1.5 < xy[i, 1] < xy[brows, 1].max() + 0.5]
    r["temples"] = (temples, "face-oval vertices from 1.5 cm below the lowest brow vertex to 0.5 cm above the highest")
    return r


def write_toml_lists(path: Path, header: str, items: dict[str, tuple[list, str]]) -> None:
    lines = [f"# {h}" if h else "#" for h in header.strip().splitlines()]
    for name, (values, rule) in items.items():
        lines += ["", f"# {rule}", f"{name} = [", *textwrap_ints(values), "]"]
    path.write_text("\n".join(lines) + "\n")


def textwrap_ints(values, per_line: int = 16) -> list[str]:
    vals = [f"{v}" for v in values]
    return ["    " + ", ".join(vals[i : i + per_line]) + "," for i in range(0, len(vals), per_line)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=ROOT / "data" / "canonical_face")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    shared = args.shared if (args.shared / "videos").is_dir() else None

    conn = connection_lists()
    c = {
        "face_oval": chain(conn["FACEMESH_FACE_OVAL"], 10),
        "nose": sorted({i for e in conn["FACEMESH_NOSE"] for i in e}),
    }
    lips = conn["FACEMESH_LIPS"]
    up_out = {(61, 185), (185, 40), (40, 39), (39, 37), (37, 0), (0, 267), (267, 269), (269, 270),
              (270, 409), (409, 291)}
    up_in = {(78, 191), (191, 80), (80, 81), (81, 82), (82, 13), (13, 312), (312, 311), (311, 310),
             (310, 415), (415, 308)}
    lips_set = set(lips)
    if not (up_out <= lips_set and up_in <= lips_set):
        raise RuntimeError("the upper lip chains are not part of FACEMESH_LIPS: the wheel's topology changed")
    outer = [e for e in lips if set(e) & set(chain(list(up_out), 61)) and e not in up_in]
    c["lips_upper_outer"] = chain(list(up_out), 61)
    c["lips_upper_inner"] = chain(list(up_in), 78)
    lower = [e for e in lips if e not in up_out and e not in up_in]
    low_out = [e for e in lower if not set(e) & {78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308}]
    low_in = [e for e in lower if e not in low_out]
    c["lips_lower_outer"] = chain(low_out, 61)
    c["lips_lower_inner"] = chain(low_in, 78)
    del outer
    for eye, (outer_corner, top) in (("left_eye", (263, 386)), ("right_eye", (33, 159))):
        edges = conn[f"FACEMESH_{eye.upper()}"]
        loop = chain(edges, outer_corner)
        inner_corner = 362 if eye == "left_eye" else 133
        k = loop.index(inner_corner)
        first, second = loop[: k + 1], [*loop[k:], outer_corner][::-1]
        upper, lowr = (first, second) if top in first else (second, first)
        c[f"{eye}_upper"], c[f"{eye}_lower"] = upper, lowr
    for brow in ("left_eyebrow", "right_eyebrow"):
        c[brow] = sorted({i for e in conn[f"FACEMESH_{brow.upper()}"] for i in e})

    tracker = FaceTracker()
    samples, provenance, clips = collect_faces(shared, tracker)
    log.info("neutral samples: %d (%s)", len(samples), "; ".join(provenance))
    eyes = ([*c["right_eye_upper"], *c["right_eye_lower"]], [*c["left_eye_upper"], *c["left_eye_lower"]])
    # First pass: weak perspective (image x, y and the network's z). Then re-lift every sample with
    # the perspective camera model of facemorph.geometry against the current mean and average again:
    # under perspective the face outline, ~8 cm behind the eyes, looks ~15% narrower at 50 cm.
    shapes = np.stack([lifted(lm) for lm, _, _ in samples])
    for rnd in range(1 + PERSPECTIVE_ROUNDS):
        mean = generalized_procrustes(shapes)
        perm, sym = symmetry_map(mean)
        v = face_frame(sym, c["face_oval"], eyes)
        # exact mirror symmetry after the frame change: average with the mirrored partner
        v = (v + v[perm] * np.array([-1.0, 1.0, 1.0])) / 2
        if rnd < PERSPECTIVE_ROUNDS:
            shapes = np.stack([FaceGeometry(w, h, SAMPLE_FOV_DEG, reference=v, rigid_weights=np.ones(len(v)))
                               .solve_sequence(lm).metric[0] for lm, w, h in samples])

    holes = [c["lips_upper_inner"] + c["lips_lower_inner"][::-1][1:-1],
             c["left_eye_upper"] + c["left_eye_lower"][::-1][1:-1],
             c["right_eye_upper"] + c["right_eye_lower"][::-1][1:-1]]
    lips = (c["lips_upper_inner"], c["lips_lower_inner"])
    v, moved = unfold_lips(v, *lips)
    log.info("unfolded lip vertices: %s", moved)
    regions = regions_from_layout(v, c)
    faces, _ = triangulate(v, c["face_oval"], holes, lips)
    rule = np.zeros(len(v), bool)
    rule[regions["forehead"][0] + regions["nose_bridge"][0] + regions["temples"][0]] = True
    clips_face = [FaceGeometry(w, h, reference=v, rigid_weights=rule.astype(np.float64)).solve_sequence(lm).metric
                  for lm, w, h in clips]
    weights, weights_rule = rigid_weights(v, clips_face, rule)

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    header = [
        "facemorph canonical face: 468 vertices in the Face Mesh landmark order (0-based), centimetres,",
        "face frame: +x the subject's left, +y up, +z toward the viewer, origin at the vertex centroid.",
        f"Built by scripts/build_canonical_face.py from {len(samples)} near-neutral faces:",
        *[f"  {p}" for p in provenance],
        f"Scaled to an interpupillary distance of {IPD_CM} cm (eye-contour centres).",
        "Triangles are counter-clockwise seen from the front (+z); holes at the mouth and both eyes.",
    ]
    obj = [f"# {h}" for h in header]
    obj += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    obj += [f"f {a + 1} {b + 1} {d + 1}" for a, b, d in faces]
    (out / "canonical_face.obj").write_text("\n".join(obj) + "\n")

    write_toml_lists(out / "regions.toml", """
facemorph canonical face regions: 0-based vertex indices into canonical_face.obj (the landmark order).
Left/Right are the subject's (left = +x). Chains and loops are ordered; other regions are sorted.
Contours come from the index chains of MediaPipe's face_mesh_connections.py (mediapipe 0.10.14,
Apache-2.0); the other regions are chosen by the geometric rule written above each, on this mesh.
Regenerate with scripts/build_canonical_face.py; do not edit by hand.
""", regions)
    pairs = {"mirror": ([int(p) for p in perm],
                        "mirror[i] = the vertex at i's mirror position (x -> -x); vertices on the midline map "
                        "to themselves. Found by optimal assignment (Hungarian) between the mean shape and its "
                        "reflection about the fitted symmetry plane.")}
    write_toml_lists(out / "symmetry.toml", "Left/right symmetry map of the canonical face (0-based).", pairs)
    nz = np.flatnonzero(weights)
    lines = ["# Rigid-alignment weights in [0, 1] for head-pose Procrustes (0-based vertex index -> weight).",
             f"# Chosen by {weights_rule}.", "# Vertices not listed have weight 0.", "", "[weights]"]
    lines += [f"{i} = {weights[i]:.4f}" for i in nz]
    (out / "rigid_weights.toml").write_text("\n".join(lines) + "\n")
    log.info("wrote %s: %d vertices, %d triangles, %d rigid vertices", out, len(v), len(faces), len(nz))
    return 0


if __name__ == "__main__":
    sys.exit(main())
