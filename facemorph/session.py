"""Capture sessions: the model plus its performance, in one versioned file.

A session is one ``.npz`` file (written atomically: a temp file in the same folder, then a rename;
read with ``allow_pickle=False``). Keys:

=====================  ==========================  ==============================================
key                    shape, dtype                meaning
=====================  ==========================  ==============================================
``session_format``     () int64                    layout version (this is version 2; 1 is read too)
``model.*``            see BlendshapeModel.arrays  neutral, deltas, names, faces, group_weights, ...
``timestamps``         (T,) float64                seconds
``found``              (T,) bool                   a face was found and fitted
``weights``            (T, k) float32              in [0, 1], generated ones to settings["overdrive"]; NaN: no face
``pose``               (T, 4, 4) float64           face frame -> camera frame, cm; NaN where no face
``rms_mm``, ``max_mm``  (T,) float64               fit error per frame, mm; NaN where no face
``sse_cm2``            (T,) float64                the paper's sum of squared errors, cm^2
``group_rms_mm``       (T, g) float64              per vertex group, mm
``added_at``           (s,) int64                  frames at which shapes were added
``neutral_frames``     (q,) int64                  frames averaged into the neutral (before it is relaxed or re-based)
``settings``           () str                      JSON: capture and generation settings
``provenance``         () str                      JSON: input, facemorph version, model hashes, date
``image_size``         (2,) int64                  width, height in pixels
``landmarks``          (T, 478, 3) float32         optional (--keep-landmarks): image pixels, 468
                                                   mesh points then 10 iris points ((T, 468, 3) in
                                                   version 1)
``metric``             (T, 468, 3) float32         optional (--keep-landmarks): cm, face frame
``signal_mm``          (T,) float64                optional: what generation compared with the
                                                   threshold at capture time (mm)
``arkit``              (T, 52) float32             optional: MediaPipe's ARKit scores in [0, 1]
                                                   (the blendshape network); NaN rows where no face
``arkit_names``        (52,) str                   their names (``_neutral`` first; subject's sides)
``tongue_out``         (T,) float32                optional: the landmark network's tongue-out score
``gaze``               (T, 2, 2) float32           optional: per eye (the subject's left, right) the
                                                   (yaw, pitch) in radians in the face frame
                                                   (facemorph.gaze); NaN where no face or no iris
``eye_centres``        (2, 3) float64              optional: eyeball centres, cm, face frame
``gaze_rest``          (2, 2) float64              optional: the neutral's gaze (rad), the eyeLook
                                                   shapes' zero
``arkit_rest``         (52,) float64               optional: MediaPipe's scores on the neutral
=====================  ==========================  ==============================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .blendshapes.model import BlendshapeModel
from .files import load_npz, save_npz, scalar_int
from .tolerances import WEIGHT_BOX_TOL

SESSION_FORMAT_VERSION = 2
PER_FRAME = ("timestamps", "found", "weights", "pose", "rms_mm", "max_mm", "sse_cm2", "group_rms_mm")
#: Optional per-frame arrays: name -> per-row shape.
OPTIONAL_PER_FRAME = {"signal_mm": (), "arkit": (52,), "tongue_out": (), "gaze": (2, 2)}
#: Landmark rows a session may keep: 478 (mesh and iris) or 468 (format 1).
LANDMARK_COUNTS = (478, 468)


@dataclass
class Session:
    """A model and its performance (see the module doc for every field's shape and units)."""

    model: BlendshapeModel
    timestamps: NDArray[np.float64]
    found: NDArray[np.bool_]
    weights: NDArray[np.float32]
    pose: NDArray[np.float64]
    rms_mm: NDArray[np.float64]
    max_mm: NDArray[np.float64]
    sse_cm2: NDArray[np.float64]
    group_rms_mm: NDArray[np.float64]
    added_at: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    neutral_frames: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    image_size: tuple[int, int] = (0, 0)
    landmarks: NDArray[np.float32] | None = None
    metric: NDArray[np.float32] | None = None
    signal_mm: NDArray[np.float64] | None = None
    arkit: NDArray[np.float32] | None = None
    tongue_out: NDArray[np.float32] | None = None
    gaze: NDArray[np.float32] | None = None
    eye_centres: NDArray[np.float64] | None = None
    gaze_rest: NDArray[np.float64] | None = None
    arkit_rest: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        t = len(self.timestamps)
        k, g = self.model.n_shapes, len(self.model.group_weights)
        want = {"timestamps": (t,), "found": (t,), "weights": (t, k), "pose": (t, 4, 4), "rms_mm": (t,),
                "max_mm": (t,), "sse_cm2": (t,), "group_rms_mm": (t, g)}
        for name, shape in want.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"{name}: expected shape {shape} for {t} frames, {k} shapes, {g} groups; "
                                 f"got {value.shape}")
        for name, tail in OPTIONAL_PER_FRAME.items():
            value = getattr(self, name)
            if value is not None and np.shape(value) != (t, *tail):
                raise ValueError(f"{name}: expected shape {(t, *tail)}, got {np.shape(value)}")
        if self.metric is not None and np.shape(self.metric) != (t, self.model.n_vertices, 3):
            raise ValueError(f"metric: expected shape ({t}, {self.model.n_vertices}, 3), got {np.shape(self.metric)}")
        if self.landmarks is not None and np.shape(self.landmarks) not in ((t, n, 3) for n in LANDMARK_COUNTS):
            raise ValueError(f"landmarks: expected shape ({t}, 478, 3), got {np.shape(self.landmarks)}")
        if self.eye_centres is not None and np.shape(self.eye_centres) != (2, 3):
            raise ValueError(f"eye_centres: expected shape (2, 3), got {np.shape(self.eye_centres)}")
        if self.gaze_rest is not None and np.shape(self.gaze_rest) != (2, 2):
            raise ValueError(f"gaze_rest: expected shape (2, 2), got {np.shape(self.gaze_rest)}")
        if self.arkit_rest is not None and np.shape(self.arkit_rest) != (52,):
            raise ValueError(f"arkit_rest: expected shape (52,), got {np.shape(self.arkit_rest)}")
        w = np.asarray(self.weights)
        ok = np.isfinite(w)
        # the finished model's fit lets generated shapes past 1, up to the take's overdrive
        upper = max(1.0, float(self.settings.get("overdrive", 1.0)))
        if ok.any() and (w[ok].min() < 0 or w[ok].max() > upper + WEIGHT_BOX_TOL):
            raise ValueError(f"weights: expected values in [0, {upper:g}] (the overdrive), got "
                             f"{w[ok].min():.4g}..{w[ok].max():.4g}")

    @property
    def n_frames(self) -> int:
        return len(self.timestamps)

    def calibration_only(self) -> Session:
        """This session without its frames: the model and what the capture calibrated (eyeball
        centres, the gaze and MediaPipe's readings at rest, the mouth's texture) and its settings;
        the start of a capture that fits new frames with this model (``facemorph fit``)."""
        from dataclasses import replace

        k, g = self.model.n_shapes, len(self.model.group_weights)
        return replace(self, timestamps=np.zeros(0), found=np.zeros(0, bool), weights=np.zeros((0, k), np.float32),
                       pose=np.zeros((0, 4, 4)), rms_mm=np.zeros(0), max_mm=np.zeros(0), sse_cm2=np.zeros(0),
                       group_rms_mm=np.zeros((0, g)), added_at=np.zeros(0, np.int64),
                       neutral_frames=np.zeros(0, np.int64), landmarks=None, metric=None, signal_mm=None, arkit=None,
                       tongue_out=None, gaze=None)

    @property
    def retargeted(self) -> bool:
        """The session drives another rig (``facemorph retarget``): its model is the target's."""
        return "retarget" in (self.provenance or {})

    def shape_counts(self) -> dict[str, int]:
        """``named``: the ARKit rig's shapes; ``correctives``: the generated shapes the model kept;
        ``added``: the shapes the generator added during the take (merging and pruning keep fewer).
        A retargeted session's shapes are the target's: all ``named`` 0, nothing added."""
        from .blendshapes.template import rig_group

        g = rig_group(self.model)
        named = int((np.asarray(self.model.shape_group) == g).sum()) if g is not None else 0
        added = 0 if self.retargeted else len(self.added_at)
        return {"named": named, "correctives": self.model.n_shapes - named, "added": added}

    def shapes_line(self) -> str:
        """The shape counts in words: "51 ARKit shapes + 10 correctives (12 added, 10 kept)"."""
        c = self.shape_counts()
        if self.retargeted:
            return f"{self.model.n_shapes} target shapes"
        kept = f"{c['correctives']} kept" if c["added"] != c["correctives"] else "all kept"
        what = "correctives" if c["named"] else "generated shapes"
        head = f"{c['named']} ARKit shapes + " if c["named"] else ""
        return f"{head}{c['correctives']} {what} ({c['added']} added, {kept})"

    def summary(self) -> dict[str, Any]:
        ok = self.found & np.isfinite(self.rms_mm)
        rms = self.rms_mm[ok]
        return {"frames": self.n_frames, "faces_found": int(self.found.sum()), "blendshapes": self.model.n_shapes,
                **{f"shapes_{k}": v for k, v in self.shape_counts().items()},
                "rms_mm_median": round(float(np.median(rms)), 4) if rms.size else None,
                "rms_mm_p95": round(float(np.quantile(rms, 0.95)), 4) if rms.size else None}

    def arrays(self) -> dict[str, NDArray]:
        out: dict[str, NDArray] = {"session_format": np.int64(SESSION_FORMAT_VERSION)}
        out.update({f"model.{k}": v for k, v in self.model.arrays().items()})
        for name in PER_FRAME:
            out[name] = np.asarray(getattr(self, name))
        out["added_at"] = np.asarray(self.added_at, np.int64)
        out["neutral_frames"] = np.asarray(self.neutral_frames, np.int64)
        out["settings"] = np.array(json.dumps(self.settings, sort_keys=True))
        out["provenance"] = np.array(json.dumps(self.provenance, sort_keys=True))
        out["image_size"] = np.asarray(self.image_size, np.int64)
        if self.landmarks is not None:
            out["landmarks"] = np.asarray(self.landmarks, np.float32)
        if self.metric is not None:
            out["metric"] = np.asarray(self.metric, np.float32)
        for name in OPTIONAL_PER_FRAME:
            value = getattr(self, name)
            if value is not None:
                out[name] = np.asarray(value, np.float64 if name == "signal_mm" else np.float32)
        if self.arkit is not None:
            from .landmarks.arkit import ARKIT_NAMES

            out["arkit_names"] = np.array(ARKIT_NAMES, dtype=np.str_)
        if self.eye_centres is not None:
            out["eye_centres"] = np.asarray(self.eye_centres, np.float64)
        if self.gaze_rest is not None:
            out["gaze_rest"] = np.asarray(self.gaze_rest, np.float64)
        if self.arkit_rest is not None:
            out["arkit_rest"] = np.asarray(self.arkit_rest, np.float64)
        return out

    def save(self, path: str | Path) -> Path:
        """Write atomically; an existing file stays intact if writing fails."""
        return save_npz(path, self.arrays())

    @classmethod
    def load(cls, path: str | Path) -> Session:
        """Read a session; ``ValueError`` naming the file for corrupt, foreign or future files."""
        data = load_npz(path)
        if "session_format" not in data:
            raise ValueError(f"{path}: not a facemorph session (no 'session_format')")
        version = scalar_int(data, "session_format", str(path))
        if version > SESSION_FORMAT_VERSION:
            raise ValueError(f"{path}: session format {version} is newer than this facemorph reads "
                             f"({SESSION_FORMAT_VERSION}); upgrade facemorph")
        if version < 1:
            raise ValueError(f"{path}: session format {version} is unknown")
        missing = [k for k in (*PER_FRAME, "model.neutral", "model.faces") if k not in data]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing}")
        model = BlendshapeModel.from_arrays({k[6:]: v for k, v in data.items() if k.startswith("model.")}, str(path))
        if "arkit" in data and "arkit_names" in data:
            from .landmarks.arkit import ARKIT_NAMES

            if tuple(str(x) for x in np.atleast_1d(data["arkit_names"])) != ARKIT_NAMES:
                raise ValueError(f"{path}: arkit_names: expected MediaPipe's 52 names in order")
        try:
            settings = json.loads(str(data.get("settings", "{}")))
            provenance = json.loads(str(data.get("provenance", "{}")))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: settings/provenance are not valid JSON ({exc})") from None
        try:
            return cls(model=model, **{k: data[k] for k in PER_FRAME},
                       added_at=data.get("added_at", np.zeros(0, np.int64)),
                       neutral_frames=data.get("neutral_frames", np.zeros(0, np.int64)),
                       settings=settings, provenance=provenance,
                       image_size=tuple(int(x) for x in data.get("image_size", np.zeros(2, np.int64))),
                       landmarks=data.get("landmarks"), metric=data.get("metric"),
                       eye_centres=data.get("eye_centres"), gaze_rest=data.get("gaze_rest"),
                       arkit_rest=data.get("arkit_rest"),
                       **{name: data.get(name) for name in OPTIONAL_PER_FRAME})
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from None

    def info(self) -> str:
        """A readable summary."""
        s = self.summary()
        p = self.provenance
        dur = float(self.timestamps[-1] - self.timestamps[0]) if self.n_frames > 1 else 0.0
        lines = [
            f"session: {self.n_frames} frames ({dur:.1f} s), {s['faces_found']} with a face",
            f"input: {p.get('input', '?')}  ({self.image_size[0]}x{self.image_size[1]})",
        ]
        if self.retargeted:
            how = p.get("retarget") or {}
            method = how.get("solved") or (f"map {how['map']}" if "map" in how else "?")
            lines += [
                f"retargeted onto a {self.model.n_shapes}-shape rig ({self.model.n_vertices} vertices) by "
                f"{method}; the weights drive the target's shapes",
                f"the capture's own fit (on the source model): RMS median {s['rms_mm_median']} mm, "
                f"p95 {s['rms_mm_p95']} mm",
            ]
        else:
            frozen = self.settings.get("generate") is False and str(self.settings.get("neutral", "")).endswith(".npz")
            lines += [
                f"model: {self.shapes_line()} on {self.model.n_vertices} vertices, "
                f"groups {', '.join(self.model.group_names)}"
                + (f"; frozen: the model of {self.settings['neutral']}" if frozen else ""),
                f"fit RMS: median {s['rms_mm_median']} mm, p95 {s['rms_mm_p95']} mm",
                f"shapes added at frames: {', '.join(str(int(i)) for i in self.added_at[:20])}"
                + (" ..." if len(self.added_at) > 20 else "") if len(self.added_at) else "no shape added",
                f"settings: rig {self.settings.get('rig', 'none')}, policy {self.settings.get('policy', '?')}, "
                f"threshold {self.settings.get('threshold_mm', '?')} mm",
            ]
        lines.append(f"facemorph {p.get('facemorph_version', '?')}, created {p.get('created', '?')}")
        if self.model.n_shapes:
            used = np.nanmax(np.where(np.isfinite(self.weights), self.weights, 0), axis=0) if self.n_frames else []
            pairs = zip(self.model.names, used, strict=True)
            lines.append("shapes: " + ", ".join(f"{n} (max {u:.2f})" for n, u in pairs))
        return "\n".join(lines)
