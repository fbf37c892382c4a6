"""The main job: video of a face -> a personalised blendshape model and its animation.

Per frame: landmarks (onnxruntime) -> metric geometry and head pose -> One-Euro filtering ->
neutral calibration -> bounded fit, growing the model by the chosen policy. Decoding and landmark
inference run on a worker thread beside geometry and fitting on the caller's thread, so both cores
work. With ``live=True`` frames arrive at the source's real rate and a slow stage never blocks the
source: a frame that arrives while the landmark stage is busy replaces the waiting one, and the
drops are counted.

``capture("clip.mp4", threshold_mm=1.0)`` is the one-call Python API; ``facemorph capture`` is a thin
layer over it.
"""

from __future__ import annotations

import datetime
import logging
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from .blendshapes.generation import AutoGenerator, GenerationSettings, initial_model
from .blendshapes.model import BlendshapeModel
from .blendshapes.neutral import estimate_neutral
from .canonical import NUM_VERTICES, load_canonical_face
from .filters import DEFAULT_BETA, DEFAULT_MIN_CUTOFF_HZ, OneEuroFilter
from .geometry import DEFAULT_VERTICAL_FOV_DEG, FaceGeometry
from .occlusion import COVERED_TEXTURE_RATIO, mouth_texture
from .session import Session
from .sources import Frame, FrameSource, open_source
from .validation import check_vertices

log = logging.getLogger(__name__)


@dataclass
class CaptureSettings:
    """Everything that shapes a capture (stored in the session).

    Units: ``threshold_mm`` mm RMS; ``tolerance_sse`` cm^2; ``neutral_seconds``, ``autosave_s`` s;
    ``fov_deg`` degrees; filter cut-offs Hz.
    """

    threshold_mm: float = 1.0
    tolerance_sse: float | None = None
    policy: str = "default"
    groups: str = "three"
    max_shapes: int = 60
    neutral: str = "auto"
    neutral_seconds: float = 2.0
    filter: bool = True
    min_cutoff: float = DEFAULT_MIN_CUTOFF_HZ
    beta: float = DEFAULT_BETA
    fov_deg: float = DEFAULT_VERTICAL_FOV_DEG
    keep_landmarks: bool = False
    live: bool = False
    autosave_s: float = 30.0
    threads: int = 1
    orientation: str = "none"
    rotate: int = 0
    mirror: bool = False
    max_frames: int | None = None
    refit: bool = True
    stream: str | None = None
    #: automatic generation (off: the model grows only by hand, e.g. the studio's "add shape")
    generate: bool = True
    #: frames whose mouth looks covered in the image (facemorph.occlusion) do not grow the model
    occlusion_check: bool = True

    def generation(self) -> GenerationSettings:
        return GenerationSettings(policy=self.policy, threshold_mm=self.threshold_mm, tolerance_sse=self.tolerance_sse,
                                  groups=self.groups, max_shapes=self.max_shapes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


STAGES = ("decode", "landmarks", "geometry", "fit")


@dataclass
class CaptureStats:
    """Timing per stage (seconds), counts, and the rates derived from them."""

    frames: int = 0
    faces: int = 0
    dropped: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall: float = 0.0

    def fps_by_stage(self) -> dict[str, float]:
        return {k: round(self.frames / v, 1) if v > 0 else None for k, v in self.seconds.items()}


@dataclass
class _Item:
    frame: Frame
    landmarks: NDArray[np.float32]
    decode_s: float
    landmarks_s: float


class _Rows:
    """The per-frame results, in fixed-size blocks of numpy columns: about
    ``8 + 1 + 4 k + 128 + 32 + 8 g`` bytes a frame (an hour at 30 fps with 60 shapes: ~45 MB), where
    lists of small arrays cost five times that. Blocks are never copied or freed while capturing, so
    memory grows by exactly the rows written (a doubling array's freed copies stay in the allocator's
    heap). Widths grow with the model: a block made before a shape existed has no column for it
    (read back as NaN). ``fitted`` marks rows with a fit (the others have no face, or wait for the
    neutral)."""

    SCALARS = ("timestamps", "rms_mm", "max_mm", "sse_cm2", "signal_mm")
    BLOCK = 4096

    def __init__(self) -> None:
        self.n = 0
        self._blocks: list[dict[str, NDArray]] = []

    def __len__(self) -> int:
        return self.n

    def _new_block(self, k: int, g: int) -> dict[str, NDArray]:
        b = self.BLOCK
        block = {key: np.full(b, np.nan) for key in self.SCALARS}
        block["found"] = np.zeros(b, bool)
        block["fitted"] = np.zeros(b, bool)
        block["pose"] = np.full((b, 4, 4), np.nan)
        block["weights"] = np.full((b, k), np.nan, np.float32)
        block["group_rms_mm"] = np.full((b, g), np.nan)
        return block

    def _slot(self, row: int) -> tuple[dict[str, NDArray], int]:
        return self._blocks[row // self.BLOCK], row % self.BLOCK

    def _widen(self, block: dict[str, NDArray], key: str, width: int) -> NDArray:
        col = block[key]
        if col.shape[1] < width:
            wide = np.full((len(col), width), np.nan, col.dtype)
            wide[:, : col.shape[1]] = col
            block[key] = col = wide
        return col

    def append(self, t: float, found: bool) -> int:
        if self.n == len(self._blocks) * self.BLOCK:
            last = self._blocks[-1] if self._blocks else None
            k = last["weights"].shape[1] if last else 0
            g = last["group_rms_mm"].shape[1] if last else 1
            self._blocks.append(self._new_block(k, g))
        block, i = self._slot(self.n)
        block["timestamps"][i] = t
        block["found"][i] = found
        self.n += 1
        return self.n - 1

    def set_fit(self, row: int, res, pose: NDArray[np.float64]) -> None:
        block, i = self._slot(row)
        w, g = np.asarray(res.weights), np.asarray(res.group_rms_mm)
        col = self._widen(block, "weights", len(w))
        col[i] = np.nan
        col[i, : len(w)] = w
        col = self._widen(block, "group_rms_mm", len(g))
        col[i] = np.nan
        col[i, : len(g)] = g
        block["pose"][i] = pose
        block["rms_mm"][i], block["max_mm"][i], block["sse_cm2"][i] = res.rms_mm, res.max_mm, res.sse_cm2
        block["fitted"][i] = True

    def set(self, key: str, row: int, value) -> None:
        block, i = self._slot(row)
        block[key][i] = value

    def get(self, key: str, row):
        """One row's value, or several rows' (an index array)."""
        rows = np.asarray(row)
        if rows.ndim == 0:
            block, i = self._slot(int(rows))
            return block[key][i]
        return self[key][rows]

    def last(self, key: str):
        return self.get(key, self.n - 1)

    def __getitem__(self, key: str) -> NDArray:
        """The whole column for the filled rows (a new array; NaN where a block lacks a column)."""
        if not self._blocks:
            proto = self._new_block(0, 1)[key]
            return proto[:0].copy()
        parts = [b[key] for b in self._blocks]
        if parts[0].ndim == 2 and key in ("weights", "group_rms_mm"):
            width = max(p.shape[1] for p in parts)
            parts = [p if p.shape[1] == width else np.pad(p, ((0, 0), (0, width - p.shape[1])),
                                                          constant_values=np.nan) for p in parts]
        return np.concatenate(parts)[: self.n]

    def load(self, s: Session) -> None:
        """Start from a saved session's rows (resume)."""
        k = s.model.n_shapes
        fitted = s.found & np.isfinite(s.weights).all(axis=1) if k else s.found.copy()
        for row in range(s.n_frames):
            self.append(float(s.timestamps[row]), bool(s.found[row]))
        for start in range(0, s.n_frames, self.BLOCK):
            block = self._blocks[start // self.BLOCK]
            sl = slice(start, min(start + self.BLOCK, s.n_frames))
            n = sl.stop - sl.start
            self._widen(block, "weights", k)[:n, :k] = s.weights[sl]
            g = s.group_rms_mm.shape[1]
            self._widen(block, "group_rms_mm", g)[:n, :g] = s.group_rms_mm[sl]
            block["pose"][:n] = s.pose[sl]
            block["fitted"][:n] = fitted[sl]
            for key in ("rms_mm", "max_mm", "sse_cm2"):
                block[key][:n] = getattr(s, key)[sl]
            if s.signal_mm is not None:
                block["signal_mm"][:n] = s.signal_mm[sl]


class _FrameStore:
    """Metric landmarks of every frame, spilled to a temporary file: bounded memory on long takes."""

    def __init__(self, folder: Path | None = None) -> None:
        self._file = tempfile.TemporaryFile(dir=folder, prefix="facemorph-frames-")
        self.count = 0

    def append(self, metric: NDArray[np.float64]) -> None:
        self._file.write(np.asarray(metric, np.float32).tobytes())
        self.count += 1

    def blocks(self, size: int = 1024) -> Iterator[NDArray[np.float32]]:
        """The stored frames in order, ``size`` at a time: an hour's take (~600 MB) never sits in memory."""
        self._file.flush()
        self._file.seek(0)
        frame_bytes = NUM_VERTICES * 3 * 4
        try:
            for start in range(0, self.count, size):
                n = min(size, self.count - start)
                data = np.frombuffer(self._file.read(n * frame_bytes), np.float32)
                yield data.reshape(n, NUM_VERTICES, 3)
        finally:
            self._file.seek(0, 2)

    def close(self) -> None:
        self._file.close()


def _producer(source: FrameSource, make_tracker, out: queue.Queue, stop: threading.Event, stats: CaptureStats,
              live: bool, skip: int) -> None:
    """Decode and run the landmark stage; in live mode keep only the newest waiting frame."""
    try:
        tracker = make_tracker()
        it = iter(source)
        pending: list[Frame] = []
        lock = threading.Lock()
        done = threading.Event()

        def reader() -> None:
            # live: read at the source's real rate into a one-frame slot
            t0 = time.monotonic()
            first_ts = None
            try:
                for fr in it:
                    if stop.is_set():
                        break
                    if not source.live:
                        first_ts = fr.timestamp if first_ts is None else first_ts
                        delay = (fr.timestamp - first_ts) - (time.monotonic() - t0)
                        if delay > 0:
                            time.sleep(delay)
                    with lock:
                        if pending:
                            stats.dropped += 1
                            pending[:] = [fr]
                        else:
                            pending.append(fr)
            finally:
                done.set()

        if live:
            threading.Thread(target=reader, name="facemorph-source", daemon=True).start()
        while not stop.is_set():
            t0 = time.perf_counter()
            if live:
                while True:
                    with lock:
                        fr = pending.pop() if pending else None
                    if fr is not None or done.is_set():
                        break
                    time.sleep(0.001)
                if fr is None:
                    with lock:
                        fr = pending.pop() if pending else None
                    if fr is None:
                        break
            else:
                fr = next(it, None)
                if fr is None:
                    break
            t1 = time.perf_counter()
            if fr.index < skip:
                continue
            result = tracker(fr.image, fr.timestamp)
            t2 = time.perf_counter()
            out.put(_Item(fr, result.landmarks, t1 - t0, t2 - t1))
        out.put(None)
    except BaseException as exc:  # handed to the consumer, which re-raises it
        out.put(exc)


class Capture:
    """One capture: holds the tracker, geometry, filter and generator, and the growing session arrays.

    Use :func:`capture` for the one-call form.
    """

    def __init__(self, settings: CaptureSettings, input_name: str = "", resume: Session | None = None) -> None:
        self.settings = settings
        self.input_name = input_name
        # made on the landmark thread itself (see make_tracker): onnxruntime's denormal flushing then
        # stays on that thread, never on the caller's
        self.tracker = None
        self.filter = OneEuroFilter(settings.min_cutoff, settings.beta, enabled=settings.filter)
        self.stats = CaptureStats()
        self.geometry: FaceGeometry | None = None
        self.generator: AutoGenerator | None = None
        self.neutral_frames = np.zeros(0, np.int64)
        # (row, image landmarks, t, mouth texture) of the frames before the neutral
        self._pending: list[tuple[int, NDArray[np.float32], float, float]] = []
        self._rows = _Rows()
        self._landmarks: list[NDArray[np.float32]] = []
        self._metric_keep: dict[int, NDArray[np.float32]] = {}
        self._metric_rows: list[int] = []
        self._store: _FrameStore | None = None
        self._neutral_fixed: NDArray[np.float64] | None = None
        self.image_size = (0, 0)
        self.offset_t = 0.0
        #: the newest fitted frame: metric landmarks (468, 3) cm and its FitResult (for live views)
        self.last_metric: NDArray[np.float64] | None = None
        self.last_fit = None
        self.has_images = True  # False when fed landmarks only (capture_landmarks): no image checks
        self._texture_ref = float("nan")  # the neutral's mouth texture (facemorph.occlusion)
        self._texture = float("nan")
        self.covered_frames = 0
        if resume is not None:
            self._resume(resume)
        elif settings.neutral not in ("auto",) and not settings.neutral.lstrip("-").isdigit():
            self._neutral_fixed = load_neutral(settings.neutral)

    # --- set-up -----------------------------------------------------------------------------------

    def make_tracker(self):
        """The landmark engine, for the landmark thread (denormals flushed there: ~9% faster)."""
        from .landmarks import FaceTracker

        self.tracker = FaceTracker(orientation=self.settings.orientation, threads=self.settings.threads,
                                   flush_denormals=True)
        return self.tracker

    def _resume(self, s: Session) -> None:
        self._neutral_fixed = s.model.neutral
        self._rows.load(s)
        ref = s.provenance.get("mouth_texture_ref")
        self._texture_ref = float(ref) if isinstance(ref, int | float) else float("nan")
        self.image_size = s.image_size
        self.neutral_frames = s.neutral_frames
        self.offset_t = float(s.timestamps[-1]) + 1e-3 if s.n_frames else 0.0
        self._start_generator(s.model)
        self.generator.added_at = [int(i) for i in s.added_at]
        if s.landmarks is not None:
            self._landmarks = list(s.landmarks)

    def _start_generator(self, model: BlendshapeModel) -> None:
        self.generator = AutoGenerator(model, self.settings.generation())
        self.generator.generate = self.settings.generate
        w, h = self.image_size
        if w and h:
            self.geometry = FaceGeometry(w, h, self.settings.fov_deg, reference=model.neutral)

    # --- per frame --------------------------------------------------------------------------------

    def _record(self, t: float, found: bool, res=None, pose=None) -> int:
        row = self._rows.append(t, found)
        if res is not None:
            self._rows.set_fit(row, res, pose)
        return row

    def _geometry_for(self, width: int, height: int, reference=None) -> FaceGeometry:
        return FaceGeometry(width, height, self.settings.fov_deg, reference=reference)

    def process(self, item: _Item) -> None:
        """Geometry, filter, calibration and fit for one frame from the landmark stage."""
        fr = item.frame
        st = self.stats
        st.frames += 1
        st.seconds["decode"] += item.decode_s
        st.seconds["landmarks"] += item.landmarks_s
        t = fr.timestamp + self.offset_t
        h, w = fr.image.shape[:2]
        if self.image_size == (0, 0) or self.geometry is None:
            self.image_size = (w, h)
            ref = self.generator.model.neutral if self.generator else None
            self.geometry = self._geometry_for(w, h, ref)
        if self.settings.keep_landmarks:
            self._landmarks.append(item.landmarks)
        found = bool(np.isfinite(item.landmarks[0, 0]))
        t0 = time.perf_counter()
        if not found:
            self.filter.reset()
            self._record(t, False)
            return
        st.faces += 1
        if self.settings.occlusion_check and self.has_images:
            self._texture = mouth_texture(fr.image, item.landmarks)
        geom = self.geometry.solve_sequence(item.landmarks[None])
        metric = self.filter.filter(geom.metric[0], t)
        t1 = time.perf_counter()
        st.seconds["geometry"] += t1 - t0
        if self.generator is None:
            row = self._record(t, True)
            self._pending.append((row, item.landmarks, t, self._texture))
            if self._calibration_ready():
                self._calibrate()
        else:
            self._fit(metric, geom.pose[0], t)
        st.seconds["fit"] += time.perf_counter() - t1

    def _covered(self, texture: float) -> bool:
        """The mouth looks covered (facemorph.occlusion); False when unknown (NaN)."""
        return bool(texture < COVERED_TEXTURE_RATIO * self._texture_ref)

    def _fit(self, metric: NDArray[np.float64], pose: NDArray[np.float64], t: float, row: int | None = None,
             texture: float | None = None) -> None:
        gen = self.generator
        index = len(self._rows) if row is None else row
        covered = self._covered(self._texture if texture is None else texture)
        self.covered_frames += int(covered)
        res = gen.step(metric, index, grow=not covered)
        self.last_metric, self.last_fit = metric, res
        if row is None:
            row = self._record(t, True, res, pose)
        else:
            self._rows.set_fit(row, res, pose)
        self._rows.set("signal_mm", row, gen.last_signal_mm)
        if self.settings.keep_landmarks:
            self._metric_keep[row] = np.asarray(metric, np.float32)
        if self.settings.refit:
            if self._store is None:
                self._store = _FrameStore()
            self._store.append(metric)
            self._metric_rows.append(row)

    def set_neutral(self, metric: NDArray[np.float64]) -> None:
        """Start over from ``metric`` (468, 3) cm as the neutral: the model's shapes are dropped (the
        studio's "set neutral now"); frames already recorded keep their old weights."""
        model = initial_model(check_vertices("metric", metric, NUM_VERTICES), load_canonical_face().faces,
                              self.settings.groups)
        self._neutral_fixed = model.neutral
        self._pending.clear()
        self._texture_ref = self._texture
        self._start_generator(model)
        self.neutral_frames = np.array([len(self._rows) - 1], np.int64)
        if self._store is not None:  # old frames were fitted against another neutral: no refit for them
            self._store.close()
            self._store = None
            self._metric_rows = []
        log.info("neutral set from frame %d", self.neutral_frames[0])

    def _calibration_ready(self) -> bool:
        if self._neutral_fixed is not None:
            return True
        spec = self.settings.neutral
        if spec.lstrip("-").isdigit():
            return len(self._rows) > int(spec)
        span = self._pending[-1][2] - self._pending[0][2]
        return span >= self.settings.neutral_seconds

    def _calibrate(self) -> None:
        """Set the neutral from the buffered frames, then fit them all."""
        if not self._pending:
            return
        w, h = self.image_size
        lm = np.stack([p[1] for p in self._pending]).astype(np.float64)
        canon = self._geometry_for(w, h).solve_sequence(lm)
        if self._neutral_fixed is not None:
            neutral, used = self._neutral_fixed, np.zeros(0, np.int64)
        elif self.settings.neutral.lstrip("-").isdigit():
            want = int(self.settings.neutral)
            rows = [p[0] for p in self._pending]
            j = int(np.argmin(np.abs(np.array(rows) - want)))
            neutral, used = canon.metric[j], np.array([rows[j]])
            if rows[j] != want:
                log.warning("frame %d has no face; using frame %d as the neutral", want, rows[j])
        else:
            neutral, used_local = estimate_neutral(canon.metric)
            used = np.array([self._pending[i][0] for i in used_local], np.int64)
        self.neutral_frames = used
        texture = np.array([p[3] for p in self._pending], np.float64)
        of_neutral = np.isin([p[0] for p in self._pending], used)
        tex = texture[of_neutral] if of_neutral.any() else texture
        self._texture_ref = float(np.nanmedian(tex)) if np.isfinite(tex).any() else float("nan")
        log.info("neutral set from %d frame(s)", max(len(used), 1))
        model = initial_model(np.asarray(neutral, np.float64), load_canonical_face().faces, self.settings.groups)
        self._start_generator(model)
        # refine the geometry against the user's own neutral, and fit the buffered frames
        geom = self.geometry.solve_sequence(lm)
        self.filter.reset()
        for (row, _, t, tex_i), metric, pose in zip(self._pending, geom.metric, geom.pose, strict=True):
            self._fit(self.filter.filter(metric, t), pose, t, row, tex_i)
        self._pending.clear()

    # --- the end ----------------------------------------------------------------------------------

    def finish(self) -> None:
        """Calibrate with what there is (a short take), refine the shapes, refit every frame."""
        if self.covered_frames:
            log.info("%d frames with the mouth covered did not grow the model", self.covered_frames)
        if self.generator is None and self._pending:
            self._calibrate()
        if self.generator is None:
            return
        self.generator.finish()
        if self.settings.refit and self._store is not None and self._store.count:
            solver = self.generator.solver
            solver.reset()
            rows = iter(self._metric_rows)
            for block in self._store.blocks():
                for m in block:
                    row = next(rows)
                    self._rows.set_fit(row, solver.fit(m.astype(np.float64)), self._rows.get("pose", row))

    def session(self) -> Session:
        """The session as it stands (used for autosaves and at the end)."""
        if self.generator is not None:
            model = self.generator.model
        else:
            face = load_canonical_face()
            model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, NUM_VERTICES)),
                                    group_names=["face"])
        k, g = model.n_shapes, len(model.group_weights)
        r = self._rows
        t = len(r)
        weights = np.full((t, k), np.nan, np.float32)
        fitted = r["fitted"] & r["found"]
        have = r["weights"][:, :k]
        # a shape added later has weight 0 (it did not exist) on the rows fitted before it
        weights[fitted, : have.shape[1]] = np.nan_to_num(have[fitted], nan=0.0)
        weights[fitted, have.shape[1]:] = 0.0
        grp = np.full((t, g), np.nan)
        gw = min(g, r["group_rms_mm"].shape[1])
        grp[:, :gw] = r["group_rms_mm"][:, :gw]
        provenance = {"input": self.input_name, "facemorph_version": __version__,
                      "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                      "models": _model_hashes(), "dropped_frames": self.stats.dropped,
                      # the neutral's mouth texture, so a resumed take keeps the covered-mouth check
                      "mouth_texture_ref": self._texture_ref if np.isfinite(self._texture_ref) else None}
        signal = r["signal_mm"]
        metric = None
        if self.settings.keep_landmarks:
            metric = np.full((t, NUM_VERTICES, 3), np.nan, np.float32)
            for row, m in self._metric_keep.items():
                metric[row] = m
        return Session(
            model=model, timestamps=r["timestamps"], found=r["found"],
            weights=weights, pose=r["pose"], rms_mm=r["rms_mm"], max_mm=r["max_mm"],
            sse_cm2=r["sse_cm2"], group_rms_mm=grp,
            added_at=np.asarray(self.generator.added_at if self.generator else [], np.int64),
            neutral_frames=np.asarray(self.neutral_frames, np.int64), settings=self.settings.as_dict(),
            provenance=provenance, image_size=self.image_size,
            landmarks=np.asarray(self._landmarks, np.float32).reshape(t, NUM_VERTICES, 3)
            if self.settings.keep_landmarks and len(self._landmarks) == t else None,
            metric=metric, signal_mm=signal)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()


def _model_hashes() -> dict[str, str]:
    from .models import MODELS

    return {name: spec.onnx_sha256 for name, spec in MODELS.items()}


def load_neutral(spec: str) -> NDArray[np.float64]:
    """A neutral (468, 3) cm from a file: an npz with ``neutral``, a model or a session."""
    from .files import load_npz

    data = load_npz(spec)
    for key in ("neutral", "model.neutral"):
        if key in data:
            v = np.asarray(data[key], np.float64)
            if v.shape != (NUM_VERTICES, 3) or not np.isfinite(v).all():
                raise ValueError(f"{spec}: {key}: expected ({NUM_VERTICES}, 3) finite cm, got {v.shape}")
            return v
    raise ValueError(f"{spec}: no 'neutral' array (expected a neutral, model or session npz)")


def capture(input: str | Path | FrameSource, output: str | Path | None = None, settings: CaptureSettings | None = None,
            resume: bool = False, stop: threading.Event | None = None,
            on_frame: Callable[[Capture, _Item], None] | None = None, freeze: bool = False,
            **overrides: Any) -> Session:
    """Run the main job on a clip, image folder, image or webcam and return the session.

    Parameters
    ----------
    input
        ``cam:N``, a video file, an image folder, an image, or an open :class:`FrameSource`.
    output
        Session path: autosaved every ``settings.autosave_s`` and written at the end (atomically).
    settings
        :class:`CaptureSettings`; keyword ``overrides`` replace single fields
        (``capture("clip.mp4", threshold_mm=1.0)``).
    resume
        Continue the session at ``output``: its model keeps growing and new frames are appended.
    stop
        Set it (e.g. from a signal handler) to finish the current frame, save and return.
    freeze
        Fit only: the model (from ``resume``) does not grow or change.
    on_frame
        Called after each processed frame (progress bars, the studio app).
    """
    settings = _with_overrides(settings, overrides)
    stop = stop or threading.Event()
    halt = threading.Event()  # ours: tells the producer to end, without touching the caller's ``stop``
    previous = Session.load(output) if resume and output is not None and Path(output).exists() else None
    source = input if isinstance(input, FrameSource) else open_source(
        input, rotate=settings.rotate, mirror=settings.mirror, max_frames=settings.max_frames)
    cap = Capture(settings, str(getattr(source, "name", input)), previous)
    streamer = None
    if settings.stream:
        from .export.vmc import VmcStreamer

        streamer = VmcStreamer(settings.stream)
    if freeze and cap.generator is not None:
        cap.generator.generate = False
        cap.generator.settings.refine_every = 0
    skip = previous.n_frames if previous is not None and not source.live else 0
    q: queue.Queue = queue.Queue(maxsize=8)
    worker = threading.Thread(target=_producer, args=(source, cap.make_tracker, q, halt, cap.stats,
                                                      settings.live or source.live, skip),
                              name="facemorph-landmarks", daemon=True)
    t_start = time.perf_counter()
    last_save = time.monotonic()
    worker.start()
    try:
        while True:
            item = q.get()
            if item is None:
                break
            if isinstance(item, BaseException):
                raise item
            cap.process(item)
            if streamer is not None and cap.generator is not None and cap._rows.last("found"):
                names = cap.generator.model.names
                streamer.send(names, cap._rows.last("weights")[: len(names)], cap._rows.last("pose"))
            if on_frame is not None:
                on_frame(cap, item)
            if output is not None and time.monotonic() - last_save > settings.autosave_s:
                cap.session().save(output)
                last_save = time.monotonic()
            if stop.is_set():
                break
    finally:
        halt.set()
        # drain so the producer can exit
        while worker.is_alive():
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        cap.stats.wall = time.perf_counter() - t_start
    if streamer is not None:
        streamer.close()
    session = _end_take(cap, output, stop, streamed=streamer.sent if streamer is not None else 0)
    capture.last_stats = cap.stats  # type: ignore[attr-defined]
    return session


def _with_overrides(settings: CaptureSettings | None, overrides: dict[str, Any]) -> CaptureSettings:
    settings = settings or CaptureSettings()
    for key, value in overrides.items():
        if not hasattr(settings, key):
            raise ValueError(f"{key}: not a capture setting")
        setattr(settings, key, value)
    return settings


def _end_take(cap: Capture, output: str | Path | None, stop: threading.Event, **stats: Any) -> Session:
    """Refine and refit, build the session with its run statistics, close, and save it."""
    cap.finish()
    session = cap.session()
    session.provenance["stats"] = {"fps": round(cap.stats.frames / cap.stats.wall, 1) if cap.stats.wall else None,
                                   "fps_by_stage": cap.stats.fps_by_stage(), "dropped": cap.stats.dropped,
                                   "interrupted": stop.is_set(), "covered_frames": cap.covered_frames, **stats}
    cap.close()
    if output is not None:
        session.save(output)
    return session


def capture_landmarks(stream: Iterable[tuple[float, NDArray[np.floating]]], image_size: tuple[int, int],
                      output: str | Path | None = None, settings: CaptureSettings | None = None,
                      stop: threading.Event | None = None, on_frame: Callable[[Capture], None] | None = None,
                      input_name: str = "landmarks", **overrides: Any) -> Session:
    """The capture after the landmark stage: geometry, filter, fitting and generation on a stream of
    ``(timestamp_s, image_landmarks (468, 3))`` (NaN rows where there is no face), from a landmarks
    file or :func:`facemorph.synthetic.landmark_stream`. Autosaves and refits like :func:`capture`."""
    settings = _with_overrides(settings, overrides)
    w, h = (int(image_size[0]), int(image_size[1]))
    if w < 1 or h < 1:
        raise ValueError(f"image_size: expected (width, height) >= 1 px, got {image_size}")
    stop = stop or threading.Event()
    cap = Capture(settings, input_name)
    cap.has_images = False
    shape_only = np.empty((h, w, 3), np.uint8)  # Capture reads only the image's size
    last_save = time.monotonic()
    t_start = time.perf_counter()
    for i, (t, lm) in enumerate(stream):
        cap.process(_Item(Frame(shape_only, float(t), i), np.asarray(lm, np.float32), 0.0, 0.0))
        if on_frame is not None:
            on_frame(cap)
        if output is not None and time.monotonic() - last_save > settings.autosave_s:
            cap.session().save(output)
            last_save = time.monotonic()
        if stop.is_set():
            break
    cap.stats.wall = time.perf_counter() - t_start
    return _end_take(cap, output, stop)
