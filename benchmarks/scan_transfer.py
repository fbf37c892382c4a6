#!/usr/bin/env python3
"""Dense transfer at scan scale: the ICT head subdivided to ~1.7 M vertices, proxy against full solve.

Ground truth: the ICT-FaceKit head (26,719 vertices, 53 expressions) subdivided by midpoint
subdivision (``igl.upsample``: every triangle into four, new vertices at edge midpoints). The original
vertices keep their indices, and midpoint subdivision is linear, so the true shapes are exact.
Source: 468 ICT face vertices by farthest-point sampling (as ``benchmarks/retarget.py``), the 53
expression deltas restricted to them. Each configuration runs in its own process, timed from the
mesh in memory to the 53 shapes on every vertex (preparation, proxy, factorisation, solve, carry-back),
with the process's peak RSS. Error: mean vertex error over the ICT face region's original vertices,
relative to the mean true displacement, per shape, then averaged (as benchmarks/retarget.py).

Usage: python benchmarks/scan_transfer.py [--full-at 1]   (subdivision levels solved in full too)
       python benchmarks/scan_transfer.py --cli   (the whole command on files, plain and textured)
       python benchmarks/scan_transfer.py --motion   (the motion-transfer table alone, ~30 s)
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import shared_or_skip, table, write_results
from ict import FACE_REGION, load_ict
from retarget import errors, farthest_points

CACHE = Path(__file__).resolve().parent / ".cache"
BLINKS = ("eyeBlink_L", "eyeBlink_R")
ORACLE_NEIGHBOURS = 16
#: Face-region vertices farther than this from the captured face's surface (its 468 vertices on the
#: ICT head, with the canonical triangles) lie past its outline: under the chin, toward the ears, up
#: the forehead (cm).
OUTLINE_CM = 1.0
#: True samples added past the outline in the motion table's information rows: how much of what the
#: captured face cannot see would have to be known for the error goal (<= 10%).
PAST_SAMPLES = (25, 50)
#: Ridge weights tried for the prediction of those samples from the rig's other shapes (the strongest
#: pins them still).
RIDGES = (0.001, 0.01, 0.1, 1.0, 10.0, 1000.0)


def ict_cached(shared: Path) -> dict[str, np.ndarray]:
    src = shared / "ict_facekit" / "generic_neutral_mesh.obj"
    path = CACHE / f"ict_full_{src.stat().st_size}_{src.stat().st_mtime_ns}.npz"
    if not path.is_file():
        rig = load_ict(shared)
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez(path, neutral=rig.neutral, faces=rig.faces, deltas=rig.deltas, names=np.array(rig.names))
    d = np.load(path)
    return {k: d[k] for k in d.files}


def child(levels: int, mode: str, proxy_size: int) -> dict:
    """One configuration, in this process: the numbers as JSON."""
    import igl

    from facemorph.retarget.scan import make_transfer

    shared = shared_or_skip()
    d = ict_cached(shared)
    v, f = d["neutral"], d["faces"]
    for _ in range(levels):
        v, f = igl.upsample(v, f)[:2]
    corr = farthest_points(d["neutral"][:FACE_REGION], 468)
    t0 = time.perf_counter()
    dt = make_transfer(v, f, corr, d["neutral"][corr], proxy=proxy_size if mode == "proxy" else "off")
    pred = dt.transfer(d["deltas"][:, corr])
    seconds = time.perf_counter() - t0
    e, r = errors(pred[:, : len(d["neutral"])], d["deltas"])
    names = [str(n) for n in d["names"]]
    out = {"vertices": len(v), "mode": mode, "seconds": seconds, "peak_rss_gib": resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss / 2**20, "mean_relative": float(r.mean()), "mean_error_mm": float(e.mean()),
        "blink_relative": float(np.mean([r[names.index(b)] for b in BLINKS]))}
    if mode == "proxy":
        out.update({"proxy_vertices": dt.proxy_vertices, "prepare_s": dt.cleaning.seconds,
                    "decimate_s": dt.decimate_seconds, "solve_setup_s": dt.solve_seconds, "map_s": dt.map_seconds,
                    "cleaning": dt.cleaning.as_dict()})
    return out


def local_oracle(neutral: np.ndarray, deltas: np.ndarray, corr: np.ndarray, k: int = ORACLE_NEIGHBOURS) -> np.ndarray:
    """(s, n, 3) on the face region, zero elsewhere: each face-region vertex's deltas as the least-squares
    mix of its ``k`` nearest correspondences' deltas, the weights fitted to the true shapes themselves
    (all 53, three coordinates each). Not a method (it reads the answer): a bound on what any transfer
    that mixes nearby correspondences linearly can reach from these samples."""
    from scipy.spatial import cKDTree

    corr = np.unique(corr)
    _, nn = cKDTree(neutral[corr]).query(neutral[:FACE_REGION], k=k)
    s = len(deltas)
    a = deltas[:, corr][:, nn].transpose(1, 0, 3, 2).reshape(FACE_REGION, 3 * s, k)
    y = deltas[:, :FACE_REGION].transpose(1, 0, 2).reshape(FACE_REGION, 3 * s)
    out = np.zeros_like(deltas)
    for i in range(FACE_REGION):
        w = np.linalg.lstsq(a[i], y[i], rcond=None)[0]
        out[:, i] = (a[i] @ w).reshape(s, 3)
    return out


def outline_distance(neutral: np.ndarray, corr: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(FACE_REGION,) each face-region vertex's distance (cm) to the source mesh (the correspondences
    with the source's triangles)."""
    import igl

    d2 = igl.point_mesh_squared_distance(neutral[:FACE_REGION], neutral[corr], faces)[0]
    return np.sqrt(np.maximum(d2, 0.0))


def source_surface_interpolation(neutral: np.ndarray, deltas: np.ndarray, corr: np.ndarray,
                                 faces: np.ndarray) -> np.ndarray:
    """(s, n, 3) on the face region, zero elsewhere: each face-region vertex's deltas interpolated
    linearly on the source mesh (the correspondences with the source's triangles) at the vertex's
    closest point on it."""
    import igl

    src = neutral[corr]
    _, fi, closest = igl.point_mesh_squared_distance(neutral[:FACE_REGION], src, faces)
    tri = faces[np.asarray(fi, np.int64)]
    w = igl.barycentric_coordinates(np.ascontiguousarray(closest), *(np.ascontiguousarray(src[tri[:, i]])
                                                                     for i in range(3)))
    bad = ~np.isfinite(w).all(axis=1)  # a triangle whose corners share an ICT vertex: its first corner
    w[bad] = [1.0, 0.0, 0.0]
    out = np.zeros_like(deltas)
    out[:, :FACE_REGION] = np.einsum("vc,kvcx->kvx", w, deltas[:, corr][:, tri])
    return out


def with_samples_past(neutral: np.ndarray, corr: np.ndarray, past: np.ndarray, n: int) -> np.ndarray:
    """``corr`` and ``n`` more face-region vertices ``past`` the outline (mask), by farthest-point
    sampling away from ``corr``: where the source would need motion it does not have."""
    pool = np.flatnonzero(past)
    return np.concatenate([corr, pool[farthest_points(neutral[pool], n, taken=neutral[corr])]])


def predicted_from_other_shapes(source: np.ndarray, extra: np.ndarray, names: list[str],
                                ridge: float = 0.1) -> np.ndarray:
    """(s, e, 3) the ``extra`` deltas (s, e, 3) of each shape predicted from its ``source`` deltas
    (s, c, 3) by ridge regression on the other shapes, the shape's left/right twin left out too (a
    prior learned from the rig's other expressions; ``ridge`` relative to the Gram matrix's mean
    diagonal)."""
    x, y = source.reshape(len(source), -1), extra.reshape(len(extra), -1)
    gram_all = x @ x.T  # each shape's Gram matrix is a block of it
    out = np.empty_like(y)
    for i, name in enumerate(names):
        twin = name[:-1] + {"L": "R", "R": "L"}[name[-1]] if name[-2:] in ("_L", "_R") else name
        keep = [j for j, other in enumerate(names) if other not in (name, twin)]
        gram = gram_all[np.ix_(keep, keep)]
        alpha = np.linalg.solve(gram + ridge * np.trace(gram) / len(keep) * np.eye(len(keep)), y[keep])
        out[i] = gram_all[i, keep] @ alpha
    return out.reshape(extra.shape)


def best_prediction(dt, deltas: np.ndarray, corr: np.ndarray, extra: np.ndarray, names: list[str]) -> np.ndarray:
    """(s, n, 3) the transfer ``dt`` (on ``corr`` then ``extra``) with the ``extra`` motion predicted by
    :func:`predicted_from_other_shapes`, at the ridge of :data:`RIDGES` with the lowest true error."""
    best, best_error = None, np.inf
    for ridge in RIDGES:
        pred = dt.transfer(np.concatenate(
            [deltas[:, corr], predicted_from_other_shapes(deltas[:, corr], deltas[:, extra], names, ridge)], axis=1))
        error = errors(pred, deltas)[1].mean()
        if error < best_error:
            best, best_error = pred, error
    return best


def outline_points(pred: np.ndarray, true: np.ndarray, past: np.ndarray) -> float:
    """Of the mean relative error (as :func:`retarget.errors`), the points the vertices ``past`` the
    captured face's outline contribute (face-region mask)."""
    err = np.linalg.norm(pred[:, :FACE_REGION] - true[:, :FACE_REGION], axis=2)
    mag = np.linalg.norm(true[:, :FACE_REGION], axis=2).mean(axis=1)
    return float(100 * np.mean(err[:, past].sum(axis=1) / FACE_REGION / np.maximum(mag, 1e-12)))


def motion_rows(shared: Path) -> list[dict]:
    """Biharmonic against gradient (deformation) transfer onto the 26 k ICT head, with two sources:
    468 farthest-point samples (no triangles: biharmonic only), and ICT sampled in the captured
    face's 468-vertex topology (benchmarks/ict.py), the mesh a capture gives; then bounds and
    information rows, which read the truth: the local oracle, and the motion at a few true samples
    past the captured face's outline, given or predicted from the rig's other shapes."""
    from ict import canonical_correspondences

    from facemorph.canonical import load_canonical_face
    from facemorph.retarget.gradient import GradientTransfer
    from facemorph.retarget.transfer import DeformationTransfer

    d = ict_cached(shared)
    rig = load_ict(shared)
    names = [str(n) for n in d["names"]]
    blinks = [names.index(b) for b in BLINKS]
    fps = farthest_points(d["neutral"][:FACE_REGION], 468)
    canon = canonical_correspondences(rig)
    faces = load_canonical_face().faces
    past = outline_distance(d["neutral"], canon, faces) > OUTLINE_CM
    runs = {
        "biharmonic, 468 farthest-point samples": lambda: DeformationTransfer(
            d["neutral"], d["faces"], fps, d["neutral"][fps]).transfer(d["deltas"][:, fps]),
        "biharmonic, the 468-vertex face topology": lambda: DeformationTransfer(
            d["neutral"], d["faces"], canon, d["neutral"][canon]).transfer(d["deltas"][:, canon]),
        "biharmonic with a hard edge (falloff 1), the 468-vertex face topology": lambda: DeformationTransfer(
            d["neutral"], d["faces"], canon, d["neutral"][canon], falloff=1.0).transfer(d["deltas"][:, canon]),
        "gradient (Sumner-Popovic), the 468-vertex face topology": lambda: GradientTransfer(
            d["neutral"], d["faces"], canon, d["neutral"][canon], faces, np.arange(468)).transfer(
            d["deltas"][:, canon]),
        "linear on the source's own triangles (each vertex at its closest point on the 468-vertex face)":
            lambda: source_surface_interpolation(d["neutral"], d["deltas"], canon, faces),
        f"oracle: {ORACLE_NEIGHBOURS} nearest correspondences mixed by weights fitted to the truth, the "
        "468-vertex face topology": lambda: local_oracle(d["neutral"], d["deltas"], canon),
    }
    with_past = {n: with_samples_past(d["neutral"], canon, past, n) for n in PAST_SAMPLES}
    for n, c in with_past.items():
        runs[f"information: biharmonic, the 468-vertex face topology and {n} true samples past its outline (reads "
             "the truth there)"] = lambda c=c: DeformationTransfer(
            d["neutral"], d["faces"], c, d["neutral"][c]).transfer(d["deltas"][:, c])
    c = with_past[PAST_SAMPLES[0]]
    runs[f"the same {PAST_SAMPLES[0]} samples' motion predicted from the other shapes (ridge regression on the "
         "source's, each shape and its twin left out; the best ridge, read from the truth)"] = \
        lambda: best_prediction(DeformationTransfer(d["neutral"], d["faces"], c, d["neutral"][c]), d["deltas"],
                                canon, c[len(canon):], names)
    rows = []
    for label, fn in runs.items():
        t0 = time.perf_counter()
        pred = fn()
        seconds = time.perf_counter() - t0
        e, r = errors(pred, d["deltas"])
        rows.append({"method, source": label, "mean relative error": f"{100 * r.mean():.1f}%",
                     "median": f"{100 * np.median(r):.1f}%", "blinks": f"{100 * r[blinks].mean():.1f}%",
                     "of it past the face's outline": f"{outline_points(pred, d['deltas'], past):.1f}",
                     "mean error mm": round(float(e.mean()), 3), "s (53 shapes)": round(seconds, 2)})
    print(f"{past.mean():.1%} of the face region's vertices lie over {OUTLINE_CM:g} cm from the captured face's "
          "surface (past its outline)", file=sys.stderr)
    return rows


def write_cli_inputs(folder: Path, shared: Path, levels: int, textured: bool) -> tuple[Path, Path, Path]:
    """The user's files for ``facemorph transfer``: the model (the ICT shapes in the captured face's
    468-vertex topology, benchmarks/ict.py), the pairs CSV (canonical vertex, ICT vertex) and the
    subdivided head as an OBJ, ``textured``: with cylindrical UVs (a seam at the back), an MTL and a
    1024 x 1024 image. In ``folder`` (a temporary one: the head is ICT's, never committed)."""
    import cv2
    import igl
    from ict import canonical_correspondences

    from facemorph.blendshapes import BlendshapeModel
    from facemorph.canonical import load_canonical_face

    d = ict_cached(shared)
    canon = canonical_correspondences(load_ict(shared))
    names = [str(n) for n in d["names"]]
    model = BlendshapeModel(d["neutral"][canon], load_canonical_face().faces, np.ones((1, 468)), ["face"],
                            d["deltas"][:, canon], names, np.zeros(len(names), np.int64)).save(folder / "model.npz")
    pairs = folder / "pairs.csv"
    np.savetxt(pairs, np.c_[np.arange(468), canon], fmt="%d", delimiter=",", header="source_index,target_index",
               comments="")
    v, f = d["neutral"], d["faces"]
    for _ in range(levels):
        v, f = igl.upsample(v, f)[:2]
    obj = folder / "head.obj"
    with open(obj, "w") as fh:
        if textured:
            centre = v.mean(axis=0)
            u = np.arctan2(v[:, 0] - centre[0], v[:, 2] - centre[2]) / (2 * np.pi) + 0.5  # 0.5 at the front
            h = (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])
            cu = u[f]
            wrap = np.ptp(cu, axis=1) > 0.5  # a face across the back: its own copy of the seam
            cu[wrap] = np.where(cu[wrap] < 0.5, cu[wrap] + 1.0, cu[wrap]) * 0.999
            uvs, corner = np.unique(np.stack([cu, h[f]], axis=-1).reshape(-1, 2), axis=0, return_inverse=True)
            image = np.random.default_rng(0).integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / "skin.png"), image)
            (folder / "head.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
            fh.write("mtllib head.mtl\n")
        np.savetxt(fh, v, fmt="v %.6f %.6f %.6f")
        if textured:
            np.savetxt(fh, np.c_[uvs[:, 0], 1 - uvs[:, 1]], fmt="vt %.6f %.6f")
            fh.write("usemtl skin\n")
            c = corner.reshape(-1, 3) + 1
            np.savetxt(fh, np.c_[f[:, 0] + 1, c[:, 0], f[:, 1] + 1, c[:, 1], f[:, 2] + 1, c[:, 2]],
                       fmt="f %d/%d %d/%d %d/%d")
        else:
            np.savetxt(fh, f + 1, fmt="f %d %d %d")
    return model, pairs, obj


def glb_vertex_count(path: Path) -> int:
    """The vertex count of a GLB's first primitive, from its JSON chunk alone (the binary is gigabytes)."""
    import struct

    with open(path, "rb") as fh:
        fh.seek(12)
        length, _kind = struct.unpack("<I4s", fh.read(8))
        doc = json.loads(fh.read(length))
    return int(doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["count"])


#: Runs a command as its only child and prints its peak RSS (kB) and exit status: the CLI's own peak.
PEAK_OF_CHILD = ("import json, resource, subprocess, sys; rc = subprocess.run(sys.argv[1:]).returncode; "
                 "print(json.dumps({'rc': rc, 'peak_kb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))")


def cli_rows(shared: Path, levels: int = 3) -> list[dict]:
    """``facemorph transfer MODEL --target head.obj --correspondences pairs.csv -o out.npz --glb out.glb``
    as a user runs it, plain and textured: wall time, peak RSS, the GLB's vertices and the error of
    the written model (as :func:`child`, the captured face's topology as source)."""
    import tempfile

    from facemorph.retarget.rigs import load_rig

    d = ict_cached(shared)
    names = [str(n) for n in d["names"]]
    rows = []
    for textured in (False, True):
        with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
            folder = Path(tmp)
            model, pairs, obj = write_cli_inputs(folder, shared, levels, textured)
            cmd = [sys.executable, "-m", "facemorph.cli", "transfer", str(model), "--target", str(obj),
                   "--correspondences", str(pairs), "--units", "cm", "-o", str(folder / "out.npz"), "--glb",
                   str(folder / "out.glb")]
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", PEAK_OF_CHILD, *cmd], capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            status = json.loads(proc.stdout.strip().splitlines()[-1])
            if status["rc"] != 0:
                raise SystemExit(f"facemorph transfer failed: {proc.stderr.strip()[-800:]}")
            pred = load_rig(folder / "out.npz").effective_deltas()[:, : len(d["neutral"])]
            _, r = errors(pred, d["deltas"])
            glb_vertices = glb_vertex_count(folder / "out.glb")
            rows.append({"target": f"{'textured ' if textured else ''}OBJ, {obj.stat().st_size / 2**20:.0f} MB",
                         "wall s": round(seconds, 1), "peak RSS GiB": round(status["peak_kb"] / 2**20, 2),
                         "GLB vertices": glb_vertices, "mean relative error": f"{100 * r.mean():.1f}%",
                         "blinks": f"{100 * np.mean([r[names.index(b)] for b in BLINKS]):.1f}%"})
            print(rows[-1], flush=True)
    return rows


def run_child(levels: int, mode: str, proxy_size: int) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", str(levels), mode, str(proxy_size)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{mode} at level {levels} failed: {proc.stderr.strip()[-800:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--full-at", type=int, nargs="*", default=[1], help="subdivision levels also solved in full")
    ap.add_argument("--motion", action="store_true", help="instead: the motion-transfer table alone")
    ap.add_argument("--cli", action="store_true", help="instead: the whole `facemorph transfer` command on files "
                    "of the 1.7 M-vertex head, plain and textured (~5 GB of temporary files)")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(int(args.child[0]), args.child[1], int(args.child[2]))))
        return 0
    shared = shared_or_skip()
    if shared is None:
        return 0
    if args.motion:
        motion = motion_rows(shared)
        print(table(motion, list(motion[0])))
        write_results("scan_transfer_motion", {"motion": motion})
        return 0
    if args.cli:
        CACHE.mkdir(parents=True, exist_ok=True)
        rows = cli_rows(shared)
        print(table(rows, list(rows[0])))
        write_results("scan_transfer_cli", {"rows": rows})
        return 0
    from facemorph.retarget.scan import PROXY_SIZE

    ict_cached(shared)
    configs = [(0, "full", 0)] + [(lv, "full", 0) for lv in args.full_at] + [(1, "proxy", PROXY_SIZE // 4),
                                                                            (3, "proxy", PROXY_SIZE)]
    results = [run_child(*c) for c in configs]
    rows = [{"vertices": r["vertices"], "solve": r["mode"] + (f" ({r['proxy_vertices']} vertices)" if r["mode"] ==
                                                               "proxy" else ""),
             "wall s": round(r["seconds"], 1), "peak RSS GiB": round(r["peak_rss_gib"], 2),
             "mean relative error": f"{100 * r['mean_relative']:.1f}%",
             "blinks": f"{100 * r['blink_relative']:.1f}%", "mean error mm": round(r["mean_error_mm"], 3)}
            for r in results]
    print(table(rows, list(rows[0])))
    big = results[-1]
    print(f"\n1.7 M: prepare {big['prepare_s']:.1f} s, decimate {big['decimate_s']:.1f} s, solve set-up "
          f"{big['solve_setup_s']:.1f} s, map back {big['map_s']:.1f} s; cleaning {big['cleaning']}")
    motion = motion_rows(shared)
    print("\nmotion transfer onto the ICT head (26,719 vertices), the same run:")
    print(table(motion, list(motion[0])))
    write_results("scan_transfer", {"rows": rows, "runs": results, "motion": motion})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
