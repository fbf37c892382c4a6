"""Automatic blendshape generation: fit every frame, and grow the model when it cannot express one.

Policies
--------
``paper``
    The seed method, exactly: after fitting, when the frame's sum of squared vertex errors passes
    ``tolerance_sse`` (cm^2), add the frame's full delta (frame - neutral) once per vertex group.
``default``
    facemorph's policy. The fit residual is regularised (Laplacian smoothing, lip contact): what is
    left is the expression the basis misses, without the landmark noise. Only groups where that
    passes ``threshold_mm`` (RMS over the group) get a shape: the regularised residual, or the
    regularised full delta with ``source="delta"``, and only if it is novel: at least ``novelty`` of
    its norm lies outside the span of the existing shapes. With ``join_growth``, a residual that
    passes in two or more groups at once is one motion over them: it grows one shape, confined to
    those groups, in the joined group (the rig's correctives stay per group).
    Frames whose error is implausibly large (``max_plausible_mm``: tracking failure, occlusion) never
    create shapes. At ``max_shapes`` the least-used shape is pruned to make room, or the frame is
    skipped when every shape is in use. At the end of a take (:meth:`AutoGenerator.finish`) the
    shapes are refined, and :mod:`.selection` chooses which the model keeps: those that do not pay
    for themselves are removed, near-parallel ones of a group merged, ones of different groups that
    move together joined; weak shapes are replaced by what the shapes miss, and pairs that split one
    motion are merged, where the remembered frames say so.

Both refit the frame after adding, so the reported weights and error include the new shapes.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from ..validation import check_faces, check_vertices
from .groups import JOINED_GROUP, resolve_groups
from .model import BlendshapeModel
from .neutral import estimate_neutral
from .regularise import DEFAULT_LAMBDA_CM2, LIP_FIT_WEIGHT, LaplacianSmoother, apply_lip_contact, inner_lip_pairs
from .solver import BoundedSolver, FitResult
from .template import rig_group

log = logging.getLogger(__name__)

POLICIES = ("default", "paper")
#: A shape counts as saturated at weights above 1 - SATURATED; it is extended when the frame's
#: residual points its way with at least this cosine.
SATURATED = 1e-3
EXTEND_COS = 0.7
#: Refinement rounds at the end of a take (online rounds are 1 every ``refine_every`` frames): the
#: alternation has converged by 6 on benchmarks/blendshapes.py (3: +0.5% held-out RMS, 12: the same).
FINAL_REFINE_ITERATIONS = 6
#: Ridge of the shape refinement toward the current shapes, relative to trace(A^T A) / k.
REFINE_RIDGE = 1e-3
SOURCES = ("residual", "delta")
#: Usage (exponential moving average of a shape's weight) below which a shape may be pruned.
PRUNE_USAGE = 0.01
#: The refinement's pull of a named (template) shape toward its adapted template, per remembered
#: frame: the prior weighs as much as 0.5% of the reservoir's frames showing the template at full
#: weight, whatever the other shapes do. A shape the frames use (its weights' sum of squares well
#: above that) becomes this person's. benchmarks/arkit_rig.py: 0.0005-0.01 all meet the rig issue's
#: bounds; the stronger priors give ~0.01 higher channel correlation and ~0.05 mm more fit RMS.
PRIOR_REL = 0.005
#: A named shape is refined once the remembered frames exercise it: the sum of its squared weights
#: reaches this fraction of the frames (2%: e.g. 8% of the frames at weight 0.5). Below it, the
#: weights are small ones that explain what other shapes leave (on a synthetic take that moved only
#: jawOpen and a smile, eyeWide and eyeLook took weights ~0.08 and their shapes drifted by 150%),
#: and the shape is held at its template, with a ridge of HOLD_REL relative to trace(A^T A) / k.
MIN_EXERCISE = 0.02
HOLD_REL = 1e6
#: A named shape driven by a measurement (the eyeLook shapes, from the gaze) is pulled to its target
#: this hard, relative to the shape's own Gram diagonal: the fit then takes the measurement as is.
DRIVEN_REL = 1e3
#: How far past weight 1 a finished model's generated shapes may go when it fits frames (its
#: overdrive, :meth:`AutoGenerator.output_solver`): weight 1 is the strongest the learning take
#: showed, and a later take may go further. Named shapes stay in [0, 1]. Measured with
#: benchmarks/blendshapes.py (held-out x PCA bound at 1 / 1.5 / 2 / 3 / 5): d3 2.29 / 1.61 / 1.31 /
#: 1.19 / 1.19, d9 1.98 / 1.81 / 1.70 / 1.59 / 1.59, W040 1.20 / 1.13 / 1.13 / 1.13 / 1.13; the
#: synthetic sets 0.97 -> 0.96 and 0.995 at every value.
OVERDRIVE = 3.0
#: The end of a take re-bases an estimated neutral (:meth:`AutoGenerator.rebase_neutral`): the
#: remembered frames are fitted with the generated shapes' weights allowed down to -REBASE_REVERSE, and
#: each shape whose REBASE_QUANTILE-quantile weight c is below -REBASE_MIN goes into the neutral at c
#: (its delta lengthened by as much, so weight 1 stays the take's strongest). The neutral is estimated
#: from the frames nearest their median (:func:`.neutral.estimate_neutral`), part way along motions
#: that then run both ways from it, and a non-negative rig expresses one way only. It moves the
#: neutral to the low end of each shape's range, which is not always a more relaxed face: on the clips
#: 0.2-0.6 mm RMS, the inner lips 0.0-0.9 mm further apart. benchmarks/blendshapes.py (held-out RMS
#: mm, x PCA bound, without -> with): d3 0.753 -> 0.739 (1.11 -> 1.06x), d9 1.239 -> 1.217 (1.44 ->
#: 1.39x; lip gap 0.49 -> 0.35 mm), W040 0.581 -> 0.548 (1.13 -> 1.06x), ict-sparse 0.222 -> 0.220
#: (0.99x), ict the same. Quantile 0 / 0.01 / 0.05: d3 1.056 / 1.058 / 1.072x, d9 1.377 / 1.389 /
#: 1.411x, W040 1.046 / 1.065 / 1.069x, ict-sparse 0.997 / 0.990 / 0.990x; 0.01 stands against a stray
#: frame. Refining the shapes again afterwards undid most of it on the clips (d3 1.13x).
REBASE_QUANTILE = 0.01
REBASE_REVERSE = 1.0
REBASE_MIN = 0.01
#: Time constant of the usage average, in frames (~10 s at 30 fps).
USAGE_FRAMES = 300.0


@dataclass
class GenerationSettings:
    """How the model grows. Units: mm for ``threshold_mm``, cm^2 for ``tolerance_sse``."""

    policy: str = "default"
    threshold_mm: float = 1.0
    tolerance_sse: float | None = None
    groups: str = "three"
    max_shapes: int = 60
    source: str = "residual"
    smoothing: float = DEFAULT_LAMBDA_CM2
    lip_contact: bool = True
    #: weight of the closed-lip gap in the finished model's fit (:meth:`AutoGenerator.output_solver`;
    #: :class:`.solver.BoundedSolver`'s ``lip_weight``; 0: off)
    lip_fit: float = LIP_FIT_WEIGHT
    #: upper bound of the generated shapes' weights in the finished model's fit (OVERDRIVE; 1: none)
    overdrive: float = OVERDRIVE
    #: at the end of a take, move an estimated neutral to the low end of the generated shapes' ranges,
    #: so the frames need no weight below 0 (:meth:`AutoGenerator.rebase_neutral`; default policy,
    #: models without named shapes)
    rebase_neutral: bool = True
    #: a residual over the threshold in two or more vertex groups at once grows one shape over those
    #: groups, in the joined group (:data:`JOINED_GROUP`), instead of one shape per group (the paper's
    #: split); default policy, models without named shapes (the rig's correctives stay per group).
    #: Off by default: benchmarks/blendshapes.py, README "Growth across groups"
    join_growth: bool = False
    novelty: float = 0.3
    max_plausible_mm: float = 15.0
    l2: float = 1e-4
    lt: float = 0.0
    refine_every: int = 300
    #: frames remembered (a uniform reservoir) for refining the shapes: one minute at 30 fps, 15 MB
    #: at 468 points. 600 frames of a 1000-frame take: +7% held-out RMS (benchmarks/blendshapes.py)
    buffer_frames: int = 1800
    seed: int = 0
    #: the refinement's pull of named shapes toward their template (PRIOR_REL)
    prior_weight: float = PRIOR_REL
    #: the fit's pull of named shapes toward a per-frame reading (MediaPipe's scores), relative to
    #: each shape's own Gram diagonal (0: off)
    score_prior: float = 0.0

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy: expected one of {POLICIES}, got {self.policy!r}")
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        if not self.threshold_mm > 0:
            raise ValueError(f"threshold_mm: expected > 0 mm, got {self.threshold_mm}")
        if self.tolerance_sse is not None and not self.tolerance_sse > 0:
            raise ValueError(f"tolerance_sse: expected > 0 cm^2, got {self.tolerance_sse}")
        if self.max_shapes < 1:
            raise ValueError(f"max_shapes: expected >= 1, got {self.max_shapes}")
        if not self.smoothing >= 0:
            raise ValueError(f"smoothing: expected >= 0 cm^2 (0: off), got {self.smoothing}")
        if not (np.isfinite(self.lip_fit) and self.lip_fit >= 0):
            raise ValueError(f"lip_fit: expected finite >= 0 (0: off), got {self.lip_fit}")
        if not (np.isfinite(self.overdrive) and self.overdrive >= 1):
            raise ValueError(f"overdrive: expected finite >= 1 (1: weights stay in [0, 1]), got {self.overdrive}")
        if not 0 <= self.novelty < 1:
            raise ValueError(f"novelty: expected in [0, 1), got {self.novelty}")
        if self.refine_every < 0 or self.buffer_frames < 1:
            raise ValueError(f"refine_every, buffer_frames: expected >= 0 and >= 1, got "
                             f"{self.refine_every}, {self.buffer_frames}")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class SequenceFit:
    """Per-frame results of a fitted sequence (T frames, k shapes at the end).

    ``weights`` (T, k) float32 in [0, 1], generated shapes to ``overdrive`` in a finished model's fit
    (a shape added later has weight 0 before it existed);
    ``valid`` (T,) bool: frames that were fitted (NaN frames are gaps, with NaN weights and errors);
    ``rms_mm``, ``max_mm``, ``sse_cm2`` (T,); ``group_rms_mm`` (T, g); ``added_at`` frame indices;
    ``upper``, ``lower`` (k,) the weights' bounds in the fit (for ``facemorph.testing.assert_weights_valid``;
    ``lower`` is 0 but in a signed fit, :func:`fit_sequence`'s ``reverse``).
    """

    weights: NDArray[np.float32]
    valid: NDArray[np.bool_]
    rms_mm: NDArray[np.float64]
    max_mm: NDArray[np.float64]
    sse_cm2: NDArray[np.float64]
    group_rms_mm: NDArray[np.float64]
    added_at: list[int] = field(default_factory=list)
    upper: NDArray[np.float64] | None = None
    lower: NDArray[np.float64] | None = None

    def summary(self) -> dict:
        ok = self.valid & np.isfinite(self.rms_mm)
        rms = self.rms_mm[ok]
        return {"frames": len(self.valid), "blendshapes": int(self.weights.shape[1]),
                "rms_mm_median": round(float(np.median(rms)), 4) if rms.size else None,
                "rms_mm_p95": round(float(np.quantile(rms, 0.95)), 4) if rms.size else None,
                "added_at": [int(i) for i in self.added_at]}


class AutoGenerator:
    """The online loop: holds the growing model, its factorised solver and the regulariser.

    Parameters
    ----------
    model
        The starting model (its neutral, faces and groups; it may already have shapes).
    settings
        :class:`GenerationSettings`.
    vertex_weights
        (n,) per-vertex fit weighting M; default uniform.
    prior
        Named shapes: name -> adapted template delta (n, 3) cm (:func:`.template.arkit_rig`). Named
        shapes are refined toward their template, never pruned or extended, and pulled in the fit
        toward the per-frame ``target`` of :meth:`step`; the generated shapes are correctives.
    driven
        Names of named shapes whose weight a measurement sets (their ``target``, held hard).
    """

    def __init__(self, model: BlendshapeModel, settings: GenerationSettings | None = None,
                 vertex_weights: NDArray[np.float64] | None = None,
                 prior: dict[str, NDArray[np.float64]] | None = None, driven: tuple[str, ...] = ()) -> None:
        self.settings = settings or GenerationSettings()
        self.model = model
        self.prior = dict(prior or {})
        self.driven = tuple(driven)
        self.solver = self._make_solver(model, vertex_weights)
        s = self.settings
        self.smoother = (LaplacianSmoother(model.neutral, model.faces, s.smoothing)
                         if s.policy == "default" and s.smoothing > 0 and len(model.faces) else None)
        self.lip_pairs = inner_lip_pairs() if model.n_vertices == 468 else np.zeros((0, 2), np.int64)
        self.usage = np.zeros(model.n_shapes)
        self.added_at: list[int] = []  # the frame of every shape the generator added (one entry per shape)
        self._index = -1  # the frame being grown from (step's index)
        self.generate = True
        self._counter = model.n_shapes - sum(n in self.prior for n in model.names)  # generated so far
        # reservoir of past frames (uniform sample, bounded memory) for refining the shapes
        self._buffer = np.zeros((self.settings.buffer_frames, model.n_vertices, 3))
        # each remembered frame's targets for the named shapes, by name (the refinement's weight fits
        # pull toward them as the online fit did)
        self._target_names = list(self.prior)
        self._buffer_targets = np.full((self.settings.buffer_frames, len(self._target_names)), np.nan)
        self._buffered = 0
        self._seen = 0
        self._rng = np.random.default_rng(self.settings.seed)
        self.refinements = 0
        self.extended = 0
        self.pruned: list[str] = []  # the shapes the end of the take removed (.selection's prune and merge_pairs)
        self.replaced = 0  # the end of the take's kept replacement moves (.selection.replace_weak)
        self._reservoir_weights: NDArray[np.float64] | None = None  # the last reservoir fit's, a warm start
        #: what the last frame's generation test compared with the threshold (mm): the largest group
        #: RMS of the regularised residual (default policy), or the frame RMS (paper policy); NaN for
        #: a frame the growth did not test (a frozen model, a covered mouth, a settling track)
        self.last_signal_mm = float("nan")

    # --- shapes -----------------------------------------------------------------------------------

    def _make_solver(self, model: BlendshapeModel, vertex_weights, lip_weight: float = 0.0,
                     overdrive: float = 1.0, reverse: float = 0.0) -> BoundedSolver:
        """A solver for ``model`` with the named shapes' pulls toward their targets; generated shapes'
        weights bounded by [-``reverse``, ``overdrive``], named ones (pulled, driven, or the ARKit
        rig's) by [0, 1]."""
        eff = model.effective_deltas().reshape(model.n_shapes, 3 * model.n_vertices)
        diag = np.einsum("ij,ij->i", eff, eff)
        ridge = np.zeros(model.n_shapes)
        for j, name in enumerate(model.names):
            if name in self.driven:
                ridge[j] = DRIVEN_REL * diag[j]
            elif name in self.prior:
                ridge[j] = self.settings.score_prior * diag[j]
        rig = rig_group(model)
        named = np.array([n in self.driven or n in self.prior for n in model.names], bool)
        if rig is not None:
            named |= model.shape_group == rig
        return BoundedSolver(model, vertex_weights, l2=self.settings.l2, lt=self.settings.lt, shape_ridge=ridge,
                             lip_weight=lip_weight, upper=np.where(named, 1.0, overdrive),
                             lower=np.where(named, 0.0, -reverse))

    def output_solver(self, reverse: float = 0.0) -> BoundedSolver:
        """The fit a finished model gives the frames (the take's final refit, :func:`fit_sequence`):
        the generation's, plus the closed-lip gap term (``settings.lip_fit``) and the generated
        shapes' overdrive (``settings.overdrive``). Growth and refinement fit without them: on closed
        lips the lip term trades some of the face's error for the gap, and shapes grown from that
        trade came out worse (benchmarks/blendshapes.py: W040 5 -> 7 shapes, 1.20x -> 1.24x the PCA
        bound); in [0, 1] a shape's weight 1 stays the strongest the learning take showed.
        ``reverse`` (>= 0): how far below 0 the generated shapes may go (:func:`fit_sequence`)."""
        return self._make_solver(self.model, self.solver.mass, self.settings.lip_fit, self.settings.overdrive,
                                 reverse)

    def named(self) -> NDArray[np.bool_]:
        """(k,) which shapes are named (template) shapes."""
        return np.array([n in self.prior for n in self.model.names], bool)

    def targets(self, named_target: dict[str, float] | None) -> NDArray[np.float64] | None:
        """(k,) the fit's per-shape targets from a name -> value reading (NaN where none)."""
        if not named_target:
            return None
        return np.array([named_target.get(n, np.nan) for n in self.model.names], np.float64)

    def _install(self, model: BlendshapeModel) -> None:
        k = self.model.n_shapes
        if model.n_shapes > k and np.array_equal(model.deltas[:k], self.model.deltas):
            self.solver.add_shape(model)  # new shapes are correctives: no pull
        else:
            prev = self.solver.prev
            self.solver = self._make_solver(model, self.solver.mass)
            self.solver.prev = prev[: model.n_shapes] if len(prev) >= model.n_shapes else np.zeros(model.n_shapes)
        self.usage = np.concatenate([self.usage, np.full(model.n_shapes - len(self.usage), 1.0)])[: model.n_shapes]
        self.model = model

    def set_model(self, model: BlendshapeModel, warm_start: NDArray[np.float64] | None = None) -> None:
        """Put ``model`` (the same shapes, changed) in place of the current one; the solver follows and
        keeps its warm start (the last fit's weights), or takes ``warm_start`` (k,) instead."""
        if warm_start is not None and np.shape(warm_start) != (model.n_shapes,):
            raise ValueError(f"warm_start: expected ({model.n_shapes},) weights, got {np.shape(warm_start)}")
        prev = self.solver.prev if warm_start is None else np.asarray(warm_start, np.float64)
        self._install(model)
        self.solver.prev = prev

    def add_shape(self, delta: NDArray[np.float64], group: int, name: str | None = None,
                  at: int | None = None) -> None:
        """Add one shape (raw delta, cm) to the model, as is; ``at``: the frame it came from, recorded
        in :attr:`added_at` (one entry per shape added)."""
        self._counter += 1
        if at is not None:
            self.added_at.append(int(at))
        if name is None:
            name = (f"corrective_{self._counter:03d}" if self.prior
                    else f"shape{self._counter:03d}_{self.model.group_names[group]}")
        self._install(self.model.with_shape(delta, name, group))

    def remove_shapes(self, indices) -> None:
        """Delete shapes (by index) from the model; the solver and the usage counts follow."""
        idx = np.atleast_1d(np.asarray(indices, np.int64))
        if len(idx) and (idx.min() < 0 or idx.max() >= self.model.n_shapes):
            raise ValueError(f"indices: expected shape indices in [0, {self.model.n_shapes}), got {idx.tolist()}")
        keep = np.ones(self.model.n_shapes, bool)
        keep[idx] = False
        prev = self.solver.prev[keep] if len(self.solver.prev) == len(keep) else np.zeros(int(keep.sum()))
        self.model = self.model.without_shapes(idx)
        self.solver = self._make_solver(self.model, self.solver.mass)
        self.solver.prev = prev
        self.usage = self.usage[keep]

    def merge_shapes(self, i: int, j: int) -> None:
        """Shape ``i`` becomes ``D_i + D_j`` (same vertex group), and shape ``j`` is removed."""
        k = self.model.n_shapes
        if not (0 <= i < k and 0 <= j < k) or i == j:
            raise ValueError(f"i, j: expected two different shape indices in [0, {k}), got {i}, {j}")
        if self.model.shape_group[i] != self.model.shape_group[j]:
            raise ValueError(f"merge: shapes {self.model.names[i]!r} and {self.model.names[j]!r} are in different "
                             "vertex groups")
        deltas = self.model.deltas.copy()
        deltas[i] += deltas[j]
        names = list(self.model.names)
        names[i] = f"{names[i]}+{names[j]}"
        self._install(replace(self.model, deltas=deltas, names=names))
        self.remove_shapes([j])

    def paint_groups(self, group: int, vertices, value: float) -> None:
        """Set vertex-group ``group``'s weight to ``value`` at ``vertices`` (the studio's brush); the
        other groups there are rescaled so the weights still sum to one. The model's effective shapes
        change, so the solver is rebuilt."""
        w = self.model.group_weights.copy()
        g = len(w)
        if not 0 <= group < g:
            raise ValueError(f"group: expected a group index in [0, {g}), got {group}")
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"value: expected a weight in [0, 1], got {value}")
        idx = np.unique(np.asarray(vertices, np.int64))
        if len(idx) and (idx.min() < 0 or idx.max() >= self.model.n_vertices):
            raise ValueError(f"vertices: expected indices in [0, {self.model.n_vertices})")
        if group not in self._generation_groups():
            raise ValueError(f"group: {self.model.group_names[group]!r} is the template rig's own group (every "
                             "vertex, weight 1); paint one of the correctives' groups")
        others = [h for h in self._generation_groups() if h != group]  # a rig's own group stays whole
        if not others or not len(idx):
            return
        rest = w[others][:, idx].sum(axis=0)
        share = np.where(rest > 0, w[others][:, idx] / np.maximum(rest, 1e-300), 1.0 / len(others))
        w[group, idx] = value
        w[np.ix_(others, idx)] = share * (1.0 - value)
        self._install(replace(self.model, group_weights=w))

    def add_from_frame(self, frame: NDArray[np.float64], group: int | None = None, at: int | None = None) -> int:
        """Manual add: the frame's full delta for one group (or every group); returns shapes added.
        ``at``: the frame's index (recorded in :attr:`added_at`)."""
        groups = self._generation_groups() if group is None else [group]
        raw = check_vertices("frame", frame, self.model.n_vertices) - self.model.neutral
        for g in groups:
            self.add_shape(self._process(raw, frame), g, at=at)
        return len(groups)

    def _process(self, raw: NDArray[np.float64], frame: NDArray[np.float64]) -> NDArray[np.float64]:
        d = self.smoother(raw) if self.smoother is not None else raw
        if self.settings.lip_contact and self.settings.policy == "default":
            d = apply_lip_contact(d, raw, frame, self.model.neutral, self.lip_pairs)
        return d

    def _novelty(self, eff: NDArray[np.float64]) -> float:
        """Share of ``eff``'s (M-weighted) norm outside the span of the current effective shapes."""
        m3 = self.solver._m3
        v = eff.reshape(-1)
        norm2 = float(v @ (m3 * v))
        if norm2 <= 0:
            return 0.0
        if self.solver.k == 0:
            return 1.0
        b = self.solver._am @ v
        coef = np.linalg.solve(self.solver.hessian(), b)
        proj = coef @ self.solver._a
        r = v - proj
        return float(np.sqrt(max(r @ (m3 * r), 0.0) / norm2))

    def _generation_groups(self) -> list[int]:
        return generation_groups(self.model)

    def n_generated(self) -> int:
        """Shapes the generator made (all of them without a template rig; the correctives with one)."""
        return int((~self.named()).sum())

    def _make_room(self) -> bool:
        """``max_shapes`` caps the generated shapes: the least-used one is pruned to make room (a
        named shape never is)."""
        if self.n_generated() < self.settings.max_shapes:
            return True
        usage = np.where(self.named(), np.inf, self.usage)
        j = int(np.argmin(usage))
        if usage[j] > PRUNE_USAGE:
            return False
        log.info("pruning %s (usage %.4f) to make room", self.model.names[j], self.usage[j])
        self._install(self.model.without_shapes([j]))
        return True

    # --- the loop ---------------------------------------------------------------------------------

    def _remember(self, frame: NDArray[np.float64], named_target: dict[str, float] | None = None) -> None:
        size = len(self._buffer)
        self._seen += 1
        if self._buffered < size:
            j = self._buffered
            self._buffered += 1
        else:
            j = int(self._rng.integers(0, self._seen))
            if j >= size:
                return
        self._buffer[j] = frame
        if self._target_names:
            nt = named_target or {}
            self._buffer_targets[j] = [nt.get(n, np.nan) for n in self._target_names]

    def _buffer_target_rows(self) -> NDArray[np.float64] | None:
        """(b, k) the remembered frames' targets in the model's shape order (NaN where none)."""
        if not self._target_names:
            return None
        col = {n: i for i, n in enumerate(self._target_names)}
        out = np.full((self._buffered, self.model.n_shapes), np.nan)
        for j, name in enumerate(self.model.names):
            if name in col:
                out[:, j] = self._buffer_targets[: self._buffered, col[name]]
        return out

    def refine(self, iterations: int = 1) -> None:
        """Re-estimate every shape from the remembered frames: alternate bounded weight fits and
        per-vertex least squares for the deltas (each vertex's k x k system, batched), with a ridge
        toward the current shapes where a vertex constrains them weakly, and, for named shapes, a
        pull toward their adapted template (``prior_weight``): smile stays smile, and becomes this
        person's smile."""
        if self.model.n_shapes == 0 or self._buffered < 2 * self.model.n_shapes:
            return
        x = self._buffer[: self._buffered] - self.model.neutral
        targets = self._buffer_target_rows()
        for _ in range(iterations):
            a = self._solve_reservoir(self.solver, x + self.model.neutral, targets)
            ata = a.T @ a
            atx = (a.T @ x.reshape(len(x), -1)).reshape(len(a.T), *x.shape[1:])  # BLAS, not einsum
            wv = self.model.group_weights[self.model.shape_group].T  # (n, k): shape j's weight at vertex v
            k = self.model.n_shapes
            scale = np.trace(ata) / k + 1e-12
            ridge = np.full(k, REFINE_RIDGE * scale)
            anchor = self.model.deltas.copy()
            exercised = np.diag(ata) >= MIN_EXERCISE * len(x)
            for j, name in enumerate(self.model.names):
                if name in self.prior:
                    anchor[j] = self.prior[name]
                    # exercised: pulled toward its template; else (small weights that explain what other
                    # shapes leave) held at its template, so that it keeps its meaning
                    ridge[j] = max(self.settings.prior_weight * len(x), 1e-12) if exercised[j] else HOLD_REL * scale
            g = wv[:, :, None] * wv[:, None, :] * ata + np.diag(ridge)
            rhs = wv[:, :, None] * atx.transpose(1, 0, 2) + ridge[None, :, None] * anchor.transpose(1, 0, 2)
            deltas = np.linalg.solve(g, rhs).transpose(1, 0, 2)
            self.set_model(self.model.with_deltas(deltas))
        self.refinements += 1

    def step(self, frame: NDArray[np.float64], index: int = -1, grow: bool = True,
             named_target: dict[str, float] | None = None) -> FitResult:
        """Fit one frame (n, 3) cm; grow the model if the policy says so (and ``grow``: False for a
        frame known to be unreliable, e.g. a covered mouth); return the final fit. ``named_target``:
        this frame's reading of named shapes (name -> weight), which their pulls aim at."""
        target = self.targets(named_target)
        res = self.solver.fit(frame, target=target)
        s = self.settings
        self.last_signal_mm = float("nan")  # until this frame's growth test gives one (never stale)
        if self.generate and grow and res.rms_mm <= s.max_plausible_mm:
            self._remember(frame, named_target)
            # growth looks at what the shapes cannot explain geometrically: the fit without the pulls
            # toward the reading (a corrective must not learn to undo the prior). That fit leaves less
            # than the pulled one, so when the pulled fit's signal is under the threshold (most frames)
            # the second fit is skipped and its signal taken as the bound
            missed = None
            if target is not None and s.policy == "default":
                missed = self._missed(res, frame)
                if missed[1].max() > s.threshold_mm:
                    res_g, missed = self.solver.fit_geometric(frame), None
                else:
                    res_g = res
            else:
                res_g = res if target is None else self.solver.fit_geometric(frame)
            self._index = index
            changed = self._grow(frame, res_g, missed)
            if s.policy == "default" and s.refine_every and self._seen % s.refine_every == 0:
                self.refine()
                changed = True
            if changed:
                res = self.solver.fit(frame, target=self.targets(named_target))
        if self.model.n_shapes:
            decay = 1.0 / USAGE_FRAMES
            self.usage = (1 - decay) * self.usage + decay * res.weights
        return res

    def _missed(self, res: FitResult, frame: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The default policy's generation signal: the regularised residual (n, 3) cm (the expression
        the shapes miss, without the landmark noise, which alone would pass any threshold near the
        noise level) and each vertex group's RMS of it (g,) mm (0 for the rig's own group)."""
        gw = self.model.group_weights
        missed = self._process(res.residual, frame)
        e2 = (missed**2).sum(axis=1)
        signal_mm = 10.0 * np.sqrt((gw @ e2) / np.maximum(gw.sum(axis=1), 1e-300))
        signal_mm[~np.isin(np.arange(len(gw)), self._generation_groups())] = 0.0
        return missed, signal_mm

    def _grow(self, frame: NDArray[np.float64], res: FitResult,
              missed: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> int:
        s = self.settings
        gw = self.model.group_weights
        if s.policy == "paper":
            self.last_signal_mm = res.rms_mm
            tol = s.tolerance_sse if s.tolerance_sse is not None else (s.threshold_mm / 10.0) ** 2 * len(frame)
            if res.sse_cm2 <= tol:
                return 0
            raw = frame - self.model.neutral
            n = 0
            for g in self._generation_groups():
                if self.n_generated() >= s.max_shapes:
                    break
                self.add_shape(raw, g, at=self._index)
                n += 1
            return n
        missed, signal_mm = self._missed(res, frame) if missed is None else missed
        self.last_signal_mm = float(signal_mm.max())
        over = np.flatnonzero(signal_mm > s.threshold_mm)
        if s.tolerance_sse is not None and res.sse_cm2 <= s.tolerance_sse:
            over = over[:0]
        if not len(over):
            return 0
        d = missed if s.source == "residual" else self._process(frame - self.model.neutral, frame)
        if s.join_growth and len(over) >= 2 and not self.prior:
            # one motion over several groups: one shape, confined to the groups it passed in
            eff = gw[over].sum(axis=0)[:, None] * d
            if self._novelty(eff) < s.novelty or not self._make_room():
                return 0
            self.add_shape(eff, self.joined_group_index(), at=self._index)
            return 1
        n = 0
        for g in over[np.argsort(-signal_mm[over])]:
            eff = gw[g][:, None] * d
            if s.source == "residual" and self._extend_saturated(int(g), eff, missed, res.weights):
                n += 1
                continue
            if self._novelty(eff) < s.novelty or not self._make_room():
                continue
            self.add_shape(d, int(g), at=self._index)
            n += 1
        return n

    def _extend_saturated(self, g: int, eff: NDArray[np.float64], missed: NDArray[np.float64],
                          weights: NDArray[np.float64]) -> bool:
        """Grow a shape of group ``g`` that is at full weight when the frame goes further the same way.

        A shape born at the onset of an expression saturates at weight 1 as the expression grows; rather
        than piling a new shape on it for every step, its delta absorbs the residual when they point the
        same way (cosine >= EXTEND_COS), so weight 1 stays the expression's extreme, as animators expect.
        """
        sg = self.model.shape_group
        w = np.zeros(len(sg))
        w[: min(len(weights), len(sg))] = weights[: len(sg)]  # shapes added this frame: weight 0
        sat = np.flatnonzero((sg == g) & (w >= 1.0 - SATURATED) & ~self.named())  # named shapes keep meaning
        if not len(sat):
            return False
        m3 = self.solver._m3
        v = eff.reshape(-1)
        vn = np.sqrt(v @ (m3 * v))
        rows = self.solver._a[sat]
        cos = (rows * m3) @ v / np.maximum(np.sqrt(np.einsum("ij,ij->i", rows * m3, rows)) * vn, 1e-300)
        j = int(np.argmax(cos))
        if cos[j] < EXTEND_COS:
            return False
        deltas = self.model.deltas.copy()
        deltas[sat[j]] += missed
        self.set_model(self.model.with_deltas(deltas))
        self.extended += 1
        return True

    @property
    def n_remembered(self) -> int:
        """How many frames the reservoir holds (at most ``settings.buffer_frames``)."""
        return self._buffered

    def fit_remembered(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The remembered frames fitted each on its own (the refinement's weights): (b, k) weights and
        the (b, 3n) residuals, cm."""
        x = self._buffer[: self._buffered]
        sv = self.solver
        a = self._solve_reservoir(sv, x, self._buffer_target_rows())
        return a, x.reshape(len(x), -1) - sv._neutral - a @ sv._a

    def _solve_reservoir(self, solver: BoundedSolver, frames: NDArray[np.float64],
                         targets: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """The remembered frames' weights (b, k), each frame on its own, warm-started from its last
        weights when the shape count still matches (the same answers: the solver is exact)."""
        last = self._reservoir_weights
        start = last if last is not None and last.shape == (len(frames), solver.k) else None
        a = solver.solve_many(frames, chain=False, targets=targets, start=start)
        self._reservoir_weights = a
        return a

    def joined_group_index(self) -> int:
        """The joined group's index (:data:`JOINED_GROUP`), made on first use: weight 1 on every vertex."""
        g = joined_group(self.model)
        if g is None:
            model = self.model
            self._install(replace(model, group_weights=np.vstack([model.group_weights, np.ones((1, model.n_vertices))]),
                                  group_names=[*model.group_names, JOINED_GROUP]))
            g = len(self.model.group_names) - 1
        return g

    def finish(self, iterations: int = FINAL_REFINE_ITERATIONS, prune: bool = True) -> None:
        """End of a take: refine every shape on the remembered frames, then (``prune``) remove the
        shapes that do not pay for themselves, replace weak ones where that lowers the
        remembered frames' error and merge pairs that split one motion (:mod:`.selection`: its
        :func:`~.selection.prune`, :func:`~.selection.replace_weak`, :func:`~.selection.merge_pairs`),
        then re-base the neutral (``settings.rebase_neutral``, a model without named shapes;
        :meth:`rebase_neutral`); default policy only. Pruning renumbers the shapes: the frames are to
        be refitted after it."""
        # the selection moves work on a generator: imported here, so the two modules stay acyclic
        from .selection import merge_pairs, prune, replace_weak

        if self.settings.policy == "default" and self.settings.refine_every:
            self.refine(iterations)
            if prune:
                self.pruned = prune(self)
                self.replaced = replace_weak(self)
                self.pruned += merge_pairs(self)
            if self.settings.rebase_neutral and not self.prior:
                self.rebase_neutral()

    def rebase_neutral(self) -> NDArray[np.float64]:
        """Move the neutral to the low end of the generated shapes' ranges on the remembered frames.

        The frames are fitted with the generated shapes' weights allowed below 0 (to
        -:data:`REBASE_REVERSE`); a shape j whose low quantile there (:data:`REBASE_QUANTILE`), c_j, is
        under -:data:`REBASE_MIN` goes into the neutral at c_j (B0 += c_j W_j D_j) and its delta
        becomes (1 - c_j) D_j: the frames' weights map from [c_j, 1] onto [0, 1], so the motion either
        side of the old neutral is one shape's range, and the fit needs no weight below 0. Named
        shapes are left alone. The frames are to be refitted after it. Returns c (k,), 0 where nothing
        moved."""
        k = self.model.n_shapes
        c = np.zeros(k)
        if k == 0 or self._buffered < 2:
            return c
        x = self._buffer[: self._buffered]
        signed = self._make_solver(self.model, self.solver.mass, reverse=REBASE_REVERSE)
        a = signed.solve_many(x, chain=False, targets=self._buffer_target_rows())
        c = np.minimum(np.quantile(a, REBASE_QUANTILE, axis=0), 0.0)
        c[self.named() | (c > -REBASE_MIN)] = 0.0
        if not c.any():
            return c
        model = self.model
        neutral = model.neutral + np.einsum("k,knc->nc", c, model.effective_deltas())
        self.set_model(replace(model, neutral=neutral, deltas=model.deltas * (1.0 - c)[:, None, None]))
        moved = np.flatnonzero(c)
        log.info("neutral re-based along %d generated shapes (%s), %.3g mm RMS", len(moved),
                 ", ".join(f"{model.names[j]} {c[j]:.2f}" for j in moved[:8]) + (" ..." if len(moved) > 8 else ""),
                 10.0 * float(np.sqrt(((neutral - model.neutral) ** 2).sum(axis=1).mean())))
        return c

    def run(self, frames: NDArray[np.float64]) -> SequenceFit:
        """Step through (T, n, 3) frames (NaN frames are gaps), then :meth:`finish`.

        The per-frame results are those of the online pass (the model as it was at each frame).
        """
        fit = _collect(self, frames, grow=True)
        names = list(self.model.names)
        self.finish()
        if self.model.names != names:  # pruned: the online weights of the shapes kept, in their order
            col = [names.index(n) for n in self.model.names]
            fit.weights = fit.weights[:, col]
            fit.upper = None if fit.upper is None else fit.upper[col]
            fit.lower = None if fit.lower is None else fit.lower[col]
        return fit


def _collect(gen: AutoGenerator, frames: NDArray[np.float64], grow: bool) -> SequenceFit:
    t = len(frames)
    g = len(gen.model.group_weights)
    rows: list[NDArray[np.float64] | None] = []
    rms, mx, sse = np.full(t, np.nan), np.full(t, np.nan), np.full(t, np.nan)
    grp = np.full((t, g), np.nan)  # widened if a group is made during the take (the joined group)
    valid = np.isfinite(frames).all(axis=(1, 2))
    gen.generate = grow and gen.generate
    for i in range(t):
        if not valid[i]:
            rows.append(None)
            continue
        res = gen.step(frames[i], i)
        rows.append(res.weights)
        if len(res.group_rms_mm) > grp.shape[1]:
            grp = np.hstack([grp, np.full((t, len(res.group_rms_mm) - grp.shape[1]), np.nan)])
        rms[i], mx[i], sse[i], grp[i] = res.rms_mm, res.max_mm, res.sse_cm2, res.group_rms_mm
    k = gen.model.n_shapes
    w = np.full((t, k), np.nan, np.float32)
    for i, r in enumerate(rows):
        if r is not None:
            w[i, :] = 0.0
            w[i, : len(r)] = r[:k]
    return SequenceFit(w, valid, rms, mx, sse, grp, list(gen.added_at), gen.solver.upper.copy(),
                       gen.solver.lower.copy())


def joined_group(model: BlendshapeModel) -> int | None:
    """Index of the group of joined shapes (:data:`JOINED_GROUP`), or None (nothing joined yet)."""
    return model.group_names.index(JOINED_GROUP) if JOINED_GROUP in model.group_names else None


def generation_groups(model: BlendshapeModel) -> list[int]:
    """The vertex groups that generated shapes grow in: all but a template rig's own group and the
    group of joined shapes. They partition the face (harmonic weights sum to 1)."""
    skip = {rig_group(model), joined_group(model)}
    return [g for g in range(len(model.group_weights)) if g not in skip]


def split_joined(model: BlendshapeModel) -> tuple[NDArray[np.float64], NDArray[np.int64], list[str]]:
    """The model's effective deltas with each joined shape (:data:`JOINED_GROUP`) split again by the
    vertex groups it was joined across, for what reads shapes as local motions (a geometric match onto
    another rig): its parts sum to it, and all move with its one weight.

    Returns
    -------
    parts : (p, n, 3) float64 cm, p >= k; owner : (p,) int64, the shape each part belongs to;
    names : p names (a part is ``"<shape>@<group>"``).
    """
    eff = model.effective_deltas()
    joined = joined_group(model)
    if joined is None:
        return eff, np.arange(model.n_shapes), list(model.names)
    local = generation_groups(model)
    parts, owner, names = [], [], []
    for j, name in enumerate(model.names):
        if model.shape_group[j] != joined or not local:
            parts.append(eff[j])
            owner.append(j)
            names.append(name)
            continue
        for g in local:  # a partition of the face: the parts sum to the shape
            parts.append(model.group_weights[g][:, None] * eff[j])
            owner.append(j)
            names.append(f"{name}@{model.group_names[g]}")
    return np.stack(parts) if parts else eff, np.asarray(owner, np.int64), names


def initial_model(neutral: NDArray[np.float64], faces: NDArray[np.int64], groups: str = "three") -> BlendshapeModel:
    """An empty model on ``neutral`` with the vertex groups of ``groups`` (a preset or TOML path)."""
    names, weights = resolve_groups(groups, neutral, faces)
    return BlendshapeModel(neutral=neutral, faces=faces, group_weights=weights, group_names=names)


def autogen(frames: NDArray[np.float64], faces: NDArray[np.int64], neutral: NDArray[np.float64] | None = None,
            settings: GenerationSettings | None = None, neutral_frames: slice | None = None,
            ) -> tuple[BlendshapeModel, SequenceFit]:
    """One call: estimate the neutral if needed, then generate a model online over ``frames``.

    Parameters
    ----------
    frames
        (T, n, 3) float64 cm; NaN frames are gaps.
    faces
        (m, 3) int64 triangles.
    neutral
        (n, 3) cm; default estimated robustly from ``neutral_frames`` (default all frames), and then
        re-based at the end (``settings.rebase_neutral``). A given neutral is kept as it is.
    """
    settings = settings or GenerationSettings()
    frames = np.asarray(frames, np.float64)
    if frames.ndim != 3 or frames.shape[2] != 3 or len(frames) == 0:
        raise ValueError(f"frames: expected a non-empty (T, n, 3) array, got {frames.shape}")
    n = frames.shape[1]
    faces = check_faces("faces", faces, n)
    if neutral is None:
        neutral, _ = estimate_neutral(frames, neutral_frames)
    elif settings.rebase_neutral:  # the caller's neutral is the model's zero
        settings = replace(settings, rebase_neutral=False)
    neutral = check_vertices("neutral", neutral, n)
    gen = AutoGenerator(initial_model(neutral, faces, settings.groups), settings)
    fit = gen.run(frames)
    return gen.model, fit


def fit_sequence(model: BlendshapeModel, frames: NDArray[np.float64], l2: float = 1e-4, lt: float = 0.0,
                 lip_fit: float = LIP_FIT_WEIGHT, overdrive: float = OVERDRIVE, reverse: float = 0.0) -> SequenceFit:
    """Fit (T, n, 3) frames with the model frozen (``lip_fit``: the closed-lip gap term's weight;
    ``overdrive``: the generated shapes' upper bound; :class:`GenerationSettings`).

    ``reverse`` (>= 0, default 0): a signed fit, the generated shapes' weights down to -``reverse``
    (a shape's motion run backwards; named shapes stay >= 0). It is an analysis fit, not an animation
    one: exports and the live path keep weights >= 0. benchmarks/blendshapes.py measures what the
    sign is worth against the PCA bound, whose coefficients are signed."""
    frames = np.asarray(frames, np.float64)
    if frames.ndim != 3 or frames.shape[1:] != (model.n_vertices, 3):
        raise ValueError(f"frames: expected (T, {model.n_vertices}, 3) to match the model, got {frames.shape}")
    if not (np.isfinite(reverse) and reverse >= 0):
        raise ValueError(f"reverse: expected finite >= 0 (0: weights >= 0), got {reverse}")
    gen = AutoGenerator(model, GenerationSettings(l2=l2, lt=lt, smoothing=0.0, lip_fit=lip_fit, overdrive=overdrive))
    gen.generate = False
    gen.solver = gen.output_solver(reverse)
    return _collect(gen, frames, grow=False)
