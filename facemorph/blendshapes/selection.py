"""Which generated shapes a take keeps: the end-of-take moves that choose the model.

Growth adds each shape from one frame's residual, so at the end of a take the model holds shapes that
explain only noise, shapes that split one motion, and late shapes that mix motions the others half
cover. :meth:`.generation.AutoGenerator.finish` runs, on the generator's remembered frames:

1. :func:`prune`: remove the generated shapes that do not pay for themselves (minimum description
   length, :data:`MDL_KEEP`), merge near-parallel ones of a group (:data:`MERGE_COS`) and join those
   of different groups that move together (:data:`JOIN_COS`);
2. :func:`replace_weak`: replace weak shapes by what the shapes miss, where that lowers the
   remembered frames' error (:data:`REPLACE_ROUNDS`);
3. :func:`merge_pairs`: merge pairs that split one motion, where that costs less than the shape it
   saves (:data:`PAIR_MERGE_ROUNDS`).

Each move changes the generator's model in place (its solver follows), refines the shapes, and
restores the model exactly when the move is refused. Named (template) shapes are never touched.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from .generation import AutoGenerator, generation_groups

log = logging.getLogger(__name__)

#: A generated shape is kept only when it pays for itself (minimum description length). Removing shape
#: j raises the reservoir's sum of squared errors by about dSSE_j = sum_t a_tj^2 / (H^-1)_jj (the
#: least-squares increase, the other shapes compensating); describing it costs (p / 2) log T nats for
#: its p = 3n coordinates over T frames, which is p sigma^2 log T in squared error, sigma^2 the
#: residual's variance per coordinate (the noise). A shape is kept when dSSE_j >= MDL_KEEP * cost.
#: benchmarks/blendshapes.py, two draws of the synthetic sets (--seeds 0,1; shapes for the true 53 and
#: 35, x PCA bound): at 1.0 ict 58 / 58 (0.955 / 0.890x), ict-sparse 39 / 54 (0.990 / 0.955x: 1.54x the
#: true count on seed 1); at 1.5 ict 50 / 50 (0.974 / 0.906x), ict-sparse 30 / 45 (0.992 / 0.972x, at
#: most 1.29x the count); at 2.0 ict 39 (1.035x) and ict-sparse 28 (1.016x) on seed 0, over the bound.
#: A third draw (seed 2) meets neither bound at either value: at 1.0 ict 56 (1.022x), ict-sparse 54
#: (1.54x the count, 0.966x); at 1.5 ict 46 (1.03x), ict-sparse 48 (1.37x, 0.98x). The clips' counts
#: do not move (growth sets them there).
MDL_KEEP = 1.5
#: Pruning rounds at the end of a take: each removes the weaker half of the shapes under MDL_KEEP
#: (removing one changes what the others are worth) and refines the rest MDL_REFINE times.
MDL_ROUNDS = 8
MDL_REFINE = 2
#: Two shapes of one group whose effective deltas have at least this cosine are one motion: the one
#: the frames use less is removed, and the refinement lets the other absorb it.
MERGE_COS = 0.95
#: Generated shapes of different vertex groups whose weights move together on the remembered frames
#: (cosine of their weight columns at least this) are one motion that the groups split: at the end of
#: a take they are joined into one shape, the sum of their effective deltas, in the JOINED_GROUP
#: (weight 1 on every vertex), and refined. benchmarks/blendshapes.py (held-out RMS, shapes, x PCA):
#: d3 0.745 mm with 25 (1.19x) -> 0.753 with 18 (1.11x), d9 1.240 with 18 (1.59x) -> 1.239 with 16
#: (1.44x); the synthetic sets' shapes move independently and none is joined. At 0.9 d3's RMS rose
#: to 0.890 mm; at 0.97 d9 joined nothing.
JOIN_COS = 0.95
#: Replacement moves at the end of a take (:func:`replace_weak`), after the pruning: the
#: least-worth generated shape not yet tried is replaced by the strongest direction of what the shapes
#: leave on the remembered frames (its group's part), refined REPLACE_REFINE times, and kept only if
#: the remembered frames' error drops. Growth adds each shape from one frame's residual, so a late
#: shape is often a mix of motions the others half cover; the alternation alone does not leave that
#: local optimum. benchmarks/blendshapes.py (x PCA bound, 0 -> 12 moves; README "Replacement
#: moves"): ict seed 2 1.029 -> 0.986, ict-sparse 0.992 -> 0.972, ict-sparse seed 2 0.978 -> 0.952,
#: d9 1.389 -> 1.258 (held-out RMS 1.217 -> 1.108 mm), ict 0.974 -> 0.978, seed 1 0.906 / 0.972 ->
#: 0.917 / 0.976, d3 1.058 -> 1.077 at the same RMS (its re-based neutral moves the bound), W040
#: unchanged; the counts do not move. 1.1-1.5 s at the end of a 1000-frame take with 50 shapes.
REPLACE_ROUNDS = 12
REPLACE_REFINE = 2
#: Pair merges at the end of a take (:func:`merge_pairs`), after the replacement moves:
#: up to PAIR_MERGE_ROUNDS times the generated shape of least worth not tried yet and its closest
#: shape of the same vertex group (effective-delta cosine at least PAIR_MERGE_COS) become one shape,
#: the strongest direction of what the two move together on the remembered frames, refined
#: PAIR_MERGE_REFINE times; the merge is kept if the remembered frames' squared error rose by less
#: than PAIR_MERGE_KEEP of a shape's description cost (the MDL cost of :data:`MDL_KEEP`). At 0.5 that
#: is, at 1000 remembered frames, Mallows' Cp for one whole-face shape fewer (2 (T + p) sigma^2: its T
#: weights and p coordinates fitted to noise). Growth leaves pairs that split one motion between them,
#: which pruning (one shape at a time, by its Hessian worth) keeps. benchmarks/blendshapes.py over five
#: draws (README "Pair merges"): ict-sparse seed 2 48 -> 42 shapes (1.37 -> 1.20x the true count),
#: seed 3 47 -> 41 (1.34 -> 1.17x), every draw under the PCA bound, held-out RMS equal or lower on all
#: ten synthetic sets; the clips merge nothing. At 1.5, or at 0.5 with 16 or 40 tries, ict and ict
#: seed 2 went over the bound (up to 1.03x); Cp with the group's own coordinates merged too little
#: (ict-sparse seed 2 47 shapes).
PAIR_MERGE_ROUNDS = 12
PAIR_MERGE_REFINE = 2
PAIR_MERGE_KEEP = 0.5
PAIR_MERGE_COS = 0.3
#: A vertex-group weight below this holds no delta (the merged delta is its effective shape divided
#: by the weight, which would blow up noise where the group fades out).
GROUP_WEIGHT_EPS = 1e-3
#: Relative tolerance of the residual's strongest direction (ARPACK's Lanczos; 30 power iterations
#: instead were up to 36 degrees off it where a group's two strongest directions are close).
DIRECTION_TOL = 1e-8


def shape_worth(gen: AutoGenerator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """What each shape is worth on the remembered frames, in units of its description cost
    (:data:`MDL_KEEP`), and the (k, k) cosines between the effective shapes (M-weighted)."""
    worth, cos, _ = shape_statistics(gen)
    return worth, cos


def shape_statistics(gen: AutoGenerator, fit: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """:func:`shape_worth`, and the (k, k) Gram matrix of the shapes' weights on the remembered
    frames (A^T A: how much each moves, and with which others); ``fit``: the current model's
    :meth:`~.generation.AutoGenerator.fit_remembered`, if already made."""
    k = gen.model.n_shapes
    if k == 0 or gen.n_remembered < 2:
        return np.full(k, np.inf), np.zeros((k, k)), np.zeros((k, k))
    sv = gen.solver
    a, r = gen.fit_remembered() if fit is None else fit
    h_inv = np.linalg.inv(sv.hessian())
    gain = (a**2).sum(axis=0) / np.maximum(np.diag(h_inv), 1e-300)
    cost = description_cost(r)
    norms = np.sqrt(np.maximum(np.diag(sv._gram), 1e-300))
    return gain / cost, sv._gram / np.outer(norms, norms), a.T @ a


def replace_weak(gen: AutoGenerator, rounds: int = REPLACE_ROUNDS) -> int:
    """Try replacing weak generated shapes by what the shapes miss (:data:`REPLACE_ROUNDS`).

    Each move takes the generated shape of least worth (:func:`shape_worth`) not tried yet, puts
    in its place the strongest direction of the remembered frames' residual within its vertex
    group (weight 1 at the residual's 99th percentile along it), refines every shape
    :data:`REPLACE_REFINE` times and keeps the result only if the remembered frames' squared error
    went down; otherwise the model is restored and the next-weakest is tried (a shape whose move was
    refused is not tried again; the new shape of a kept move may be). Named shapes are never
    replaced. Returns the moves kept."""
    if gen.prior or gen.model.n_shapes == 0 or gen.n_remembered < 2 * gen.model.n_shapes:
        return 0
    kept, tried = 0, set()
    a, r = gen.fit_remembered()  # the current model's: after a refused move it is again
    for _ in range(rounds):
        before = float(np.einsum("ij,ij->", r, r))
        worth, _, _ = shape_statistics(gen, (a, r))
        untried = [int(j) for j in np.argsort(worth) if gen.model.names[j] not in tried]
        if not untried:
            break
        j = untried[0]
        tried.add(gen.model.names[j])
        w = gen.model.group_weights[gen.model.shape_group[j]]
        rg = (r.reshape(len(r), -1, 3) * w[None, :, None]).reshape(len(r), -1)
        motion = frames_strongest_motion(rg)
        if motion is None:
            continue
        old, prev = gen.model, gen.solver.prev
        deltas = old.deltas.copy()
        deltas[j] = motion.reshape(-1, 3)
        gen.set_model(old.with_deltas(deltas))
        gen.refine(REPLACE_REFINE)
        a_new, r_new = gen.fit_remembered()
        if float(np.einsum("ij,ij->", r_new, r_new)) < before:
            kept += 1
            a, r = a_new, r_new
            tried.discard(gen.model.names[j])  # the new shape may be replaced in its turn
        else:
            gen.set_model(old, warm_start=prev)
    if kept:
        log.info("replaced %d weak shapes by what the shapes missed", kept)
    return kept


def merge_pairs(gen: AutoGenerator, rounds: int = PAIR_MERGE_ROUNDS) -> list[str]:
    """Merge pairs of generated shapes that split one motion (:data:`PAIR_MERGE_ROUNDS`).

    Each try takes the generated shape of least worth (:func:`shape_worth`) and the generated shape
    of its vertex group closest to it (effective-delta cosine at least :data:`PAIR_MERGE_COS`), a
    pair not tried yet; the closer shape becomes the strongest direction of what the two move on
    the remembered frames (weight 1 at its 99th percentile), the weaker is removed, every shape is
    refined :data:`PAIR_MERGE_REFINE` times, and the merge is kept if the remembered frames'
    squared error rose by less than :data:`PAIR_MERGE_KEEP` of a shape's description cost;
    otherwise the model is restored. Named shapes are never merged. Returns the names removed."""
    if gen.prior or gen.model.n_shapes < 2 or gen.n_remembered < 2 * gen.model.n_shapes:
        return []
    removed: list[str] = []
    tried: set[frozenset[str]] = set()
    a, r = gen.fit_remembered()
    for _ in range(rounds):
        pair = _merge_candidate(gen, a, r, tried)
        if pair is None:
            break
        i, j = pair
        names = gen.model.names
        tried.add(frozenset((names[i], names[j])))
        eff = gen.model.effective_deltas().reshape(gen.model.n_shapes, -1)
        motion = frames_strongest_motion(a[:, [i, j]] @ eff[[i, j]])  # of the pair's motion on every frame
        if motion is None:
            continue
        old, prev, usage = gen.model, gen.solver.prev, gen.usage.copy()
        w = old.group_weights[old.shape_group[i]][:, None]
        # the delta whose effective shape (group weight times delta) is that motion
        delta = np.where(w > GROUP_WEIGHT_EPS, motion.reshape(-1, 3) / np.maximum(w, GROUP_WEIGHT_EPS), 0.0)
        deltas = old.deltas.copy()
        deltas[i] = delta
        gen.set_model(old.with_deltas(deltas))
        gen.usage[i] = max(usage[i], usage[j])
        gen.remove_shapes([j])
        gen.refine(PAIR_MERGE_REFINE)
        a_new, r_new = gen.fit_remembered()
        rise = float(np.einsum("ij,ij->", r_new, r_new)) - float(np.einsum("ij,ij->", r, r))
        if rise < PAIR_MERGE_KEEP * description_cost(r):
            removed.append(names[j])
            a, r = a_new, r_new
        else:
            gen.set_model(old, warm_start=prev)
            gen.usage = usage
    if removed:
        log.info("merged %d pairs of shapes that split one motion: %s", len(removed), ", ".join(removed))
    return removed


def _merge_candidate(gen: AutoGenerator, a: NDArray[np.float64], r: NDArray[np.float64], tried: set[frozenset[str]]
                     ) -> tuple[int, int] | None:
    """The next pair for :func:`merge_pairs`: (kept, removed) shape indices, or None."""
    worth, cos, _ = shape_statistics(gen, (a, r))
    generated = ~gen.named()
    groups, names = gen.model.shape_group, gen.model.names
    for j in np.argsort(worth):
        if not generated[j]:
            continue
        mates = np.flatnonzero(generated & (groups == groups[j]))
        mates = mates[mates != j]
        if not len(mates):
            continue
        i = int(mates[np.argmax(np.abs(cos[j, mates]))])
        if abs(cos[j, i]) >= PAIR_MERGE_COS and frozenset((names[i], names[j])) not in tried:
            return i, int(j)
    return None


def prune(gen: AutoGenerator, rounds: int = MDL_ROUNDS) -> list[str]:
    """Remove the generated shapes that do not pay for themselves (:data:`MDL_KEEP`), merge
    near-parallel ones of one group (:data:`MERGE_COS`) and join those of different groups that
    move together (:data:`JOIN_COS`), refining the rest after each round; named shapes stay.
    Returns the names removed (a joined set keeps its first shape's name)."""
    removed: list[str] = []
    for _ in range(rounds):
        worth, cos, weight_gram = shape_statistics(gen)
        generated = ~gen.named()
        weak = np.flatnonzero(generated & (worth < MDL_KEEP))
        drop = set(weak[np.argsort(worth[weak])][: max(1, len(weak) // 2)].tolist()) if len(weak) else set()
        same = gen.model.shape_group[:, None] == gen.model.shape_group[None, :]
        for i, j in zip(*np.nonzero(np.triu(np.abs(cos) >= MERGE_COS, 1) & same), strict=True):
            if generated[i] and generated[j] and not drop & {int(i), int(j)}:
                drop.add(int(i) if worth[i] < worth[j] else int(j))
        joins = _joins(gen, weight_gram, generated, drop)
        if not drop and not joins:
            break
        removed += [gen.model.names[j] for j in sorted(drop)]
        removed += [gen.model.names[j] for c in joins for j in c[1:]]
        _join_and_remove(gen, joins, drop)
        gen.refine(MDL_REFINE)
    if removed:
        log.info("removed %d shapes (unpaid for, merged or joined): %s", len(removed), ", ".join(removed))
    return removed


def _joins(gen: AutoGenerator, weight_gram: NDArray[np.float64], generated: NDArray[np.bool_], drop: set[int]
           ) -> list[list[int]]:
    """Sets of generated shapes, each from a different generation group, whose weights pairwise move
    together (:data:`JOIN_COS`); each set starts with its most-used shape, whose name it keeps."""
    groups = gen.model.shape_group
    moved = np.sqrt(np.maximum(np.diag(weight_gram), 1e-300))
    together = weight_gram / np.outer(moved, moved)
    allowed = set(generation_groups(gen.model))
    free = [int(j) for j in np.argsort(-moved) if generated[j] and j not in drop and groups[j] in allowed]
    taken: set[int] = set()
    out = []
    for i in free:
        if i in taken:
            continue
        members = [i]
        for j in free:
            if j not in taken and groups[j] not in {groups[m] for m in members} \
                    and all(together[j, m] >= JOIN_COS for m in members):
                members.append(j)
        if len(members) > 1:
            taken.update(members)
            out.append(members)
    return out


def _join_and_remove(gen: AutoGenerator, joins: list[list[int]], drop: set[int]) -> None:
    """Replace each set in ``joins`` by one shape in the joined group (the sum of their effective
    deltas, so the model's motion is unchanged), and delete the shapes in ``drop``."""
    if joins:
        g = gen.joined_group_index()
        model = gen.model
        eff = model.effective_deltas()
        deltas, groups = model.deltas.copy(), model.shape_group.copy()
        for members in joins:
            deltas[members[0]] = eff[members].sum(axis=0)
            groups[members[0]] = g
            gen.usage[members[0]] = gen.usage[members].max()
        log.info("joined shapes that move together across vertex groups: %s",
                 "; ".join(" + ".join(model.names[j] for j in c) for c in joins))
        gen.set_model(replace(model, deltas=deltas, shape_group=groups))
    gen.remove_shapes(sorted(drop | {j for c in joins for j in c[1:]}))


def description_cost(residual: NDArray[np.float64]) -> float:
    """A shape's description cost on the remembered frames' (b, p) residuals, in squared error (cm^2):
    (p / 2) log b nats, which is p sigma^2 log b, sigma^2 the residual's variance per coordinate."""
    b, p = residual.shape
    sigma2 = float(np.einsum("ij,ij->", residual, residual)) / (b * p)
    return max(p * sigma2 * np.log(b), 1e-300)


def frames_strongest_motion(rows: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The (p,) strongest direction of (b, p) per-frame ``rows``, on the side the frames go further
    along, scaled to their 99th percentile along it (weight 1 there); None if they do not move."""
    v = strongest_direction(rows)
    coef = rows @ v
    if -coef.min() > coef.max():
        v, coef = -v, -coef
    extent = float(np.quantile(coef, 0.99))
    return extent * v if extent > 0 else None


def strongest_direction(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """The unit (p,) right singular vector of (b, p) ``rows`` with the largest singular value (its
    sign arbitrary): Lanczos (ARPACK, from a fixed start: deterministic) rather than a full SVD."""
    from scipy.sparse.linalg import svds

    if min(rows.shape) < 3:  # ARPACK needs k < min(shape); tiny cases take the dense SVD
        return np.linalg.svd(rows, full_matrices=False)[2][0]
    start = rows[int(np.argmax(np.einsum("ij,ij->i", rows, rows)))]  # the largest row
    if rows.shape[0] <= rows.shape[1]:  # ARPACK iterates on the smaller side, and starts there
        start = rows @ start
    _, _, vt = svds(rows, k=1, v0=start, tol=DIRECTION_TOL, solver="arpack")
    return vt[0]
