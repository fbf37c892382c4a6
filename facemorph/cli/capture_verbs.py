"""The verbs that read video: ``landmarks``, ``capture`` (and ``fit`` with a session), ``batch``,
``sweep`` and ``demo``; the capture settings made from their flags."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .common import FLAG_OF, UserError, emit, flag_error, log, make_parent, progress, session_path

if TYPE_CHECKING:
    from ..capture import CaptureSettings


def _make_tracker(args: argparse.Namespace):
    from ..landmarks import FaceTracker

    return FaceTracker(max_faces=1, orientation=args.orientation, threads=args.threads,
                       backend=getattr(args, "backend", None))


def run_landmarks(input_spec: str, output: Path, preview: Path | None, args: argparse.Namespace) -> dict[str, Any]:
    """The landmarks job: track, optionally add metric geometry, save, and return the summary."""
    from ..canonical import load_canonical_face
    from ..files import save_npz
    from ..landmarks import track_landmarks
    from ..preview import VideoWriter, draw_eyes, draw_landmarks, mesh_edges
    from ..sources import open_source

    source = open_source(input_spec, rotate=args.rotate, mirror=args.mirror, max_frames=args.max_frames)
    tracker = _make_tracker(args)
    edges = mesh_edges(load_canonical_face().faces) if preview is not None else None
    writer: list[VideoWriter] = []
    bar = progress(source.frame_count, "landmarks")

    def on_frame(frame, result) -> None:
        bar.update(1)
        if preview is not None:
            if not writer:
                h, w = frame.image.shape[:2]
                writer.append(VideoWriter(preview, source.fps, (w, h)))
            writer[0].write(draw_eyes(draw_landmarks(frame.image, result.landmarks, edges), result.landmarks))

    try:
        track = track_landmarks(source, tracker, on_frame=on_frame)
    finally:
        bar.close()
        for w in writer:
            w.close()
    if len(track.timestamps) == 0:
        raise UserError(f"{input_spec}: no frames could be read")
    arrays = track.arrays()
    from ..landmarks.arkit import ARKIT_NAMES, ArkitScorer, arkit_scores

    arrays.update(arkit=arkit_scores(track.landmarks, ArkitScorer(backend=getattr(args, "backend", None))),
                  arkit_names=np.array(ARKIT_NAMES, dtype=np.str_))
    if getattr(args, "metric", False):
        from ..geometry import FaceGeometry

        geom = FaceGeometry(track.width, track.height, vertical_fov_deg=args.fov).solve_sequence(track.landmarks)
        arrays.update(metric=geom.metric.astype(np.float32), iris=geom.iris.astype(np.float32), pose=geom.pose,
                      scale=geom.scale)
    make_parent(output)
    save_npz(output, arrays)
    frames, found = len(track.timestamps), int(track.found.sum())
    fps = frames / track.seconds if track.seconds > 0 else 0.0
    return {"frames": frames, "faces_found": found, "fps": round(fps, 1),
            "detector_runs": int(track.detected.sum()), "output": str(output),
            "preview": str(preview) if preview else None, "width": track.width, "height": track.height}


def cmd_landmarks(args: argparse.Namespace) -> int:
    summary = run_landmarks(args.input, Path(args.output), Path(args.preview) if args.preview else None, args)
    emit(args, summary, f"{summary['frames']} frames, {summary['faces_found']} with a face, "
          f"{summary['fps']} frames/s -> {summary['output']}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The embedded default: a synthetic expressive clip from a shipped photo, then the full capture."""
    import time

    from ..demo import run_demo

    t0 = time.perf_counter()
    bar = progress(None, "demo capture")
    try:
        summary = run_demo(Path(args.output), on_progress=lambda cap, item: bar.update(1))
    finally:
        bar.close()
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    emit(args, summary, f"demo: {summary['frames']} frames, {summary['blendshapes']} blendshapes, "
          f"RMS median {summary['rms_mm_median']} mm, {summary['seconds']} s; wrote:\n  "
          + "\n  ".join(summary["wrote"]))
    return 0


def capture_settings(args: argparse.Namespace) -> CaptureSettings:
    """:func:`make_capture_settings` with the defaults, a bad value reported by its flag."""
    try:
        return make_capture_settings(args)
    except ValueError as exc:
        raise flag_error(exc) from None


def make_capture_settings(args: argparse.Namespace, base: dict[str, Any] | None = None) -> CaptureSettings:
    """The capture settings from the flags a verb has; the others from ``base`` (a session's own
    settings) or the defaults."""
    from dataclasses import fields

    from ..capture import CaptureSettings

    known = {f.name for f in fields(CaptureSettings)}
    values = {k: v for k, v in (base or {}).items() if k in known}
    for field_name, flag in FLAG_OF.items():
        arg = flag[2:].replace("-", "_")
        if field_name in known and hasattr(args, arg):
            values[field_name] = getattr(args, arg)
    if "neutral" in values:
        values["neutral"] = str(values["neutral"])
    if hasattr(args, "no_filter"):
        values["filter"] = not args.no_filter
    if hasattr(args, "keep_neutral_expression"):
        values["relax_neutral"] = not args.keep_neutral_expression
    return CaptureSettings(**values)


class _StopOnSignal:
    """SIGINT/SIGTERM set the event: the capture finishes its frame, saves and returns."""

    def __init__(self) -> None:
        import signal
        import threading

        self.event = threading.Event()
        self._old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        log.warning("stopping: finishing the current frame and saving")
        self.event.set()

    def restore(self) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)


def run_capture(input_spec: str, output: Path, settings: CaptureSettings, resume: bool = False,
                freeze: bool = False) -> dict[str, Any]:
    """The capture job with a progress bar, stopped cleanly by SIGINT/SIGTERM: the session's summary."""
    from ..capture import capture

    bar = progress(None, "capture")
    stopper = _StopOnSignal()

    def on_frame(cap, item) -> None:
        bar.update(1)
        if bar.n % 15 == 0:
            bar.set_postfix(shapes=cap.generator.model.n_shapes if cap.generator else 0, refresh=False)

    try:
        session = capture(input_spec, output, settings, resume=resume, stop=stopper.event, on_frame=on_frame,
                          freeze=freeze)
    finally:
        bar.close()
        stopper.restore()
    stats = session.provenance.get("stats", {})
    summary = session.summary()
    summary.update({"fps": stats.get("fps"), "fps_by_stage": stats.get("fps_by_stage"),
                    "dropped": stats.get("dropped", 0), "interrupted": bool(stats.get("interrupted")),
                    "output": str(output)})
    return summary


def fit_session(args: argparse.Namespace) -> int:
    """``facemorph fit SESSION INPUT -o OUT.npz``: capture a new clip with the session's model frozen."""
    from ..session import Session

    base = Session.load(args.model)
    output = session_path(args.output)
    try:  # the model's own settings; of the flags, only what shapes the new frames (filter, camera, source)
        settings = make_capture_settings(args, base.settings)
    except ValueError as exc:
        raise flag_error(exc) from None
    settings.neutral = str(args.model)  # what made it: the session's frozen model
    settings.max_shapes = base.model.n_shapes
    settings.generate = False

    # the model with what its capture calibrated (eyes, MediaPipe's readings at rest): the new frames
    # are read as the model's own take was
    base.calibration_only().save(output)
    settings.refit = False
    summary = run_capture(args.sequence, output, settings, resume=True, freeze=True)
    emit(args, summary, f"{summary['frames']} frames fitted with the {summary['blendshapes']} shapes of "
          f"{args.model}, RMS median {summary['rms_mm_median']} mm -> {output}")
    return 0


def cmd_capture(args: argparse.Namespace) -> int:
    output = session_path(args.output)
    if output.exists() and not args.resume and not args.force:
        raise UserError(f"{output} exists; pass --resume to continue it or --force to replace it")
    settings = capture_settings(args)
    if args.resume and output.exists():
        done = _frames_left(args.input, output, settings)
        if done is not None:
            emit(args, {"output": str(output), "frames": done, "nothing_left": True},
                  f"nothing left to do: {output} already holds all {done} frames of {args.input}")
            return 0
    summary = run_capture(args.input, output, settings, resume=args.resume)
    if not summary["faces_found"]:  # written all the same: the take's record, frame by frame
        emit(args, summary, f"{summary['frames']} frames, no face found in any (check the input: lighting, "
              f"size, --rotate): the session holds no model -> {output}")
        return 0
    emit(args, summary, f"{summary['frames']} frames, {summary['faces_found']} with a face, "
          f"{summary['blendshapes']} blendshapes, RMS median {summary['rms_mm_median']} mm, "
          f"{summary['fps']} frames/s, {summary['dropped']} dropped -> {output}")
    return 0


def _frames_left(input_spec: str, output: Path, settings) -> int | None:
    """For ``--resume`` on a file: the session's frame count when it already holds every frame the
    source (or ``--max-frames``) has, else None (there is more to capture, or a live source)."""
    from ..session import Session
    from ..sources import open_source

    held = Session.load(output).n_frames
    source = open_source(input_spec, rotate=settings.rotate, mirror=settings.mirror)
    if source.live or source.frame_count < 0:
        return None
    total = source.frame_count if settings.max_frames is None else min(source.frame_count, settings.max_frames)
    return held if held >= total else None


def cmd_batch(args: argparse.Namespace) -> int:
    import time

    from .. import batch

    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: expected >= 1, got {args.workers}")
    exports = [f.strip() for f in args.export.split(",") if f.strip()]
    settings = capture_settings(args)
    try:  # the library's checks, said with the flags' names
        batch.check_settings(settings, exports)
    except ValueError as exc:
        text = str(exc)
        for field, flag in (("settings.stream", "--stream"), ("settings.live", "--live"), ("exports", "--export")):
            text = text.replace(field + ":", flag + ":", 1) if text.startswith(field + ":") else text
        raise UserError(text) from None
    paths = batch.collect_inputs(args.inputs)
    bar = progress(len(paths), "batch")
    bar.unit = "clip"

    def on_result(row: dict[str, Any]) -> None:
        bar.update(1)
        bar.set_postfix(last=f"{Path(row['input']).name} {row['status']}"
                        + (f" {row['fps']} frames/s" if row.get("fps") else ""), refresh=False)
        if row["status"] == "failed":
            log.warning("%s: %s", row["input"], row["error"])

    t0 = time.perf_counter()
    try:
        rows = batch.run(paths, args.output, settings, None if args.ray == "local" else args.ray, args.workers,
                         exports, on_result=on_result)
    finally:
        bar.close()
    totals = batch.totals(rows, time.perf_counter() - t0)
    emit(args, totals, f"{totals['ok']} ok, {totals['failed']} failed, {totals['skipped']} skipped in "
          f"{totals['seconds']} s ({totals['clips_per_minute']} clips/min) -> {Path(args.output) / batch.SUMMARY}")
    return 0 if totals["failed"] == 0 else 1


def cmd_sweep(args: argparse.Namespace) -> int:
    import time

    from .. import sweep

    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: expected >= 1, got {args.workers}")
    config = sweep.load_config(args.config)
    t0 = time.perf_counter()
    result = sweep.run(config, args.output, None if args.ray == "local" else args.ray, args.workers)
    seconds = round(time.perf_counter() - t0, 2)
    summary = {"runs": len(result.rows), "failed": sum(r["status"] == "failed" for r in result.rows),
               "seconds": seconds, "table": str(result.table), "plots": [str(p) for p in result.plots]}
    emit(args, summary, f"{summary['runs']} runs ({summary['failed']} failed) in {seconds} s -> {result.table}, "
          f"{len(result.plots)} plots")
    return 0 if summary["failed"] == 0 else 1
