"""The studio's engine: everything the interactive app does, without a display.

:class:`StudioEngine` runs a capture (or plays a session back) on a worker thread and keeps only the
newest :class:`Snapshot` for the display. The display polls :meth:`StudioEngine.latest`; a slow display
therefore skips display frames and never holds up the capture. Commands from the UI (set the neutral,
add a shape, change the threshold, pause, ...) are queued and applied on the capture thread between
frames, so the model is never touched by two threads.

What the studio remembers between runs is :mod:`facemorph.studio_settings`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .studio_settings import StudioSettings

log = logging.getLogger(__name__)

#: Longest side of the video image handed to the display (px): the display scales it anyway, and a
#: 1080p frame would cost more to copy than to draw.
DISPLAY_IMAGE_PX = 480
#: Frames of error history kept for the plot.
HISTORY_FRAMES = 3000
#: A screenshot's 3D view shows the meshes when at least VIEW_DRAWN_SHARE of its pixels differ from
#: its dominant colour (the scene's clear colour as rendered, which tone mapping moves off the set
#: value: white comes out about (230, 225, 219)) by more than VIEW_DRAWN_DELTA (sum over R, G, B,
#: 0-255 each). The meshes fill 10-30% of the view; antialiasing and dithering stay under the delta.
VIEW_DRAWN_SHARE = 0.01
VIEW_DRAWN_DELTA = 60


def view_shows_meshes(pixels: NDArray[np.integer]) -> bool:
    """Whether a grabbed image of the 3D view shows something drawn on its background.

    A screenshot taken before the compositor has put the first frame with the meshes on screen
    shows one flat colour: the bare background, or a view not yet cleared.

    Parameters
    ----------
    pixels : (h, w, 3) integer array
        The view as grabbed, RGB, 0-255.
    """
    px = np.asarray(pixels)
    if px.ndim != 3 or px.shape[2] < 3 or not px.size:
        raise ValueError(f"pixels: expected an (h, w, 3) RGB image, got shape {px.shape}")
    rgb = px[..., :3].reshape(-1, 3).astype(np.float64)
    background = np.median(rgb, axis=0)
    differs = np.abs(rgb - background).sum(axis=1) > VIEW_DRAWN_DELTA
    return bool(differs.mean() >= VIEW_DRAWN_SHARE)


@dataclass
class Snapshot:
    """The newest frame, as the display needs it. Arrays are the engine's own copies.

    ``image``: (h, w, 3) RGB uint8 with the landmark mesh drawn, at most ``DISPLAY_IMAGE_PX``;
    ``captured``: (468, 3) cm, the metric landmarks in the face frame; ``model``: (468, 3) cm, the
    blendshape reconstruction; ``error_cm``: (468,) per-vertex |captured - model|; ``weights``: (k,);
    ``names``; ``history_t`` / ``history_mm``: seconds and RMS error (mm) over time;
    ``history_signal_mm``: what the growth compared with the threshold at those times (mm, NaN where
    unknown); ``added_t``: times at which shapes were added; ``threshold_mm``; ``frame``: index;
    ``capture_fps``.
    """

    frame: int
    time_s: float
    image: NDArray[np.uint8] | None
    captured: NDArray[np.float64] | None
    model: NDArray[np.float64] | None
    error_cm: NDArray[np.float64] | None
    weights: NDArray[np.float64]
    names: list[str]
    faces: NDArray[np.int64]
    history_t: NDArray[np.float64]
    history_mm: NDArray[np.float64]
    added_t: NDArray[np.float64]
    threshold_mm: float
    capture_fps: float
    retarget: NDArray[np.float64] | None = None
    retarget_faces: NDArray[np.int64] | None = None
    status: str = ""
    group_weights: NDArray[np.float64] | None = None  # (g, 468) the model's vertex groups
    group_names: list[str] = field(default_factory=list)
    gaze: NDArray[np.float64] | None = None  # (2, 2) yaw, pitch (rad) per eye (facemorph.gaze)
    history_signal_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


class StudioEngine:
    """Capture or playback on a worker thread, commands in, snapshots out (see the module doc).

    Parameters
    ----------
    source : ``cam:N``, a clip, an image folder, an image, or a session ``.npz`` (played back).
    settings : :class:`StudioSettings`.
    on_snapshot : called (on the worker thread) after each new snapshot; the app uses it to post an
        update to the UI thread. Keep it cheap.
    """

    def __init__(self, source: str, settings: StudioSettings | None = None,
                 on_snapshot: Callable[[], None] | None = None, realtime: bool = True) -> None:
        self.source = str(source)
        self.settings = settings or StudioSettings()
        self.on_snapshot = on_snapshot
        self.realtime = realtime
        self._commands: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._running = threading.Event()
        self._running.set()
        self._step = threading.Event()
        self._lock = threading.Lock()
        self._latest: Snapshot | None = None
        self._history: deque[tuple[float, float, float]] = deque(maxlen=HISTORY_FRAMES)  # t, RMS, signal
        self._thread: threading.Thread | None = None
        self._times: deque[float] = deque(maxlen=30)
        self.session = None  # the capture's session at the end (or the played one)
        self.error: BaseException | None = None
        self._cap = None
        self._retarget = None
        self._retarget_map: tuple | None = None  # ((source names, target id), (t, k) name matrix)
        self._edges = None  # the landmark mesh's edges, for drawing it over the video
        self.done = threading.Event()
        self.playback = self.source.endswith(".npz")
        self._prior: dict = {}
        self._prior_of = None  # the played model whose adapted template _prior holds

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> StudioEngine:
        self._thread = threading.Thread(target=self._run, name="facemorph-studio", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._running.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def latest(self) -> Snapshot | None:
        with self._lock:
            return self._latest

    # --- commands (any thread) ----------------------------------------------------------------------

    def pause(self) -> None:
        self._running.clear()

    def play(self) -> None:
        self._running.set()

    def step(self) -> None:
        self._step.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def command(self, name: str, *args: Any) -> None:
        """Queue one of: ``set_neutral``, ``add_shape`` (group index or None), ``auto`` (bool),
        ``threshold`` (mm), ``filter`` (One-Euro minimum cut-off, Hz), ``delete`` (shape index), ``rename``
        (index, name), ``merge`` (i, j: shape i absorbs shape j), ``paint`` (group, vertex indices,
        weight in [0, 1])."""
        self._commands.put((name, args))

    def set_retarget(self, model) -> None:
        """A target rig (BlendshapeModel with the source's shape names) animated with the capture."""
        self._retarget = model

    # --- the worker ---------------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            if self.playback:
                self._play_session()
            else:
                self._capture()
        except BaseException as exc:
            log.exception("studio: %s", exc)
            self.error = exc
        finally:
            self.done.set()
            if self.on_snapshot is not None:
                self.on_snapshot()

    def _wait_if_paused(self) -> bool:
        """Block while paused (a step lets one frame through); False when stopping."""
        while not self._running.is_set() and not self._stop.is_set():
            if self._step.wait(0.05):
                self._step.clear()
                return True
        return not self._stop.is_set()

    def _capture(self) -> None:
        from .capture import CaptureSettings, capture

        settings = CaptureSettings(**self.settings.capture_overrides(), live=self.source.startswith("cam:"))
        self.session = capture(self.source, None, settings, stop=self._stop, on_frame=self._on_frame)

    def _apply_commands(self, cap) -> None:
        gen = cap.generator
        while True:
            try:
                name, args = self._commands.get_nowait()
            except queue.Empty:
                return
            if name == "auto":
                self.settings.auto_generate = cap.settings.generate = bool(args[0])
                if gen is not None:
                    gen.generate = bool(args[0])
            elif name == "set_neutral" and cap.last_metric is not None:
                cap.set_neutral(cap.last_metric)
                self._history.clear()
            elif name == "filter":  # One-Euro minimum cut-off, Hz: lower is smoother
                self.settings.filter_min_cutoff = float(args[0])
                cap.filter.min_cutoff = float(args[0])
            elif name == "threshold":
                self.settings.threshold_mm = float(args[0])
                cap.settings.threshold_mm = float(args[0])
                if gen is not None:
                    gen.settings.threshold_mm = float(args[0])
            elif gen is None:
                log.info("studio: %s waits for the neutral", name)
            elif name == "add_shape" and cap.last_metric is not None:
                gen.add_from_frame(cap.last_metric, args[0] if args else None, at=len(cap._rows) - 1)
            elif name == "delete" and 0 <= int(args[0]) < gen.model.n_shapes:
                gen.remove_shapes([int(args[0])])
            elif name == "merge":
                try:
                    gen.merge_shapes(int(args[0]), int(args[1]))
                except ValueError as exc:
                    log.warning("studio: %s", exc)
            elif name == "paint":
                gen.paint_groups(int(args[0]), args[1], float(args[2]))
            elif name == "rename" and 0 <= int(args[0]) < gen.model.n_shapes:
                gen.model.names[int(args[0])] = str(args[1])

    def _on_frame(self, cap, item) -> None:
        self._cap = cap
        self._apply_commands(cap)
        rows = cap._rows
        t = float(rows.last("timestamps"))
        found = bool(rows.last("found"))
        if found and np.isfinite(rows.last("rms_mm")):
            self._history.append((t, float(rows.last("rms_mm")), float(rows.last("signal_mm"))))
        gen = cap.generator
        model = gen.model if gen is not None else None
        captured = cap.last_metric if found else None
        recon = err = None
        weights = np.zeros(0)
        if gen is not None and cap.last_fit is not None and captured is not None:
            weights = np.asarray(cap.last_fit.weights)
            if len(weights) == model.n_shapes:
                recon = model.evaluate(weights)
                err = np.linalg.norm(captured - recon, axis=1)
        added = np.asarray(rows.get("timestamps", np.asarray(gen.added_at, np.int64)), np.float64) if gen and len(
            gen.added_at) else np.zeros(0)
        status = "calibrating the neutral" if gen is None else ""
        gaze = np.asarray(rows.last("gaze"), np.float64) if found else None
        self._publish(len(rows) - 1, t, item.frame.image, item.landmarks, captured, recon, err,
                      weights, list(model.names) if model else [], added, status, gaze)
        if not self._wait_if_paused():
            return
        if self.realtime and not self.source.startswith("cam:"):
            self._pace(t)

    def _pace(self, t: float) -> None:
        """Files play at their own rate (as a camera would deliver them)."""
        now = time.monotonic()
        if not hasattr(self, "_t0") or t < self._t_first:
            self._t0, self._t_first = now, t
        wait = (t - self._t_first) - (now - self._t0)
        if wait > 0:
            self._stop.wait(min(wait, 1.0))

    def _publish(self, frame: int, t: float, image, landmarks, captured, recon, err, weights, names, added,
                 status: str, gaze=None) -> None:
        import cv2

        from .canonical import load_canonical_face
        from .preview import draw_eyes, draw_landmarks, mesh_edges

        face = load_canonical_face()
        if self._edges is None:
            self._edges = mesh_edges(face.faces)
        img = None
        if image is not None:
            h, w = image.shape[:2]
            scale = min(1.0, DISPLAY_IMAGE_PX / max(h, w))
            small = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA) \
                if scale < 1 else image.copy()
            img = small
            if landmarks is not None and np.isfinite(landmarks[0, 0]):
                lm = np.asarray(landmarks, np.float64) * scale
                img = draw_eyes(draw_landmarks(small, lm, self._edges), lm, gaze)
        retarget = None
        if self._retarget is not None and len(weights):
            key = (tuple(names), id(self._retarget))
            if self._retarget_map is None or self._retarget_map[0] != key:  # names change rarely
                from .names import name_matrix

                self._retarget_map = (key, name_matrix(list(names), list(self._retarget.names)))
            retarget = self._retarget.evaluate(np.clip(self._retarget_map[1] @ np.asarray(weights), 0.0, 1.0))
        now = time.monotonic()
        self._times.append(now)
        fps = (len(self._times) - 1) / (self._times[-1] - self._times[0]) if len(self._times) > 1 and \
            self._times[-1] > self._times[0] else 0.0
        hist = np.asarray(self._history, np.float64).reshape(-1, 3)
        model = self.current_model()
        snap = Snapshot(frame, t, img, None if captured is None else np.array(captured),
                        recon, err, np.array(weights, np.float64), names, face.faces, hist[:, 0], hist[:, 1],
                        np.asarray(added, np.float64), self.settings.threshold_mm, fps,
                        retarget, None if self._retarget is None else self._retarget.faces, status,
                        None if model is None else model.group_weights.copy(),
                        [] if model is None else list(model.group_names),
                        None if gaze is None or not np.isfinite(gaze).all() else np.array(gaze), hist[:, 2])
        with self._lock:
            self._latest = snap
        if self.on_snapshot is not None:
            self.on_snapshot()

    def _play_session(self) -> None:
        from .playback import SessionVideo, find_source, projected_reconstruction
        from .session import Session

        s = Session.load(self.source)
        self.session = s
        model = s.model
        source = find_source(s, self.source)
        video = SessionVideo(s, source) if source is not None else None
        recorded = (s.provenance or {}).get("input", "?")
        if video is not None:
            status = f"playback with {source.name}" + ("" if s.landmarks is not None else
                                                       " (the model's fit drawn: no landmarks kept)")
        else:
            status = f"playback: no video ({recorded} not found)"
        if s.metric is None:
            status += "; no landmarks kept: the model is shown as captured"
        added = s.timestamps[s.added_at[s.added_at < s.n_frames]] if len(s.added_at) else np.zeros(0)
        t_prev = None
        i = 0
        while not self._stop.is_set():
            if i >= s.n_frames:
                i = 0  # loop, like a player
                self._history.clear()
                t_prev = None
            self._apply_session_commands(s)
            found = bool(s.found[i])
            recon = model.evaluate(np.nan_to_num(s.weights[i])) if found else None
            captured = None
            err = None
            if s.metric is not None and found and np.isfinite(s.metric[i]).all():
                captured = s.metric[i].astype(np.float64)
                err = np.linalg.norm(captured - recon, axis=1)
            if found and np.isfinite(s.rms_mm[i]):
                signal = float(s.signal_mm[i]) if s.signal_mm is not None else np.nan
                self._history.append((float(s.timestamps[i]), float(s.rms_mm[i]), signal))
            image = video.frame_at(float(s.timestamps[i])) if video is not None else None
            lm = s.landmarks[i] if s.landmarks is not None else None
            if lm is None and image is not None and found:
                lm = projected_reconstruction(s, i)
            if image is None and lm is not None:
                w, h = s.image_size if s.image_size[0] else (640, 480)
                image = np.full((h, w, 3), 40, np.uint8)
            self._publish(i, float(s.timestamps[i]), image, lm, captured if captured is not None else recon,
                          recon, err if err is not None else (np.zeros(model.n_vertices) if found else None),
                          np.nan_to_num(s.weights[i]) if found else np.zeros(model.n_shapes), list(model.names),
                          added, status, s.gaze[i] if s.gaze is not None and found else None)
            if not self._wait_if_paused():
                break
            if self.realtime and t_prev is not None:
                self._stop.wait(max(0.0, min(float(s.timestamps[i]) - t_prev, 0.5)))
            t_prev = float(s.timestamps[i])
            i += 1

    def _apply_session_commands(self, s) -> None:
        while True:
            try:
                name, args = self._commands.get_nowait()
            except queue.Empty:
                return
            if name == "rename" and 0 <= int(args[0]) < s.model.n_shapes:
                s.model.names[int(args[0])] = str(args[1])
            else:
                log.info("studio: %s needs a live capture, not a played session", name)

    # --- results --------------------------------------------------------------------------------------

    def current_model(self):
        """The model as it stands (None before the neutral is set)."""
        if self.playback:
            return self.session.model if self.session is not None else None
        gen = self._cap.generator if self._cap is not None else None
        return gen.model if gen is not None else None

    def template_shape(self, index: int) -> NDArray[np.float64] | None:
        """(468, 3) cm: shape ``index`` of the current model as its adapted ARKit template has it
        (the neutral plus the template's delta for this person), or None for a corrective, a model
        without the rig, or before the neutral is set. What the personal shape is compared with."""
        model = self.current_model()
        if model is None or not 0 <= index < model.n_shapes:
            return None
        gen = self._cap.generator if self._cap is not None and not self.playback else None
        prior = gen.prior if gen is not None else self._played_prior(model)
        delta = prior.get(model.names[index])
        return None if delta is None else model.neutral + delta

    def _played_prior(self, model) -> dict:
        """The adapted template of a played session's model (computed once: one transfer solve)."""
        if self._prior_of is not model:
            from .blendshapes.template import template_prior

            settings = self.session.settings if self.session is not None else {}
            self._prior, self._prior_of = template_prior(model, settings.get("rig_transfer", "deformation")), model
        return self._prior

    def current_session(self):
        """The session as it stands (capture: built from the running capture; playback: the file)."""
        if self._cap is not None and not self.playback:
            return self._cap.session()
        return self.session

    def export(self, path: str | Path) -> Path:
        """Write the current session (.npz), a GLB or a CSV, by the file's suffix."""
        from .export import write_csv, write_session_glb

        path = Path(path)
        s = self.current_session()
        if s is None:
            raise ValueError("export: nothing captured yet")
        suffix = path.suffix.lower()
        if suffix == ".npz":
            return s.save(path)
        if suffix in (".glb", ".gltf"):
            return write_session_glb(path, s)
        if suffix == ".csv":
            return write_csv(path, s)
        raise ValueError(f"{path}: expected .npz (session), .glb or .csv")


def load_retarget(path: str | Path, source_model=None):
    """A target for the studio's retarget view: a rig with the source's shape names (an ``.npz`` made
    by ``facemorph transfer``), or any mesh, onto which ``source_model``'s shapes are transferred
    with automatic correspondences."""
    from .retarget.rigs import correspondences, load_mesh_cm, load_rig, transfer_model

    path = Path(path)
    if path.suffix.lower() == ".npz":
        return load_rig(path)
    if source_model is None:
        raise ValueError("load a target mesh once the capture has a model")
    v, f, _, _ = load_mesh_cm(path)
    si, ti, _ = correspondences(source_model, v, f)
    model, _ = transfer_model(source_model, v, f, si, ti)
    return model
