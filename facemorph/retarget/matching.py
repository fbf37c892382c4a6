"""Least-squares matching of whole expressions: solve the conversion matrix instead of asking for it.

Two ways, both bounded and regularised:

- :func:`match_by_geometry`: for each source shape ``j``, the target weights ``b_j`` in [0, 1] whose
  target expression best matches source shape ``j``'s displacement at the correspondences::

      min_b  |T b - d_j|^2 + ridge * sum_i tau_i b_i^2 + sparsity * sum_i tau_i b_i     0 <= b <= 1

  ``T`` (3c, t) stacks the target shapes at the corresponding vertices and ``d_j`` is the source shape
  brought into the target frame by the similarity source -> target. Both penalties are scaled per
  target shape by its own squared size ``tau_i = |T_i|^2``, so ``ridge`` and ``sparsity`` are unitless
  and fair to small shapes: a perfect single-shape match is shrunk by about ``ridge + sparsity``.
  The L1 term (on b >= 0 it is linear) makes the answer sparse; the ridge term
  splits the weight between near-duplicate target shapes instead of picking one at random
  (cross-talk between, say, ``jawOpen`` and ``mouthClose``, stays small). Column j of A is ``b_j``.
- :func:`match_by_examples`: paired poses where both the source and the wanted target weights are
  known (a few keyed by the user, see :func:`load_examples`). Each row of A solves a non-negative
  ridge regression over the examples.

Both return a :class:`~facemorph.retarget.mapping.ConversionMap` with each source shape's relative fit
error, so a user can see which shapes the target cannot express.

Between two rigs that name their shapes alike (the ARKit rig of a capture and ICT-FaceKit, or any
ARKit-named avatar) nothing needs solving: :func:`match_by_names` is the identity by name
(:mod:`facemorph.names`), and the correctives, which no other rig has, drive nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..blendshapes.solver import solve_box_qp
from ..names import name_matrix
from ..procrustes import weighted_similarity
from ..tomlfile import read_toml
from ..validation import as_array, check_vertices
from .mapping import ConversionMap

log = logging.getLogger(__name__)

DEFAULT_RIDGE = 0.01
DEFAULT_SPARSITY = 0.02
#: Upper bound on one entry of A learned from examples: a source shape may drive a target shape at
#: most this many times its own weight (A's rows are otherwise unbounded above).
MAX_EXAMPLE_GAIN = 4.0


def _check_names(name: str, names: list[str], k: int) -> list[str]:
    names = [str(n) for n in names]
    if len(names) != k:
        raise ValueError(f"{name}: expected {k} names, got {len(names)}")
    return names


def match_by_geometry(source_points: ArrayLike, source_deltas: ArrayLike, source_names: list[str],
                      target_neutral: ArrayLike, target_deltas: ArrayLike, target_names: list[str],
                      target_index: ArrayLike, ridge: float = DEFAULT_RIDGE,
                      sparsity: float = DEFAULT_SPARSITY) -> ConversionMap:
    """Conversion matrix from geometry (see the module doc).

    Parameters
    ----------
    source_points : (c, 3) float64, source neutral at the correspondences (source units).
    source_deltas : (s, c, 3) float64, source shapes at the correspondences (effective deltas, i.e.
        with their vertex-group weights applied).
    target_neutral : (n, 3) float64, target units.
    target_deltas : (t, n, 3) float64, effective target shapes.
    target_index : (c,) int64, the target vertex of each correspondence.
    ridge, sparsity : unitless regularisation (>= 0).
    """
    idx = as_array("target_index", target_index, np.int64).reshape(-1)
    src = check_vertices("source_points", source_points, len(idx))
    d = as_array("source_deltas", source_deltas, np.float64)
    if d.ndim != 3 or d.shape[1:] != (len(idx), 3):
        raise ValueError(f"source_deltas: expected shape (s, {len(idx)}, 3), got {d.shape}")
    tv = check_vertices("target_neutral", target_neutral)
    td = as_array("target_deltas", target_deltas, np.float64)
    if td.ndim != 3 or td.shape[1:] != tv.shape:
        raise ValueError(f"target_deltas: expected shape (t, {len(tv)}, 3), got {td.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(tv)):
        raise ValueError(f"target_index: expected indices in [0, {len(tv)}), got {idx.min()}..{idx.max()}")
    if ridge < 0 or sparsity < 0:
        raise ValueError(f"ridge, sparsity: expected >= 0, got {ridge}, {sparsity}")
    source_names = _check_names("source_names", source_names, len(d))
    target_names = _check_names("target_names", target_names, len(td))
    s, r, _ = weighted_similarity(src, tv[idx], np.ones(len(idx)))
    moved = (s * d @ r.T).reshape(len(d), -1)  # (s, 3c) in the target frame
    t_mat = td[:, idx].reshape(len(td), -1).T  # (3c, t)
    h = t_mat.T @ t_mat
    # per-shape scale: each target shape's own squared size, floored so a shape that does not move
    # at the correspondences (an eyeball look) stays bounded instead of free
    tau = np.maximum(np.diag(h), 1e-6 * (float(np.mean(np.diag(h))) if len(h) else 1.0))
    h = h + ridge * np.diag(tau)
    rhs = moved @ t_mat - sparsity * tau  # (s, t); L1 on b >= 0 is a constant pull toward 0
    a = np.zeros((len(td), len(d)))
    err = np.zeros(len(d))
    for j in range(len(d)):
        a[:, j] = solve_box_qp(h, rhs[j], 0.0, 1.0)
        norm = np.linalg.norm(moved[j])
        err[j] = np.linalg.norm(t_mat @ a[:, j] - moved[j]) / norm if norm > 0 else 0.0
    log.info("match: %d source shapes onto %d target shapes; fit error median %.1f%%, worst %.1f%%",
             len(d), len(td), 100 * np.median(err) if len(err) else 0.0, 100 * err.max() if len(err) else 0.0)
    if len(err) and np.median(err) > POOR_FIT:
        log.warning("match: the target's shapes express the source's poorly (fit error median %.0f%% > %.0f%%): the "
                    "retargeted motion will be weak or mixed; check the correspondences (--landmarks68, "
                    "--correspondences), give paired examples (--examples), or match by name when both rigs are "
                    "ARKit-named", 100 * np.median(err), 100 * POOR_FIT)
    return ConversionMap(source_names, target_names, a, err,
                         comment=f"solved from geometry at {len(idx)} correspondences "
                                 f"(ridge {ridge}, sparsity {sparsity})")


#: A geometric match whose median relative fit error passes this is reported as poor (a warning).
POOR_FIT = 0.5
#: Fewer shared names than this and two rigs are not taken to share a naming (ARKit has 52).
MIN_SHARED_NAMES = 10


def shared_names(source_names: list[str], target_names: list[str]) -> int:
    """How many target shapes a source shape reaches by name (facemorph.names.name_matrix)."""
    return int(name_matrix(list(source_names), list(target_names)).any(axis=1).sum())


def match_by_names(source_names: list[str], target_names: list[str]) -> ConversionMap:
    """The conversion matrix by name alone: ``jawOpen`` drives ``jawOpen`` (or ``JawOpen``), a whole
    shape both halves of a target that splits it (``browInnerUp`` -> ``browInnerUp_L``, ``_R``).
    ``ValueError`` when fewer than :data:`MIN_SHARED_NAMES` target shapes are reached."""
    a = name_matrix(list(source_names), list(target_names))
    reached = int(a.any(axis=1).sum())
    if reached < MIN_SHARED_NAMES:
        raise ValueError(f"names: only {reached} target shapes share a name with the source's (expected at least "
                         f"{MIN_SHARED_NAMES}); solve the map from geometry (--auto) or examples instead")
    unused = [n for n, used in zip(source_names, a.any(axis=0), strict=True) if not used]
    log.info("match by name: %d target shapes reached; %d source shapes without a counterpart (%s)",
             reached, len(unused), ", ".join(unused[:4]) + (" ..." if len(unused) > 4 else ""))
    return ConversionMap(list(source_names), list(target_names), a, None,
                         comment=f"by name: {reached} target shapes share a name with the source's")


def match_by_examples(source_weights: ArrayLike, target_weights: ArrayLike, source_names: list[str],
                      target_names: list[str], ridge: float = DEFAULT_RIDGE,
                      sparsity: float = DEFAULT_SPARSITY) -> ConversionMap:
    """Conversion matrix from paired examples.

    Parameters
    ----------
    source_weights : (N, s) in [0, 1], the source weights of N example poses.
    target_weights : (N, t) in [0, 1], the wanted target weights of the same poses.

    Each row ``i`` of A minimises ``|X a - y_i|^2 + ridge tau |a|^2 + sparsity tau sum(a)`` with
    ``0 <= a <= MAX_EXAMPLE_GAIN`` (tau: mean diagonal of X^T X). With fewer examples than source
    shapes the ridge keeps it well posed. The fit error of source shape j is the RMS target-weight
    residual over the examples, weighted by shape j's weight in them.
    """
    x = as_array("source_weights", source_weights, np.float64)
    y = as_array("target_weights", target_weights, np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) == 0:
        raise ValueError(f"source_weights, target_weights: expected (N, s) and (N, t) with the same N >= 1, "
                         f"got {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("source_weights, target_weights: expected finite values")
    source_names = _check_names("source_names", source_names, x.shape[1])
    target_names = _check_names("target_names", target_names, y.shape[1])
    h = x.T @ x
    tau = float(np.mean(np.diag(h))) or 1.0
    h = h + max(ridge, 1e-6) * tau * np.eye(len(h))  # a floor keeps H definite for unused shapes
    a = np.zeros((y.shape[1], x.shape[1]))
    for i in range(y.shape[1]):
        a[i] = solve_box_qp(h, x.T @ y[:, i] - sparsity * tau, 0.0, MAX_EXAMPLE_GAIN)
    resid = np.clip(x @ a.T, 0, 1) - y  # (N, t)
    per_pose = np.sqrt(np.mean(resid**2, axis=1))
    wsum = x.sum(axis=0)
    err = np.where(wsum > 0, (x * per_pose[:, None] ** 2).sum(axis=0) / np.maximum(wsum, 1e-300), np.nan) ** 0.5
    return ConversionMap(source_names, target_names, a, err,
                         comment=f"solved from {len(x)} paired examples (ridge {ridge}, sparsity {sparsity}); "
                                 "fit error = RMS target-weight residual")


def load_examples(path: str | Path, source_names: list[str],
                  target_names: list[str]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Paired example poses from TOML: (source (N, s), target (N, t)) weights.

    ::

        # each pose: the source shapes' weights, and what the target should do
        [[pose]]
        source = { jaw_open = 1.0 }
        target = { jawOpen = 0.9, mouthFunnel = 0.1 }

    Shapes not named in a pose are 0. Errors name the line.
    """
    doc = read_toml(path)
    doc.check_keys(doc.data, {"pose"})
    poses = doc.data.get("pose")
    if not isinstance(poses, list) or not poses:
        raise doc.error("expected at least one [[pose]] table with 'source' and 'target'", "pose")
    x = np.zeros((len(poses), len(source_names)))
    y = np.zeros((len(poses), len(target_names)))
    for p, pose in enumerate(poses):
        if not isinstance(pose, dict):
            raise doc.error(f"pose {p + 1}: expected a table", "pose")
        doc.check_keys(pose, {"source", "target"}, "pose")
        for key, names, out in (("source", source_names, x), ("target", target_names, y)):
            table = pose.get(key)
            if not isinstance(table, dict):
                raise doc.error(f"pose {p + 1}: '{key}' must be a table of SHAPE = weight", "pose", key)
            for name, w in table.items():
                if name not in names:
                    raise doc.error(f"pose {p + 1}: unknown {key} shape {name!r}", "pose", key, name)
                if isinstance(w, bool) or not isinstance(w, int | float) or not 0 <= w <= 1:
                    raise doc.error(f"pose {p + 1}: weight of {name!r} must be a number in [0, 1], got {w!r}",
                                    "pose", key, name)
                out[p, names.index(name)] = float(w)
    return x, y
