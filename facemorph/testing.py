"""Assertions for test suites about faces, in the manner of ``numpy.testing``.

:func:`assert_meshes_close` compares meshes by the measures of :mod:`facemorph.metrics` (mm) and, on
failure, says which bound failed, by how much, in which region, and where: the worst vertices with
their errors and region names. :func:`assert_weights_valid` checks blendshape weights against the
library's rules: in [0, 1], NaN only as whole rows (a frame without a face).

Every measured number is also handed to :func:`record` (used by the pytest plugin's
``--facemorph-report``), so the numbers behind a pass are on record, not just the pass.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import metrics
from .tolerances import WEIGHT_BOX_TOL
from .validation import as_array

#: Worst vertices named in a failure message.
WORST_SHOWN = 5

_recorder: Callable[[str, Any], None] | None = None


def set_recorder(recorder: Callable[[str, Any], None] | None) -> None:
    """Where :func:`record` sends measurements (the pytest plugin sets one per test; None: nowhere)."""
    global _recorder
    _recorder = recorder


def record(name: str, value: Any) -> None:
    """Record a measured value under ``name`` for the current test's report (no-op without one)."""
    if _recorder is not None:
        _recorder(name, value)


def _region_of(vertex: int) -> str:
    """The canonical face's own regions a vertex belongs to, for messages (468-vertex face): the
    smallest first (``lower_lip`` before ``face_oval``)."""
    from .canonical import load_canonical_face

    face = load_canonical_face()
    names = sorted((len(idx), n) for n, idx in face.regions.items() if vertex in idx)
    return "/".join(n for _, n in names[:2]) if names else "-"


def assert_meshes_close(actual: NDArray[np.floating], expected: NDArray[np.floating], *,
                        rms_mm: float | None = None, max_mm: float | None = None,
                        region: str | NDArray[np.integer] | None = None, name: str = "meshes") -> dict[str, float]:
    """Assert that ``actual`` is close to ``expected`` (cm; (n, 3) or (T, n, 3), the same vertex
    order): the RMS vertex distance at most ``rms_mm`` (every frame's, for sequences) and the largest
    vertex distance at most ``max_mm``, over ``region`` (facemorph.metrics.region_vertices) or every
    vertex. Returns the measured ``{"rms_mm", "max_mm"}`` (the worst frame's) and records them.

    Raises ``AssertionError`` with the numbers, the region, the worst frame and its worst vertices."""
    if rms_mm is None and max_mm is None:
        raise ValueError("rms_mm, max_mm: expected at least one bound (mm), got neither")
    for label, bound in (("rms_mm", rms_mm), ("max_mm", max_mm)):
        if bound is not None and not (np.isfinite(bound) and bound >= 0):
            raise ValueError(f"{label}: expected a bound >= 0 mm, got {bound}")
    a = as_array("actual", actual, np.float64)
    b = as_array("expected", expected, np.float64)
    err = metrics.per_vertex_error_mm(a, b)  # validates the shapes
    err = err[None] if err.ndim == 1 else err
    idx = np.arange(err.shape[1]) if region is None else metrics.region_vertices(region)
    sub = err[:, idx]
    rms = np.sqrt((sub**2).mean(axis=1))
    worst = sub.max(axis=1)
    frame = int(np.nanargmax(rms if rms_mm is not None else worst))
    measured = {"rms_mm": float(np.nanmax(rms)), "max_mm": float(np.nanmax(worst))}
    where = "all vertices" if region is None else f"region {region!r}" if isinstance(region, str) else \
        f"{len(idx)} given vertices"
    for key, value in measured.items():
        record(f"{name}.{key}" + ("" if region is None or not isinstance(region, str) else f".{region}"), value)
    failed = []
    if rms_mm is not None and not measured["rms_mm"] <= rms_mm:
        failed.append(f"RMS {measured['rms_mm']:.4g} mm > {rms_mm:g} mm")
    if max_mm is not None and not measured["max_mm"] <= max_mm:
        failed.append(f"max {measured['max_mm']:.4g} mm > {max_mm:g} mm")
    if failed:
        order = idx[np.argsort(-sub[frame])][:WORST_SHOWN]
        per = ", ".join(f"{v} ({_region_of(int(v)) if err.shape[1] == 468 else '-'}) {err[frame, v]:.3g} mm"
                        for v in order)
        frames = f" in frame {frame} of {len(err)}" if len(err) > 1 else ""
        raise AssertionError(f"{name} not close over {where}: {'; '.join(failed)}{frames}; worst vertices: {per}")
    return measured


def assert_weights_valid(weights: NDArray[np.floating], n_shapes: int | None = None, name: str = "weights",
                         upper: float | NDArray[np.floating] = 1.0,
                         lower: float | NDArray[np.floating] = 0.0) -> None:
    """Assert the library's rules for (T, k) weights: every finite weight in [``lower``, ``upper``]
    (up to 1e-9; ``upper`` a number or (k,) per shape: a finished model's fit lets generated shapes go
    to its overdrive, ``GenerationSettings.overdrive``; ``lower`` 0 but in a signed fit,
    ``fit_sequence``'s ``reverse``), NaN only as whole rows (frames without a face), and
    ``n_shapes`` columns when given."""
    w = np.asarray(weights, np.float64)
    problems = []
    if w.ndim != 2:
        raise AssertionError(f"{name}: expected (T, k), got shape {w.shape}")
    if n_shapes is not None and w.shape[1] != n_shapes:
        problems.append(f"{w.shape[1]} columns, expected {n_shapes}")
    nan = np.isnan(w)
    partial = np.flatnonzero(nan.any(axis=1) & ~nan.all(axis=1))
    if len(partial):
        problems.append(f"rows {partial[:5].tolist()} are partly NaN (a gap is a whole NaN row)")
    if np.isinf(w).any():
        problems.append(f"{int(np.isinf(w).sum())} infinite values")
    tol = WEIGHT_BOX_TOL
    hi = np.broadcast_to(np.asarray(upper, np.float64), w.shape[1:])
    lo = np.broadcast_to(np.asarray(lower, np.float64), w.shape[1:])
    with np.errstate(invalid="ignore"):
        out = np.isfinite(w) & ((w < lo - tol) | (w > hi + tol))
    if out.any():
        box = ("[0, 1]" if np.all(hi == 1.0) else "[0, upper]") if not np.any(lo) else "[lower, upper]"
        bad = ", ".join(f"[{r}, {c}] = {w[r, c]:.4g}" for r, c in np.argwhere(out)[:5])
        problems.append(f"outside {box}: {bad}")
    record(f"{name}.frames", len(w))
    if problems:
        raise AssertionError(f"{name} invalid: " + "; ".join(problems))
