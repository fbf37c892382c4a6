"""The verbs that show or write a session: ``info``, ``export`` and ``render``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import UserError, emit, make_parent, parse_slice, progress


def cmd_info(args: argparse.Namespace) -> int:
    from ..session import Session

    session = Session.load(args.session)
    if args.json:
        print(json.dumps({**session.summary(), "provenance": session.provenance, "settings": session.settings},
                         sort_keys=True, default=str))
    else:
        print(session.info())
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from ..blendshapes import BlendshapeModel
    from ..export.formats import export
    from ..files import load_npz
    from ..session import Session

    out = Path(args.output)
    data = load_npz(args.session)
    session = Session.load(args.session) if "session_format" in data else None
    model = session.model if session is not None else BlendshapeModel.load(args.session)
    suffixes = {".glb": "glb", ".gltf": "glb", ".csv": "csv", ".usd": "usd", ".usda": "usd"}
    fmt = args.format or suffixes.get(out.suffix.lower())
    if fmt is None:
        raise UserError(f"{out}: give an output ending in .glb, .gltf, .csv, .usd or .usda, "
                        "or --format obj with a folder")
    if args.fps is not None and not args.fps > 0:
        raise UserError(f"--fps: expected > 0 frames/s, got {args.fps}")
    if fmt in ("csv", "livelink", "usd") and session is None:
        raise UserError(f"{args.session}: a model has no animation to write as {fmt}; give a session")
    material = None
    if args.texture == "neutral-frame":
        if session is None:
            raise UserError(f"{args.session}: --texture neutral-frame needs a session (its video and pose)")
        from ..export.material import neutral_frame_texture

        material = neutral_frame_texture(session, args.session)
    make_parent(out if fmt != "obj" else out / "x")
    written = export(out, fmt, model, session, args.fps, material, args.step, args.shapes_only)
    summary = {"format": fmt, "written": [str(p) for p in written], "blendshapes": model.n_shapes,
               "frames": session.n_frames if session is not None else 0}
    emit(args, summary, f"exported {fmt}: {len(written)} file(s) -> {out}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from ..render import render_session
    from ..session import Session

    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise UserError(f"--size: expected WxH in pixels, got {args.size!r}") from None
    if args.max_mm is not None and not args.max_mm > 0:
        raise UserError(f"--max-mm: expected > 0 mm, got {args.max_mm}")
    frames = parse_slice(args.frames, "--frames")
    out = Path(args.output)
    # one .png is the shapes sheet; frames go to an .mp4 or a folder, never to a path named like a file
    view = args.view or ("shapes" if out.suffix.lower() == ".png" else "error")
    if view != "shapes" and out.suffix.lower() not in ("", ".mp4"):
        raise UserError(f"{out}: --view {view} writes frames: give OUT.mp4 or a folder (a .png is for --view shapes)")
    session = Session.load(args.session)
    if view == "error" and session.metric is None:
        raise UserError(f"{args.session}: the error view needs the captured landmarks, which this session did not "
                        "keep: capture with --keep-landmarks, or render --view model or -o shapes.png")
    bar = progress(None, "render")
    target = None
    if args.target_model:
        from ..retarget.rigs import load_rig

        target = load_rig(args.target_model)
    paths = render_session(session, out, view, frames, (w, h), target=target,
                           scale_mm=args.max_mm, colour_map=args.colour_map)
    bar.close()
    summary = {"view": view, "written": len(paths), "output": str(out)}
    emit(args, summary, f"rendered {view} -> {out} ({len(paths)} file(s))")
    return 0
