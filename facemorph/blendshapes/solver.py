"""Bounded least-squares blendshape fitting.

Per frame, with ``A`` the (3n, k) matrix of effective deltas and ``M`` per-vertex weights:

    a = argmin ||F - S(a)||^2_M + l2 ||a||^2 + lt ||a - a_prev||^2 + sum_j r_j (a_j - p_j)^2,   0 <= a <= 1

where ``r`` (k,) is an optional per-shape pull toward a per-frame target ``p`` (a prior on the
weights, e.g. another estimator's reading; 0 by default). On a frame whose lips are closed (every
facing inner-lip pair of the 468 face at most its neutral gap plus ``LIP_CONTACT_CM``), the optional
lip term ``lw * sum_pairs ||(S_u - S_l) - (F_u - F_l)||^2`` also asks the fit for the frame's own
lip gap: what a viewer sees of closed lips is their gap, and a model that explains the face well on
average may still leave them a fraction of a millimetre open (the paper's gaping lips, in the fit).

The normal matrix ``H = A^T M A + (l2 + lt) I`` is precomputed once per model (and grown by one
row and column when a shape is added), and so is the closed-lip frames' ``H + lw D^T D`` (``D`` the
shapes' lip-gap rows); each frame solves the box-constrained QP
``min 1/2 a^T H a - c^T a`` with ``c = A^T M (F - B0) + lt a_prev`` exactly, by block principal
pivoting warm-started from the previous frame's active set (compiled: :mod:`.bpp`). A frame costs one
(3n x k) product plus a few small Cholesky solves; :meth:`BoundedSolver.fit_many` fits a whole
sequence with one matrix product.

:func:`solve_box_qp` is the same algorithm in plain numpy, kept for small one-off problems (the
retargeting's matching) and as a second implementation that the tests hold the compiled one to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf, dpotrs

from ..tolerances import GRAM_RIDGE_REL, KKT_RTOL
from ..validation import as_array, check_vertices
from .bpp import BoxQP
from .model import BlendshapeModel
from .regularise import closed_gap_limit, inner_lip_pairs

#: Upper bound on active-set iterations; each one fixes or frees a variable, so 3k is ample.
MAX_ITER_PER_SHAPE = 3
#: Block-pivoting rounds allowed without fewer infeasibilities before the single-pivot rule (Judice-Pires: 3).
BPP_TRIES = 3


@dataclass
class FitResult:
    """One frame's fit.

    Attributes
    ----------
    weights : (k,) float64 in [lower, upper] (the solver's bounds)
    rms_mm : float
        Root mean square vertex error, mm.
    max_mm : float
        Largest vertex error, mm.
    sse_cm2 : float
        The paper's sum of squared vertex errors, cm^2.
    group_rms_mm : (g,) float64
        RMS error within each vertex group (weighted by the group's weights), mm.
    residual : (n, 3) float64
        F - S(a), cm.
    """

    weights: NDArray[np.float64]
    rms_mm: float
    max_mm: float
    sse_cm2: float
    group_rms_mm: NDArray[np.float64]
    residual: NDArray[np.float64]


@dataclass
class SequenceErrors:
    """The fits of T frames: ``weights`` (T, k); ``rms_mm``, ``max_mm`` (T,) mm; ``sse_cm2`` (T,) cm^2;
    ``group_rms_mm`` (T, g) mm."""

    weights: NDArray[np.float64]
    rms_mm: NDArray[np.float64]
    max_mm: NDArray[np.float64]
    sse_cm2: NDArray[np.float64]
    group_rms_mm: NDArray[np.float64]

    def row(self, i: int) -> FitResult:
        """Frame ``i`` as a :class:`FitResult` (without the residual: None)."""
        return FitResult(self.weights[i], float(self.rms_mm[i]), float(self.max_mm[i]), float(self.sse_cm2[i]),
                         self.group_rms_mm[i], None)


def _cholesky(h: NDArray[np.float64]) -> NDArray[np.float64]:
    c, info = dpotrf(h, lower=1, clean=0, overwrite_a=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"normal matrix not positive definite (dpotrf info {info})")
    return c


class FactorCache:
    """Cholesky factors of principal submatrices of one H, keyed by the free set.

    Along a coherent sequence the free set at the solution rarely changes between frames, so the
    factor of the last few free sets is reused (LAPACK directly: this is the per-frame loop).
    """

    def __init__(self, h: NDArray[np.float64], size: int = 16) -> None:
        self.h = h
        self.size = size
        self._factors: dict[bytes, NDArray[np.float64]] = {}

    def solve(self, free: NDArray[np.bool_], rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        key = free.tobytes()
        c = self._factors.get(key)
        if c is None:
            c = _cholesky(self.h[free][:, free])
            if len(self._factors) >= self.size:
                self._factors.pop(next(iter(self._factors)))
            self._factors[key] = c
        return dpotrs(c, rhs, lower=1)[0]


def solve_box_qp(h: NDArray[np.float64], c: NDArray[np.float64], lo: float | NDArray[np.floating] = 0.0,
                 hi: float | NDArray[np.floating] = 1.0, x0: NDArray[np.float64] | None = None,
                 factors: FactorCache | None = None) -> NDArray[np.float64]:
    """Exact minimiser of ``1/2 x^T H x - c^T x`` subject to ``lo <= x <= hi``, H symmetric positive definite
    (``lo`` and ``hi`` scalars or (k,) per variable).

    Block principal pivoting (Judice and Pires 1994) on the KKT conditions: each variable is free, at
    ``lo`` or at ``hi``; solve the free system, then move *every* infeasible variable (a free one out
    of the box, a bound one whose multiplier has the wrong sign) to the other side. When that stops
    reducing the number of infeasibilities, Murty's single-pivot rule takes over, which guarantees
    termination; the answer is the exact solution of the final free system. Warm-started from the
    bound pattern of ``x0`` (the previous frame), a coherent sequence needs one or two solves.
    ``factors`` (for this ``h``) reuses Cholesky factors across calls.
    """
    k = len(c)
    if k == 0:
        return np.zeros(0)
    if factors is None:
        factors = FactorCache(h)
    lo = np.broadcast_to(np.asarray(lo, np.float64), (k,))
    hi = np.broadcast_to(np.asarray(hi, np.float64), (k,))
    if x0 is None:
        state = np.zeros(k, np.int8)  # 0 free, -1 at lo, +1 at hi
    else:
        x0 = np.asarray(x0, np.float64)
        state = np.where(x0 <= lo, -1, np.where(x0 >= hi, 1, 0)).astype(np.int8)
    tol = KKT_RTOL * float(np.abs(c).max())  # relative to the problem; 0 when c = 0 (then g = 0 too)
    x = np.empty(k)
    best, tries = k + 1, BPP_TRIES
    for _ in range(MAX_ITER_PER_SHAPE * k + 10):
        free = state == 0
        at_lo, at_hi = state < 0, state > 0
        x[:] = 0.0
        x[at_lo] = lo[at_lo]
        x[at_hi] = hi[at_hi]
        if free.any():
            # bound variables' pull on the free ones: one matvec with the free entries at zero
            x[free] = factors.solve(free, c[free] - h[free] @ x)
        g = h @ x - c
        infeasible = (free & ((x < lo - tol) | (x > hi + tol))) | (at_lo & (g < -tol)) | (at_hi & (g > tol))
        n_bad = int(np.count_nonzero(infeasible))
        if n_bad == 0:
            break
        if n_bad < best:
            best, tries = n_bad, BPP_TRIES
        else:
            tries -= 1
        if tries <= 0:  # Murty's rule: only the last infeasible variable moves
            only = np.zeros(k, bool)
            only[np.flatnonzero(infeasible)[-1]] = True
            infeasible = only
        moved_free = infeasible & free
        state[moved_free & (x < lo)] = -1
        state[moved_free & (x > hi)] = 1
        state[infeasible & ~free] = 0
    return np.minimum(np.maximum(x, lo), hi)


def _shape_bounds(name: str, value: ArrayLike | float, k: int, limit: float, side: str) -> NDArray[np.float64]:
    """(k,) per-shape bounds from a number or (k,) values, each finite and ``side`` ``limit``."""
    v = as_array(name, value, np.float64)
    v = np.full(k, v.item()) if np.ndim(value) == 0 else v.copy()
    ok = (v >= limit) if side == ">=" else (v <= limit)
    if v.shape != (k,) or not np.all(np.isfinite(v) & ok):
        raise ValueError(f"{name}: expected a number or ({k},) values, finite and {side} {limit:g}, got "
                         f"shape {v.shape}, values {np.unique(v)[:4].tolist()}")
    return v


class BoundedSolver:
    """A factorised fitting problem for one model; fits frames fast and grows with the model.

    Parameters
    ----------
    model
        The blendshape model.
    vertex_weights
        (n,) per-vertex weighting M (mass or confidence); default uniform.
    l2
        Ridge weight on ``||a||^2`` (units of cm^2 per unit weight^2).
    lt
        Temporal weight on ``||a - a_prev||^2``.
    shape_ridge
        (k,) per-shape weight ``r`` of the pull toward a target (:meth:`solve`'s ``target``; 0 when
        none is given): cm^2 per unit weight^2, like ``l2``. Default none.
    lip_weight
        ``lw``: weight of the closed-lip gap term, relative to one vertex's (0: off, the plain
        least-squares fit). Only the 468-vertex face has the lip pairs; other models ignore it.
    upper
        The weights' upper bounds: a scalar or (k,) per shape, each >= 1 (default 1: the box [0, 1]).
        Above 1 a shape may go past its extreme (a finished model's overdrive,
        :class:`facemorph.blendshapes.GenerationSettings`). Shapes added later get 1.
    lower
        The weights' lower bounds: a scalar or (k,) per shape, each <= 0 (default 0). Below 0 a shape
        runs its motion backwards (a signed fit, :func:`facemorph.blendshapes.fit_sequence`'s
        ``reverse``). Shapes added later get 0.
    """

    def __init__(self, model: BlendshapeModel, vertex_weights: ArrayLike | None = None,
                 l2: float = 0.0, lt: float = 0.0, shape_ridge: ArrayLike | None = None,
                 lip_weight: float = 0.0, upper: ArrayLike | float = 1.0, lower: ArrayLike | float = 0.0) -> None:
        n = model.n_vertices
        m = np.ones(n) if vertex_weights is None else as_array("vertex_weights", vertex_weights, np.float64)
        if m.shape != (n,) or np.any(m < 0) or not np.any(m > 0):
            raise ValueError(f"vertex_weights: expected ({n},) non-negative, not all zero, got {m.shape}")
        if l2 < 0 or lt < 0:
            raise ValueError(f"l2, lt: expected >= 0, got {l2}, {lt}")
        r = np.zeros(model.n_shapes) if shape_ridge is None else as_array("shape_ridge", shape_ridge, np.float64)
        if r.shape != (model.n_shapes,) or np.any(r < 0) or not np.isfinite(r).all():
            raise ValueError(f"shape_ridge: expected ({model.n_shapes},) finite >= 0, got shape {r.shape}")
        if not (np.isfinite(lip_weight) and lip_weight >= 0):
            raise ValueError(f"lip_weight: expected finite >= 0 (0: off), got {lip_weight}")
        self.upper = _shape_bounds("upper", upper, model.n_shapes, 1.0, ">=")
        self.lower = _shape_bounds("lower", lower, model.n_shapes, 0.0, "<=")
        self.shape_ridge = r
        self.lip_weight = float(lip_weight)
        # the facing inner-lip pairs (upper, lower) and the gap at which a pair counts as closed
        self._lips = inner_lip_pairs() if lip_weight > 0 and n == 468 else np.zeros((0, 2), np.int64)
        nv = model.neutral
        self._lip_limit = closed_gap_limit(nv, self._lips)
        self._lip_rest = nv[self._lips[:, 0]] - nv[self._lips[:, 1]]  # (p, 3) the neutral's gap vectors
        self.model = model
        self.l2, self.lt = float(l2), float(lt)
        self.mass = m
        self._m3 = np.repeat(m, 3)
        self._neutral = model.neutral.reshape(-1)
        self._gw = model.group_weights
        self._gw_sum = np.maximum(self._gw.sum(axis=1), 1e-300)
        eff = model.effective_deltas().reshape(model.n_shapes, 3 * n)
        self._a = eff  # (k, 3n)
        self._am = eff * self._m3  # (k, 3n): rows of A^T M
        self._gram = self._am @ eff.T
        self._d = self._lip_rows(eff)  # (k, 3p): each shape's change of the pairs' gap vectors
        self._h = self._make_hessian()
        self._qp = BoxQP(self._h, lo=self.lower, hi=self.upper)
        self._qp_lip = self._make_lip_qp()
        self._qp_geometric: dict[bool, BoxQP] = {}  # without the per-shape pulls (fit_geometric), by lip term
        self.prev = np.zeros(model.n_shapes)

    def _lip_rows(self, deltas: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k, 3p) the lip-gap rows of (k, 3n) deltas: upper minus lower vertex, per pair and axis."""
        d = deltas.reshape(len(deltas), self.model.n_vertices, 3)
        return (d[:, self._lips[:, 0]] - d[:, self._lips[:, 1]]).reshape(len(deltas), 3 * len(self._lips))

    def _make_lip_qp(self) -> BoxQP | None:
        if not len(self._lips):
            return None
        return BoxQP(self._h + self.lip_weight * (self._d @ self._d.T), lo=self.lower, hi=self.upper)

    def _lip_terms(self, frames: NDArray[np.float64]) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """For (T, 3n) frames: which have closed lips (T,), and the lip term's part of c (T, k)
        (zero rows for the open ones). A frame with NaN is not closed."""
        f = frames.reshape(len(frames), -1, 3)
        up, lo = self._lips[:, 0], self._lips[:, 1]
        gap = f[:, up] - f[:, lo]
        with np.errstate(invalid="ignore"):
            closed = (np.linalg.norm(gap, axis=2) <= self._lip_limit).all(axis=1)
        extra = np.zeros((len(f), self.k))
        if closed.any():
            g = (gap[closed] - self._lip_rest).reshape(int(closed.sum()), -1)
            extra[closed] = self.lip_weight * (g @ self._d.T)
        return closed, extra

    @property
    def k(self) -> int:
        return len(self._a)

    @property
    def prev(self) -> NDArray[np.float64]:
        """The last frame's weights (k,): the temporal term's anchor and the warm start's pattern."""
        return self._prev

    @prev.setter
    def prev(self, value: ArrayLike) -> None:
        self._prev = np.array(value, np.float64).reshape(self.k)
        self._qp.state[:] = self._qp.pattern(self._prev)
        if self._qp_lip is not None:
            self._qp_lip.state[:] = self._qp.state

    def add_shape(self, model: BlendshapeModel) -> None:
        """Adopt ``model``, which is this solver's model plus new shapes at the end (incremental Gram)."""
        new = model.effective_deltas().reshape(model.n_shapes, 3 * model.n_vertices)[self.k :]
        if model.n_vertices != self.model.n_vertices or len(new) == 0:
            raise ValueError("model: expected the solver's model with shapes appended")
        new_m = new * self._m3
        cross = self._am @ new.T
        gram = np.block([[self._gram, cross], [cross.T, new_m @ new.T]])
        self._a = np.concatenate([self._a, new])
        self._am = np.concatenate([self._am, new_m])
        self._gram = gram
        self.shape_ridge = np.concatenate([self.shape_ridge, np.zeros(len(new))])
        self.upper = np.concatenate([self.upper, np.ones(len(new))])
        self.lower = np.concatenate([self.lower, np.zeros(len(new))])
        self._d = np.concatenate([self._d, self._lip_rows(new)])
        self._h = self._make_hessian()
        prev = self._prev
        self._qp = BoxQP(self._h, lo=self.lower, hi=self.upper)
        self._qp_lip = self._make_lip_qp()
        self._qp_geometric = {}
        self.prev = np.concatenate([prev, np.zeros(len(new))])
        self.model = model

    def hessian(self) -> NDArray[np.float64]:
        """The QP's (k, k) normal matrix, precomputed."""
        return self._h

    def _make_hessian(self) -> NDArray[np.float64]:
        k = len(self._gram)
        ridge = GRAM_RIDGE_REL * (np.trace(self._gram) / max(k, 1) + 1e-300)
        return self._gram + (self.l2 + self.lt + ridge) * np.eye(k) + np.diag(self.shape_ridge)

    def solve(self, frame: NDArray[np.float64], prev: NDArray[np.float64] | None = None,
              target: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Weights (k,) for one frame (n, 3) cm; ``prev`` defaults to the last frame's weights;
        ``target`` (k,) is what ``shape_ridge`` pulls toward (NaN entries: no pull this frame)."""
        c = self._am @ (frame.reshape(-1) - self._neutral)
        if self.lt:
            c += self.lt * (self.prev if prev is None else prev)
        if target is not None:
            c += self.shape_ridge * np.nan_to_num(np.asarray(target, np.float64))
        qp = self._qp
        if self._qp_lip is not None:
            closed, extra = self._lip_terms(frame.reshape(1, -1))
            if closed[0]:
                c += extra[0]
                qp = self._qp_lip
        # the previous frame's own final pattern is the warm start, unless a ``prev`` is given
        a = qp.solve(c, prev)
        self._share_pattern(qp)
        self._prev = a
        return a

    def _share_pattern(self, qp: BoxQP) -> None:
        """The warm start follows the last frame, whichever of the two problems it was."""
        for other in (self._qp, self._qp_lip):
            if other is not None and other is not qp:
                other.state[:] = qp.state

    def solve_many(self, frames: NDArray[np.float64], chain: bool = True,
                   targets: NDArray[np.float64] | None = None,
                   start: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Weights (T, k) for (T, n, 3) frames in one matrix product: ``chain`` warm-starts each frame
        from the one before (a sequence; the temporal term ``lt`` then links them too), else every
        frame starts at zero on its own (a set of unrelated frames, as the refinement's reservoir), or
        from its row of ``start`` (T, k), earlier weights of the same frames (the same answers, in
        fewer solver rounds). ``targets`` (T, k): each frame's target for ``shape_ridge`` (NaN: none)."""
        f = np.asarray(frames, np.float64).reshape(len(frames), -1)
        c = (f - self._neutral) @ self._am.T
        if targets is not None:
            c += self.shape_ridge * np.nan_to_num(np.asarray(targets, np.float64))
        if self.k == 0:
            return np.zeros((len(f), 0))
        closed = np.zeros(len(f), bool)
        if self._qp_lip is not None:
            closed, extra = self._lip_terms(f)
            c += extra
        if self.lt and chain:  # the temporal term needs the previous frame's answer: one at a time
            out = np.empty_like(c)
            prev = self.prev
            for i in range(len(c)):
                qp = self._qp_lip if closed[i] else self._qp
                prev = out[i] = qp.solve(c[i] + self.lt * prev)
                self._share_pattern(qp)
            self._prev = prev
            return out
        if start is not None and (chain or np.shape(start) != c.shape):
            raise ValueError(f"start: expected {c.shape} weights with chain=False, got {np.shape(start)}")
        x0 = None if chain else (np.zeros(self.k) if start is None else np.asarray(start, np.float64))
        if not closed.any():
            out = self._qp.solve_many(c, x0, chain=chain)
        else:  # the open and the closed frames, each set chained through itself (the answers are exact)
            out = np.empty_like(c)
            per_frame = x0 is not None and np.ndim(x0) == 2
            out[~closed] = self._qp.solve_many(c[~closed], x0[~closed] if per_frame else x0, chain=chain)
            out[closed] = self._qp_lip.solve_many(c[closed], x0[closed] if per_frame else x0, chain=chain)
        if chain and len(out):
            self.prev = out[-1]
        return out

    def fit_many(self, frames: ArrayLike, targets: NDArray[np.float64] | None = None) -> SequenceErrors:
        """Fit (T, n, 3) frames as a sequence (warm-started frame to frame) and report their errors,
        vectorised: the offline path (refits, held-out fits)."""
        f = np.asarray(frames, np.float64)
        if f.ndim != 3 or f.shape[1:] != (self.model.n_vertices, 3):
            raise ValueError(f"frames: expected (T, {self.model.n_vertices}, 3) cm, got {f.shape}")
        a = self.solve_many(f, targets=targets)
        r = f - (self._neutral + a @ self._a).reshape(f.shape)
        e2 = (r**2).sum(axis=2)
        group = np.sqrt((e2 @ self._gw.T) / self._gw_sum) * 10.0
        return SequenceErrors(a, np.sqrt(e2.mean(axis=1)) * 10.0, np.sqrt(e2.max(axis=1)) * 10.0, e2.sum(axis=1),
                              group)

    def fit(self, frame: ArrayLike, prev: NDArray[np.float64] | None = None,
            target: NDArray[np.float64] | None = None) -> FitResult:
        """Fit one frame (n, 3) cm and report its errors."""
        f = check_vertices("frame", frame, self.model.n_vertices)
        a = self.solve(f, prev, target)
        recon = self._neutral + a @ self._a
        return self.report(f, a, recon.reshape(-1, 3))

    def fit_geometric(self, frame: ArrayLike) -> FitResult:
        """The fit without the per-shape pulls (``shape_ridge``): what the shapes alone explain of
        the frame. It keeps its own warm start and leaves :attr:`prev` alone."""
        f = check_vertices("frame", frame, self.model.n_vertices)
        if not self.shape_ridge.any():
            return self.fit(f, prev=self.prev)
        c = self._am @ (f.reshape(-1) - self._neutral)
        if self.lt:
            c += self.lt * self.prev
        closed = False
        if self._qp_lip is not None:
            is_closed, extra = self._lip_terms(f.reshape(1, -1))
            closed = bool(is_closed[0])
            c += extra[0]
        qp = self._qp_geometric.get(closed)
        if qp is None:
            base = self._qp_lip if closed else self._qp
            qp = self._qp_geometric[closed] = BoxQP(base.h - np.diag(self.shape_ridge), lo=self.lower, hi=self.upper)
        a = qp.solve(c)
        return self.report(f, a, (self._neutral + a @ self._a).reshape(-1, 3))

    def report(self, frame: NDArray[np.float64], a: NDArray[np.float64], recon: NDArray[np.float64]) -> FitResult:
        r = frame - recon
        e2 = np.einsum("ij,ij->i", r, r)
        group = np.sqrt((self._gw @ e2) / self._gw_sum) * 10.0
        return FitResult(a, float(np.sqrt(e2.mean()) * 10.0), float(np.sqrt(e2.max()) * 10.0),
                         float(e2.sum()), group, r)

    def reset(self) -> None:
        """Forget the previous frame (its weights and its warm-start pattern)."""
        self.prev = np.zeros(self.k)
