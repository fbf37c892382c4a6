"""The verbs between rigs: ``transfer`` (onto any target mesh), ``match`` and ``retarget``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from .common import UserError, emit, log, session_path


def _load_source_model(path: str):
    from ..retarget.rigs import load_rig

    return load_rig(path, units="cm")  # facemorph models and sessions are cm by definition


def _correspondences(args: argparse.Namespace, source, target_v, target_f):
    from ..retarget.rigs import correspondences

    given = [x for x in (args.correspondences, args.landmarks68) if x]
    if len(given) > 1:
        raise UserError("give one of --correspondences, --landmarks68 or --auto")
    return correspondences(source, target_v, target_f, args.correspondences, args.landmarks68)


def cmd_transfer(args: argparse.Namespace) -> int:
    from ..retarget.rigs import load_mesh_cm, transfer_model

    source = _load_source_model(args.model)
    tv, tf, units, tex = load_mesh_cm(args.target, args.units, texture=bool(args.glb))  # one read of the file
    si, ti, info = _correspondences(args, source, tv, tf)
    far_distance = None if args.far_distance is None else float(args.far_distance)
    proxy = args.proxy if args.proxy in ("auto", "off") else _proxy_size(args.proxy)
    if args.method == "gradient" and (args.proxy != "auto" or args.order != 2 or args.far != "still"
                                      or args.falloff is not None):
        raise UserError("--method gradient: --proxy, --order, --far and --falloff belong to the biharmonic solve")
    extra = {"order": args.order, "far": args.far, "proxy": proxy} if args.method == "biharmonic" else {}
    if args.falloff is not None:
        extra["falloff"] = args.falloff
    model, dt = transfer_model(source, tv, tf, si, ti, method=args.method, far_distance=far_distance, **extra)
    written = _save(model, Path(args.output), Path(args.glb) if args.glb else None, tex)
    out = written[0]
    rep = dt.report
    summary = {"written": [str(p) for p in written], "shapes": model.n_shapes, "target_vertices": model.n_vertices,
               "target_units": units, "correspondences": info, "constrained": rep.n_constrained,
               "far": rep.n_far, "free": rep.n_free, "fading": rep.n_fading,
               "factor_seconds": round(rep.factor_seconds, 3), "mesh": rep.mesh.summary()}
    cleaning = getattr(dt, "cleaning", None)
    if cleaning is not None:
        summary.update({"cleaning": cleaning.as_dict(), "proxy_vertices": dt.proxy_vertices})
        for line in cleaning.lines():
            log.info("target: %s", line)
        log.info("solved on a proxy of %d vertices, carried back to all %d", dt.proxy_vertices, model.n_vertices)
    emit(args, summary, f"transferred {model.n_shapes} shapes onto {model.n_vertices} vertices ({info['method']} "
          f"correspondences, {rep.n_far} still/rigid vertices) -> {out}")
    return 0


def _save(model, output: Path, glb: Path | None, tex) -> list[Path]:
    """The transferred model's npz at ``output``, and its GLB at ``glb`` when asked: the npz (a disk-bound
    copy, 2.3 GB at 1.7 M vertices) on a worker thread while the GLB (normals and conversions per
    shape) is made (18-23 -> 13 s for both at 1.7 M vertices). Both are written atomically; if the npz
    fails, the GLB written beside it is removed, as if the npz had failed first."""
    if glb is None:
        return [model.save(output)]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="facemorph-save") as pool:
        saving = pool.submit(model.save, output)
        written = _write_target_glb(glb, model, tex)  # on an error the pool still waits for the npz
    try:
        return [saving.result(), written]
    except BaseException:
        written.unlink(missing_ok=True)
        raise


def _write_target_glb(path: Path, model, tex) -> Path:
    """The transferred rig as GLB, with the target's own UVs and texture ``tex`` when it has them
    (its vertices split at UV seams for glTF: said in the log)."""
    from ..export import write_glb
    from ..export.material import textured
    from ..texture import split_at_seams

    if tex is None:
        return write_glb(path, model)
    source, faces, uv = split_at_seams(model.faces, tex.corner_uv)
    if len(source) != model.n_vertices:
        log.info("GLB: the target's texture (%dx%d) and UVs carried; %d vertices in the GLB for the model's %d "
                 "(split at UV seams; the model keeps its own)", tex.image.shape[1], tex.image.shape[0], len(source),
                 model.n_vertices)
    return write_glb(path, model, material=textured(tex.image, uv), seam_split=(source, faces))


def _proxy_size(text: str) -> int:
    try:
        size = int(text)
    except ValueError:
        size = -1
    if size < 100:
        raise UserError(f"--proxy: expected auto, off or a proxy size >= 100 vertices, got {text!r}")
    return size


def _map_method(args: argparse.Namespace, source, target) -> str:
    """names, examples or geometry: what the user asked for, else by name when the rigs share their
    naming (the ARKit rig of a capture onto an ARKit-named rig), else geometry."""
    from ..retarget.matching import MIN_SHARED_NAMES, shared_names

    asked = [m for m, on in (("names", args.by_name), ("examples", bool(args.examples)),
                             ("geometry", bool(args.auto or args.correspondences or args.landmarks68))) if on]
    if len(asked) > 1:
        raise UserError(f"give one way to match the shapes, got {' and '.join(asked)}")
    if asked:
        return asked[0]
    return "names" if shared_names(source.names, target.names) >= MIN_SHARED_NAMES else "geometry"


def _solve_map(args: argparse.Namespace, source, target):
    from ..retarget.matching import load_examples, match_by_examples, match_by_names
    from ..retarget.rigs import match_rigs

    method = _map_method(args, source, target)
    if method == "names":
        return match_by_names(source.names, target.names)
    if method == "examples":
        x, y = load_examples(args.examples, source.names, target.names)
        return match_by_examples(x, y, source.names, target.names, args.ridge, args.sparsity)
    si, ti, info = _correspondences(args, source, target.neutral, target.faces)
    log.info("matching at %d correspondences (%s)", len(si), info["method"])
    return match_rigs(source, target, si, ti, ridge=args.ridge, sparsity=args.sparsity)


def _map_summary(cmap) -> dict[str, Any]:
    err = cmap.fit_error
    return {"source_shapes": len(cmap.source_names), "target_shapes": len(cmap.target_names),
            "nonzero": int(np.count_nonzero(cmap.matrix > 1e-3)),
            "fit_error": None if err is None else dict(zip(cmap.source_names, np.round(err, 4).tolist(),
                                                           strict=True))}


def cmd_match(args: argparse.Namespace) -> int:
    from ..retarget.mapping import save_map
    from ..retarget.rigs import load_rig

    source = _load_source_model(args.source)
    target = load_rig(args.target_model, args.units)
    cmap = _solve_map(args, source, target)
    out = save_map(args.output, cmap)
    emit(args, {"written": str(out), **_map_summary(cmap)},
          f"conversion map {len(cmap.source_names)} -> {len(cmap.target_names)} shapes -> {out}")
    return 0


def cmd_retarget(args: argparse.Namespace) -> int:
    from ..retarget.mapping import load_map, save_map
    from ..retarget.rigs import load_rig, retarget_session
    from ..session import Session

    session = Session.load(args.session)
    target = load_rig(args.target_model, args.units)
    if args.map:
        if args.examples or args.correspondences or args.landmarks68 or args.auto or args.by_name:
            raise UserError("--map gives the conversion matrix; do not combine it with --examples, --by-name "
                            "or correspondences")
        cmap = load_map(args.map, session.model.names, target.names)
        how = {"map": str(args.map)}
    else:
        how = {"solved": _map_method(args, session.model, target)}
        cmap = _solve_map(args, session.model, target)
        if args.write_map:
            save_map(args.write_map, cmap)
    out = retarget_session(session, cmap, target, how).save(session_path(args.output))
    method = how.get("solved", "map")
    summary = {"written": str(out), "frames": session.n_frames, "method": method, **_map_summary(cmap)}
    driven = int(cmap.aligned_to(session.model.names, list(target.names)).matrix.any(axis=1).sum())
    emit(args, summary, f"retargeted {session.n_frames} frames onto {len(target.names)} target shapes "
          f"({method}: {driven} driven) -> {out}")
    return 0
