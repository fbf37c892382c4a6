"""The main job: video of a face -> a personalised blendshape model and its animation.

The capture wires the stages, each a module of its own that declares what it takes and gives:

- :mod:`~facemorph.landmark_stage` (worker threads): frames -> 478 image landmarks, the presence
  and tongue-out scores, MediaPipe's 52 ARKit scores;
- :mod:`~facemorph.geometry`: image landmarks -> head pose, metric mesh (468) and iris (10) in cm;
- :mod:`~facemorph.filters`: One-Euro filtering of the metric mesh and iris together;
- :mod:`~facemorph.neutral_stage`: the first seconds' frames buffered, the neutral chosen from them;
- :mod:`~facemorph.readings`: iris and MediaPipe's scores -> the gaze and the reading of the rig's
  named shapes, against the neutral's (the eyeball centres calibrated on it);
- :mod:`~facemorph.blendshapes.generation`: the bounded fit, growing the model by its policy;
- :mod:`~facemorph.take`: the per-frame record, and the spill file for the final refit.

Decoding and the networks run on worker threads beside geometry and fitting on the caller's thread,
so both cores work. With ``live=True`` frames arrive at the source's real rate and a slow stage never
blocks the source: a frame that arrives while the landmark stage is busy replaces the waiting one,
and the drops are counted.

``capture("clip.mp4", threshold_mm=1.0)`` is the one-call Python API; ``facemorph capture`` is a thin
layer over it.
"""

from __future__ import annotations

import datetime
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from . import __version__
from .blendshapes.generation import AutoGenerator, GenerationSettings, initial_model
from .blendshapes.model import BlendshapeModel
from .canonical import NUM_VERTICES, load_canonical_face
from .filters import DEFAULT_BETA, DEFAULT_MIN_CUTOFF_HZ, IRIS_BETA, OneEuroFilter
from .gaze import EyeModel
from .geometry import DEFAULT_VERTICAL_FOV_DEG, NUM_WITH_IRIS, FaceGeometry
from .landmark_stage import LandmarkPacket, LandmarkStage
from .neutral_stage import NeutralStage
from .occlusion import COVERED_TEXTURE_RATIO, mouth_texture
from .readings import RigReadings
from .session import Session
from .sources import Frame, FrameSource, open_source
from .take import FrameStore, TakeRows
from .validation import check_vertices

NUM_LANDMARKS = NUM_WITH_IRIS
RIGS = ("arkit", "none")
#: Capture._relaxed: the named shapes whose expression on the neutral is taken out, and the reading
#: under which it is left alone (noise).
RELAXED_PREFIXES = ("mouth", "jaw", "cheek", "nose")
RELAX_MIN = 0.1
RELAX_MAX = 0.75
#: Frames of a new track that grow no shapes: the tracker's first crops come from the detector's box
#: and its landmarks move 2x more from frame to frame until the region follows the face (the demo:
#: 0.9, 0.6, 0.5 px, then 0.4 px at rest).
TRACK_SETTLE_FRAMES = 2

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
    #: the networks' backend: "auto" (OpenVINO when installed, else onnxruntime), "onnxruntime",
    #: "openvino" (facemorph.landmarks.networks)
    backend: str | None = None
    #: MediaPipe's 52 ARKit scores per frame (the blendshape network, ~0.7 ms a frame)
    arkit: bool = True
    #: the starting rig: "arkit" (the ARKit template adapted to the person, the paper's generator adding
    #: correctives on top) or "none" (the generator alone, from an empty model: the paper's behaviour)
    rig: str = "arkit"
    #: how the template reaches the person: "deformation" (Sumner-Popovic) or "similarity"
    rig_transfer: str = "deformation"
    #: the rig's zero is a relaxed mouth: the lower-face expression that MediaPipe reads on the neutral
    #: frames (a take that starts smiling) is taken out of the neutral (Capture._relaxed); without the
    #: rig, the end of the take moves the neutral to the low end of the generated shapes' range
    #: (GenerationSettings.rebase_neutral). False: the neutral stays as estimated
    relax_neutral: bool = True
    #: the fit's pull of the named shapes toward MediaPipe's scores, taken relative to the neutral
    #: (GenerationSettings.score_prior; 1: as strong as each shape's own geometry, the value that gave
    #: the rig's channels their meaning on every clip in benchmarks/arkit_rig.py; 0: geometry alone)
    score_prior: float = 1.0
    #: what a generated shape is made of, and its Laplacian smoothing, cm^2 (GenerationSettings)
    source: str = GenerationSettings.source
    smoothing: float = GenerationSettings.smoothing
    #: the closed-lip gap's weight in the fit of the finished model: the final refit, and every frame
    #: of a frozen model's take (GenerationSettings.lip_fit; 0: off)
    lip_fit: float = GenerationSettings.lip_fit
    #: how far past 1 the finished model's generated shapes may go in that fit (GenerationSettings.overdrive)
    overdrive: float = GenerationSettings.overdrive
    #: a residual over the threshold in several vertex groups grows one shape over them
    #: (GenerationSettings.join_growth; without the rig); False: one per group, the paper's split
    join_growth: bool = GenerationSettings.join_growth

    def generation(self) -> GenerationSettings:
        return GenerationSettings(policy=self.policy, threshold_mm=self.threshold_mm, tolerance_sse=self.tolerance_sse,
                                  groups=self.groups, max_shapes=self.max_shapes, score_prior=self.score_prior,
                                  source=self.source, smoothing=self.smoothing, lip_fit=self.lip_fit,
                                  overdrive=self.overdrive, rebase_neutral=self.relax_neutral,
                                  join_growth=self.join_growth)

    def __post_init__(self) -> None:
        """Every value is checked here, before any model loads (messages name the field)."""
        if self.rig not in RIGS:
            raise ValueError(f"rig: expected one of {RIGS}, got {self.rig!r}")
        from .blendshapes.adapt import TRANSFERS
        from .landmarks.tracker import ORIENTATIONS

        if self.rig_transfer not in TRANSFERS:
            raise ValueError(f"rig_transfer: expected one of {TRANSFERS}, got {self.rig_transfer!r}")
        if not self.score_prior >= 0:
            raise ValueError(f"score_prior: expected >= 0, got {self.score_prior}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation: expected one of {ORIENTATIONS}, got {self.orientation!r}")
        if self.rotate not in (0, 90, 180, 270):
            raise ValueError(f"rotate: expected 0, 90, 180 or 270 degrees, got {self.rotate}")
        # (field, lowest, highest or None, unit, the lowest itself allowed)
        for name, low, high, unit, closed in (("fov_deg", 1.0, 179.0, "degrees", False),
                                              ("min_cutoff", 0.0, None, "Hz", False), ("beta", 0.0, None, "", True),
                                              ("autosave_s", 0.0, None, "s", False),
                                              ("neutral_seconds", 0.0, None, "s", False)):
            value = getattr(self, name)
            above = value >= low if closed else value > low
            if not (np.isfinite(value) and above and (high is None or value <= high)):
                span = f"in ({low:g}, {high:g}]" if high is not None else f"{'>=' if closed else '>'} {low:g}"
                raise ValueError(f"{name}: expected {span} {unit}".rstrip() + f", got {value}")
        if self.threads < 1:
            raise ValueError(f"threads: expected >= 1, got {self.threads}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames: expected >= 1, got {self.max_frames}")
        self.generation()  # the generation settings validate themselves

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


STAGES = ("decode", "landmarks", "arkit", "geometry", "fit")


@dataclass
class CaptureStats:
    """Timing per stage (seconds), counts, and the rates derived from them. ``decode`` is the time the
    landmark stage waited for a decoded frame (decoding runs on its own thread)."""

    frames: int = 0
    faces: int = 0
    dropped: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall: float = 0.0
    #: seconds from the start to the first frame out of the landmark stage (the networks' loading),
    #: and in the end of the take (the final refinement and refit)
    startup: float = 0.0
    finish: float = 0.0

    def fps_by_stage(self) -> dict[str, float]:
        return {k: round(self.frames / v, 1) if v > 0 else None for k, v in self.seconds.items()}


class Capture:
    """One capture: wires the stages (landmarks, geometry, filter, gaze, fit and growth) and records
    the take.

    Use :func:`capture` for the one-call form.
    """

    def __init__(self, settings: CaptureSettings, input_name: str = "", resume: Session | None = None) -> None:
        self.settings = settings
        self.input_name = input_name
        self.stage: LandmarkStage | None = None
        self.scorer = None  # the ARKit network, when the stage does not score (see make_stage)
        self.filter = OneEuroFilter(settings.min_cutoff, settings.beta, enabled=settings.filter)
        # the iris has a filter of its own: a landmarks file without iris points leaves it NaN
        self.iris_filter = OneEuroFilter(settings.min_cutoff, IRIS_BETA, enabled=settings.filter)
        self.stats = CaptureStats()
        self.geometry: FaceGeometry | None = None
        self.generator: AutoGenerator | None = None
        self.readings = RigReadings()  # the gaze and the named shapes' readings, and their calibration
        self.neutral_frames = np.zeros(0, np.int64)
        # a neutral file is read here; a resumed take keeps its own neutral (set by _resume)
        self.neutral_stage = NeutralStage(settings.neutral if resume is None else "auto", settings.neutral_seconds)
        self._rows = TakeRows()
        self._landmarks: list[NDArray[np.float32]] = []
        self._metric_keep: dict[int, NDArray[np.float32]] = {}
        self._metric_rows: list[int] = []
        self._store: FrameStore | None = None
        self.image_size = (0, 0)
        self.offset_t = 0.0
        #: the newest fitted frame: metric landmarks (468, 3) cm, its FitResult, its iris points
        #: (10, 3) cm and its gaze (2, 2) rad (for live views)
        self.last_metric: NDArray[np.float64] | None = None
        self.last_fit = None
        self.last_iris: NDArray[np.float64] | None = None
        self.last_pose: NDArray[np.float64] | None = None
        self.has_images = True  # False when fed landmarks only (capture_landmarks): no image checks
        self._texture_ref = float("nan")  # the neutral's mouth texture (facemorph.occlusion)
        self._texture = float("nan")
        self.covered_frames = 0
        if resume is not None:
            self._resume(resume)

    # --- set-up -----------------------------------------------------------------------------------

    def make_stage(self) -> LandmarkStage:
        """The landmark stage; its networks are made on its own thread (denormals flushed there). The
        ARKit network runs on this (the consumer's) thread instead: the landmark network is the
        longest stage, and the consumer has time to spare (measured: 7.1 -> 6.2 ms a frame)."""
        from .landmarks import FaceTracker

        st = self.settings

        def tracker():
            return FaceTracker(orientation=st.orientation, threads=st.threads, flush_denormals=True,
                               backend=st.backend)

        if st.arkit:
            from .landmarks.arkit import ArkitScorer

            self.scorer = ArkitScorer(threads=1, backend=st.backend)
        self.stage = LandmarkStage(tracker)
        return self.stage

    def _resume(self, s: Session) -> None:
        self.neutral_stage.fixed = s.model.neutral
        self._rows.load(s)
        ref = s.provenance.get("mouth_texture_ref")
        self._texture_ref = float(ref) if isinstance(ref, int | float) else float("nan")
        self.image_size = s.image_size
        self.neutral_frames = s.neutral_frames
        self.offset_t = float(s.timestamps[-1]) + 1e-3 if s.n_frames else 0.0
        self._start_generator(s.model)
        self.generator.added_at = [int(i) for i in s.added_at]
        if s.eye_centres is not None and np.isfinite(s.eye_centres).all():
            self.readings.eyes = EyeModel(np.asarray(s.eye_centres, np.float64))
        if s.gaze_rest is not None:
            self.readings.gaze_rest = np.asarray(s.gaze_rest, np.float64)
        if s.arkit_rest is not None:
            self.readings.arkit_rest = np.asarray(s.arkit_rest, np.float64)
        if s.landmarks is not None:
            self._landmarks = list(s.landmarks)

    def _new_model(self, neutral: NDArray[np.float64]) -> tuple[BlendshapeModel, dict]:
        """The starting model on ``neutral`` (468, 3) cm: the adapted ARKit rig (and its template
        prior) or an empty model, by ``settings.rig``."""
        faces = load_canonical_face().faces
        if self.settings.rig == "arkit":
            from .blendshapes.template import arkit_rig

            model, adapted = arkit_rig(neutral, faces, self.settings.groups, self.settings.rig_transfer)
            return model, dict(zip(model.names, adapted, strict=True))
        return initial_model(neutral, faces, self.settings.groups), {}

    def _relaxed(self, model: BlendshapeModel, prior: dict) -> tuple[BlendshapeModel, dict]:
        """The rig with a relaxed mouth as its zero. MediaPipe reads expressions against a relaxed face;
        where it reads the neutral frames' mouth, jaw, cheeks or nose as expressed (above
        :data:`RELAX_MIN`), that much of each named shape is taken out of the neutral, so frames with less
        of it (a take that starts smiling and then talks) are still expressible, and those channels'
        scores are read as they are rather than relative to the neutral. A channel read near saturation
        (above :data:`RELAX_MAX`: the demo's smiling photo reads 0.9) stays as captured, since weight 1
        would leave it no room for more. The eyes and brows keep the person's own rest: MediaPipe's
        readings of relaxed faces there differ by person (browDown 0.01-0.33, eyeSquint ~0.4 on the
        shared clips)."""

        from .landmarks.arkit import ARKIT_NAMES

        shift = np.zeros_like(model.neutral)
        rest = self.readings.arkit_rest.copy()
        taken = []
        for name, delta in prior.items():
            j = ARKIT_NAMES.index(name) if name in ARKIT_NAMES else None
            if j is None or not name.startswith(RELAXED_PREFIXES) or not RELAX_MIN <= rest[j] <= RELAX_MAX:
                continue
            shift += rest[j] * delta
            rest[j] = 0.0
            taken.append(f"{name} {self.readings.arkit_rest[j]:.2f}")
        if not taken:
            return model, prior
        log.info("neutral relaxed: %s (MediaPipe's reading of the neutral frames)", ", ".join(taken))
        self.readings.arkit_rest = rest
        return replace(model, neutral=model.neutral - shift), prior

    def _start_generator(self, model: BlendshapeModel, prior: dict | None = None) -> None:
        from .gaze import EYE_LOOK_NAMES

        if prior is None:  # a resumed take: the prior again from the model's own neutral
            from .blendshapes.template import template_prior

            prior = template_prior(model, self.settings.rig_transfer)
        driven = tuple(n for n in EYE_LOOK_NAMES if n in prior)  # the gaze sets them, not the mesh
        settings = self.settings.generation()
        if self.neutral_stage.fixed is not None:  # a given neutral (a file, a resumed take, "set neutral now") stays
            settings = replace(settings, rebase_neutral=False)
        self.generator = AutoGenerator(model, settings, prior=prior, driven=driven)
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

    def process(self, item: LandmarkPacket) -> None:
        """Geometry, filter, calibration, gaze and fit for one frame from the landmark stage."""
        fr = item.frame
        st = self.stats
        st.frames += 1
        st.seconds["decode"] += item.decode_s
        st.seconds["landmarks"] += item.landmarks_s
        st.seconds["arkit"] += item.arkit_s
        t = fr.timestamp + self.offset_t
        h, w = fr.image.shape[:2]
        if self.image_size == (0, 0) or self.geometry is None:
            self.image_size = (w, h)
            ref = self.generator.model.neutral if self.generator else None
            self.geometry = self._geometry_for(w, h, ref)
        if self.settings.keep_landmarks:
            self._landmarks.append(_as_478(item.landmarks))
        found = bool(np.isfinite(item.landmarks[0, 0]))
        t0 = time.perf_counter()
        if not found:
            self.filter.reset()
            self.iris_filter.reset()
            self._record(t, False)
            return
        st.faces += 1
        if self.settings.occlusion_check and self.has_images:
            self._texture = mouth_texture(fr.image, item.landmarks)
        geom = self.geometry.solve_sequence(item.landmarks[None])
        metric = self.filter.filter(geom.metric[0], t)
        iris = self.iris_filter.filter(geom.iris[0], t)
        t1 = time.perf_counter()
        st.seconds["geometry"] += t1 - t0
        if item.arkit is None and self.scorer is not None:
            item.arkit = self.scorer(item.landmarks)
        t2 = time.perf_counter()
        st.seconds["arkit"] += t2 - t1
        if self.generator is None:
            row = self._record(t, True)
            self.neutral_stage.add(row, item.landmarks, t, self._texture)
        else:
            row = self._fit(metric, iris, geom.pose[0], t, arkit=item.arkit)
        self._rows.set("tongue_out", row, item.tongue_out)
        if item.arkit is not None:
            self._rows.set("arkit", row, item.arkit)
        if self.generator is None and self.neutral_stage.ready(len(self._rows)):
            self._calibrate()
        st.seconds["fit"] += time.perf_counter() - t2

    def _covered(self, texture: float) -> bool:
        """The mouth looks covered (facemorph.occlusion); False when unknown (NaN)."""
        return bool(texture < COVERED_TEXTURE_RATIO * self._texture_ref)

    def _fit(self, metric: NDArray[np.float64], iris: NDArray[np.float64], pose: NDArray[np.float64], t: float,
             row: int | None = None, texture: float | None = None, arkit: NDArray[np.float32] | None = None) -> int:
        gen = self.generator
        index = len(self._rows) if row is None else row
        covered = self._covered(self._texture if texture is None else texture)
        self.covered_frames += int(covered)
        # the first frames of a track come from the detector's box, not the landmarks' own region,
        # and jump while it settles (~2x the frame-to-frame motion): they are fitted but grow nothing
        settled = self.filter.samples > TRACK_SETTLE_FRAMES
        gaze = self.readings.gaze(iris, arkit)
        res = gen.step(metric, index, grow=settled and not covered,
                       named_target=self.readings.named_target(gen, arkit, gaze))
        self.last_metric, self.last_fit, self.last_iris, self.last_pose = metric, res, iris, pose
        if row is None:
            row = self._record(t, True, res, pose)
        else:
            self._rows.set_fit(row, res, pose)
        self._rows.set("signal_mm", row, gen.last_signal_mm)
        if gaze is not None:
            self._rows.set("gaze", row, gaze)
        if self.settings.keep_landmarks:
            self._metric_keep[row] = np.asarray(metric, np.float32)
        if self.settings.refit:
            if self._store is None:
                self._store = FrameStore((NUM_VERTICES, 3))
            self._store.append(metric)
            self._metric_rows.append(row)
        return row

    def set_neutral(self, metric: NDArray[np.float64]) -> None:
        """Start over from ``metric`` (468, 3) cm as the neutral: the model's shapes are dropped (the
        studio's "set neutral now"); frames already recorded keep their old weights. The eyes are
        calibrated again from the newest frame (the subject is taken to look at the camera)."""
        model, prior = self._new_model(check_vertices("metric", metric, NUM_VERTICES))
        self.neutral_stage.fixed = model.neutral
        self.neutral_stage.clear()
        self._texture_ref = self._texture
        self._start_generator(model, prior)
        if self.last_iris is not None and self.last_pose is not None:
            self.readings.calibrate_eyes(self.last_iris[None], self.last_pose[None])
        self.neutral_frames = np.array([len(self._rows) - 1], np.int64)
        if self._store is not None:  # old frames were fitted against another neutral: no refit for them
            self._store.close()
            self._store = None
            self._metric_rows = []
        log.info("neutral set from frame %d", self.neutral_frames[0])

    def _calibrate(self) -> None:
        """Set the neutral (and the eyeball centres) from the buffered frames, then fit them all."""
        w, h = self.image_size
        choice = self.neutral_stage.choose(self._geometry_for(w, h))
        if choice is None:
            return
        self.neutral_frames = choice.used
        if self.readings.arkit_rest is None:  # MediaPipe's reading of the neutral frames: its scores' zero
            self.readings.calibrate_scores(self._rows.get("arkit", choice.rows[choice.reference]))
        self._texture_ref = choice.texture_ref
        log.info("neutral set from %d frame(s)", max(len(choice.used), 1))
        given = self.neutral_stage.fixed is not None
        model, prior = self._new_model(choice.neutral)
        if self.settings.relax_neutral and prior and self.readings.arkit_rest is not None and not given:
            model, prior = self._relaxed(model, prior)
        self._start_generator(model, prior)
        # refine the geometry against the user's own neutral, calibrate the eyes on the neutral frames
        # (a resumed take keeps its eyes), and fit the buffered frames
        geom = self.geometry.solve_sequence(choice.landmarks)
        if self.readings.eyes is None:
            self.readings.calibrate_eyes(geom.iris[choice.reference], geom.pose[choice.reference])
        self.filter.reset()
        self.iris_filter.reset()
        for row, t, tex_i, metric, iris, pose in zip(choice.rows, choice.times, choice.textures, geom.metric,
                                                     geom.iris, geom.pose, strict=True):
            arkit = self._rows.get("arkit", int(row))
            self._fit(self.filter.filter(metric, t), self.iris_filter.filter(iris, t), pose, float(t), int(row),
                      float(tex_i), arkit if np.isfinite(arkit).all() else None)

    # --- the end ----------------------------------------------------------------------------------

    def finish(self) -> None:
        """Calibrate with what there is (a short take), refine the shapes, refit every frame."""
        if self.covered_frames:
            log.info("%d frames with the mouth covered did not grow the model", self.covered_frames)
        if self.generator is None and len(self.neutral_stage):
            self._calibrate()
        if self.generator is None:
            return
        refit = bool(self.settings.refit and self._store is not None and self._store.count)
        self.generator.finish(prune=refit)  # pruning renumbers the shapes: only when every frame is refitted
        if refit:
            solver = self.generator.output_solver()  # with the closed-lip term
            rows = np.asarray(self._metric_rows)
            done = 0
            for block in self._store.blocks():
                targets = self._row_targets(rows[done : done + len(block)])
                fit = solver.fit_many(block.astype(np.float64), targets)  # vectorised, warm-started
                for j, row in enumerate(rows[done : done + len(block)]):
                    self._rows.set_fit(int(row), fit.row(j), self._rows.get("pose", int(row)))
                done += len(block)

    def _row_targets(self, rows: NDArray[np.int64]) -> NDArray[np.float64] | None:
        """(len(rows), k) the recorded frames' named targets, in the model's shape order (the refit
        pulls as the online fit did)."""
        gen = self.generator
        if gen is None or not gen.prior:
            return None
        arkit, gaze = self._rows.get("arkit", rows), self._rows.get("gaze", rows)
        out = np.full((len(rows), gen.model.n_shapes), np.nan)
        for i in range(len(rows)):
            t = gen.targets(self.readings.named_target(gen, arkit[i], gaze[i]))
            if t is not None:
                out[i] = t
        return out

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
            landmarks=np.asarray(self._landmarks, np.float32).reshape(t, NUM_LANDMARKS, 3)
            if self.settings.keep_landmarks and len(self._landmarks) == t else None,
            metric=metric, signal_mm=r["signal_mm"], arkit=r["arkit"], tongue_out=r["tongue_out"],
            gaze=r["gaze"], eye_centres=self.readings.eyes.centres if self.readings.eyes is not None else None,
            gaze_rest=self.readings.gaze_rest, arkit_rest=self.readings.arkit_rest)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()


def _as_478(landmarks: NDArray[np.floating]) -> NDArray[np.float32]:
    """(478, 3) landmarks; a 468-point input (an older landmarks file) gets NaN iris rows."""
    lm = np.asarray(landmarks, np.float32)
    if len(lm) == NUM_LANDMARKS:
        return lm
    out = np.full((NUM_LANDMARKS, 3), np.nan, np.float32)
    out[: len(lm)] = lm
    return out


def _model_hashes() -> dict[str, str]:
    from .models import MODELS

    return {name: spec.onnx_sha256 for name, spec in MODELS.items()}


def capture(input: str | Path | FrameSource, output: str | Path | None = None, settings: CaptureSettings | None = None,
            resume: bool = False, stop: threading.Event | None = None,
            on_frame: Callable[[Capture, LandmarkPacket], None] | None = None, freeze: bool = False,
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
        from .export.vmc import VmcStreamer, blend_channels

        streamer = VmcStreamer(settings.stream)
    if freeze and cap.generator is not None:
        cap.generator.generate = False
        cap.generator.settings.refine_every = 0
        cap.generator.solver = cap.generator.output_solver()  # a finished model's fit, closed-lip term and all
    skip = previous.n_frames if previous is not None and not source.live else 0
    q: queue.Queue = queue.Queue(maxsize=8)
    stage = cap.make_stage()
    worker = threading.Thread(target=stage.run, args=(source, q, halt, settings.live or source.live, skip),
                              name="facemorph-landmarks", daemon=True)
    t_start = time.perf_counter()
    last_save = time.monotonic()
    worker.start()
    # one BLAS thread: the products here are small, and spinning BLAS threads take the cores from the
    # networks (measured: 8.1 -> 7.1 ms a frame)
    blas = threadpool_limits(1, user_api="blas")
    try:
        while True:
            item = q.get()
            if item is None:
                break
            if isinstance(item, BaseException):
                raise item
            if not cap.stats.frames:
                cap.stats.startup = time.perf_counter() - t_start
            cap.process(item)
            if streamer is not None and cap.generator is not None and cap._rows.last("found"):
                names = cap.generator.model.names
                names, values = blend_channels(names, cap._rows.last("weights")[: len(names)],
                                               cap._rows.last("tongue_out"))
                streamer.send(names, values, cap._rows.last("pose"), cap._rows.last("gaze"),
                              cap.readings.eyes.centres if cap.readings.eyes is not None else None)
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
        cap.stats.dropped = stage.dropped
        blas.restore_original_limits()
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
    t0 = time.perf_counter()
    cap.finish()
    st = cap.stats
    st.finish = time.perf_counter() - t0
    st.wall += st.finish
    session = cap.session()
    session.provenance["stats"] = {"fps": round(st.frames / st.wall, 1) if st.wall else None,
                                   "fps_by_stage": st.fps_by_stage(), "dropped": st.dropped,
                                   "startup_s": round(st.startup, 3), "finish_s": round(st.finish, 3),
                                   "interrupted": stop.is_set(), "covered_frames": cap.covered_frames, **stats}
    cap.close()
    if output is not None:
        session.save(output)
    return session


def capture_landmarks(stream: Iterable[tuple[float, NDArray[np.floating]]], image_size: tuple[int, int],
                      output: str | Path | None = None, settings: CaptureSettings | None = None,
                      stop: threading.Event | None = None, on_frame: Callable[[Capture], None] | None = None,
                      input_name: str = "landmarks", **overrides: Any) -> Session:
    """The capture after the landmark stage: geometry, filter, gaze, fitting and generation on a stream
    of ``(timestamp_s, image_landmarks (478, 3) or (468, 3))`` or ``(timestamp_s, image_landmarks,
    arkit (52,))`` (NaN rows where there is no face; 468 points have no gaze), from a landmarks file
    (``facemorph landmarks`` writes both) or :func:`facemorph.synthetic.landmark_stream`. Autosaves
    and refits like :func:`capture`; without the third item there are no ARKit scores."""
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
    for i, item in enumerate(stream):
        t, lm = item[0], item[1]
        arkit = np.asarray(item[2], np.float32) if len(item) > 2 else None
        cap.process(LandmarkPacket(Frame(shape_only, float(t), i), _as_478(lm), arkit=arkit))
        if on_frame is not None:
            on_frame(cap)
        if output is not None and time.monotonic() - last_save > settings.autosave_s:
            cap.session().save(output)
            last_save = time.monotonic()
        if stop.is_set():
            break
    cap.stats.wall = time.perf_counter() - t_start
    return _end_take(cap, output, stop)
