"""The blendshape engine: model, bounded solver, groups, regulariser and generation policies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from facemorph.blendshapes import AutoGenerator, BlendshapeModel, BoundedSolver, GenerationSettings, autogen
from facemorph.blendshapes.generation import fit_sequence, initial_model
from facemorph.blendshapes.groups import harmonic_groups, load_groups_toml, preset_groups
from facemorph.blendshapes.neutral import estimate_neutral
from facemorph.blendshapes.regularise import LIP_CONTACT_CM, LaplacianSmoother, apply_lip_contact, inner_lip_pairs
from facemorph.blendshapes.selection import merge_pairs, prune, replace_weak, shape_worth
from facemorph.blendshapes.solver import solve_box_qp
from facemorph.canonical import load_canonical_face
from facemorph.metrics import rms_mm
from facemorph.synthetic import expression_fields, synthetic_performance
from facemorph.testing import assert_weights_valid

#: Exact recovery of noise-free combinations: far below any mesh-metric tolerance (cm).
EXACT_CM = 1e-8


@pytest.fixture(scope="module")
def face():
    return load_canonical_face()


@pytest.fixture(scope="module")
def field_model(face):
    fields = expression_fields()
    names = list(fields)
    return BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                           group_names=["face"], deltas=np.stack([fields[n] for n in names]), names=names,
                           shape_group=np.zeros(len(names), np.int64))


def test_zero_weights_give_the_neutral(field_model):
    assert np.array_equal(field_model.evaluate(np.zeros(field_model.n_shapes)), field_model.neutral)
    many = field_model.evaluate(np.zeros((5, field_model.n_shapes)))
    assert many.shape == (5, 468, 3) and np.array_equal(many[3], field_model.neutral)


def test_evaluate_is_linear_in_weights(field_model):
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 0.5, (2, field_model.n_shapes))
    lhs = field_model.evaluate(a + b) - field_model.neutral
    rhs = (field_model.evaluate(a) - field_model.neutral) + (field_model.evaluate(b) - field_model.neutral)
    assert np.allclose(lhs, rhs)


def test_one_effective_delta_is_a_row_of_all_of_them(field_model):
    every = field_model.effective_deltas()
    buffer = np.empty((468, 3))
    for j in range(field_model.n_shapes):
        assert np.array_equal(field_model.effective_delta(j), every[j])
        assert field_model.effective_delta(j, out=buffer) is buffer and np.array_equal(buffer, every[j])
    for bad in (np.empty((467, 3)), np.empty((468, 3), np.float32)):
        with pytest.raises(ValueError, match=r"out: expected a \(468, 3\) float64 array"):
            field_model.effective_delta(0, out=bad)


def test_noise_free_combinations_recovered_exactly(field_model):
    rng = np.random.default_rng(1)
    solver = BoundedSolver(field_model)
    for _ in range(20):
        truth = np.clip(rng.uniform(-0.5, 1.2, field_model.n_shapes), 0, 1)
        res = solver.fit(field_model.evaluate(truth))
        assert np.allclose(res.weights, truth, atol=1e-7)
        assert res.rms_mm < EXACT_CM * 10 and res.sse_cm2 < EXACT_CM**2 * 468
        assert res.weights.min() >= 0 and res.weights.max() <= 1


def test_bounds_always_hold_and_match_lsq_linear():
    from facemorph.blendshapes.bpp import BoxQP

    rng = np.random.default_rng(2)
    for trial in range(100):
        k = int(rng.integers(1, 25))
        a = rng.normal(size=(int(rng.integers(k, 60)), k))
        b = rng.normal(size=len(a)) * 3
        ridge = float(rng.choice([0.0, 0.1]))
        # every third trial, per-shape upper bounds (a finished model's overdrive); every fourth,
        # per-shape lower bounds below 0 (a signed fit, fit_sequence's reverse)
        hi = np.where(rng.random(k) < 0.5, 1.0, rng.uniform(1.0, 3.0, k)) if trial % 3 == 0 else np.ones(k)
        lo = np.where(rng.random(k) < 0.5, 0.0, -rng.uniform(0.1, 2.0, k)) if trial % 4 == 0 else np.zeros(k)
        h, c = a.T @ a + ridge * np.eye(k), a.T @ b
        aug = np.vstack([a, np.sqrt(ridge) * np.eye(k)]) if ridge else a
        ref = lsq_linear(aug, np.concatenate([b, np.zeros(k)]) if ridge else b, bounds=(lo, hi),
                         method="bvls", tol=1e-12).x
        qp = BoxQP(h, lo=lo, hi=hi)  # the compiled kernel, one frame and a batch
        for x in (solve_box_qp(h, c, lo, hi, x0=rng.uniform(0, 1, k) if trial % 2 else None), qp.solve(c),
                  *qp.solve_many(np.stack([c, c]), chain=False)):
            assert np.all(x >= lo) and np.all(x <= hi)
            assert np.abs(x - ref).max() < 1e-9


def test_temporal_term_pulls_toward_previous(field_model):
    truth = np.zeros(field_model.n_shapes)
    truth[0] = 0.8
    frame = field_model.evaluate(truth)
    plain = BoundedSolver(field_model).fit(frame, prev=np.zeros(field_model.n_shapes)).weights[0]
    damped = BoundedSolver(field_model, lt=1e3).fit(frame, prev=np.zeros(field_model.n_shapes)).weights[0]
    assert plain == pytest.approx(0.8) and damped < plain


def test_incremental_gram_equals_fresh(field_model):
    first = field_model.without_shapes([5, 6])
    solver = BoundedSolver(first)
    solver.add_shape(field_model)
    fresh = BoundedSolver(field_model)
    assert np.allclose(solver.hessian(), fresh.hessian())
    frame = field_model.evaluate(np.linspace(0, 1, field_model.n_shapes))
    assert np.allclose(solver.fit(frame).weights, fresh.fit(frame).weights)


def _lips_closed(frame: np.ndarray, neutral: np.ndarray) -> bool:
    """Every facing inner-lip pair at most its neutral gap plus the contact distance (written out)."""
    p = inner_lip_pairs()
    gap = np.linalg.norm(frame[p[:, 0]] - frame[p[:, 1]], axis=1)
    return bool((gap <= np.linalg.norm(neutral[p[:, 0]] - neutral[p[:, 1]], axis=1) + LIP_CONTACT_CM).all())


@pytest.fixture(scope="module")
def lip_frames(field_model):
    """Noisy frames of the field model, half with the lips closed (no jaw), half open."""
    rng = np.random.default_rng(7)
    k = field_model.n_shapes
    jaw = field_model.names.index("jaw_open")
    frames = []
    for i in range(16):
        w = rng.uniform(0, 0.6, k)
        w[jaw] = 0.0 if i % 2 else 0.9
        frames.append(field_model.evaluate(w) + rng.normal(0, 0.02, (468, 3)))
    frames = np.stack(frames)
    closed = np.array([_lips_closed(f, field_model.neutral) for f in frames])
    assert closed.any() and not closed.all()
    return frames, closed


def _rig_and_corrective(face) -> BlendshapeModel:
    """Two shapes on disjoint vertices: a generated one (group "face", the brows) and an ARKit rig
    one (the jaw)."""
    from facemorph.blendshapes.template import RIG_GROUP

    fields = expression_fields()
    d = np.stack([fields["brow_raise"], fields["jaw_open"]])
    assert not (np.abs(d[0]).sum(axis=1) * np.abs(d[1]).sum(axis=1)).any()  # disjoint: the fits decouple
    return BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((2, 468)),
                           group_names=["face", RIG_GROUP], deltas=d, names=["shape001_face", "jawOpen"],
                           shape_group=np.array([0, 1]))


def test_overdrive_lets_generated_shapes_past_one_and_keeps_the_rig_in_the_box(face):
    model = _rig_and_corrective(face)
    frames = model.evaluate(np.array([[2.0, 1.6], [0.5, 0.4]]))
    over = fit_sequence(model, frames, l2=0.0, lip_fit=0.0, overdrive=3.0).weights.astype(np.float64)
    boxed = fit_sequence(model, frames, l2=0.0, lip_fit=0.0, overdrive=1.0).weights.astype(np.float64)
    # the generated shape reaches the frame's 2.0; the rig's jawOpen stays at 1 (its full extent)
    assert abs(over[0, 0] - 2.0) < 1e-4 and abs(over[0, 1] - 1.0) < 1e-6
    assert np.abs(boxed[0] - 1.0).max() < 1e-6
    # inside the box nothing changes
    assert np.abs(over[1] - [0.5, 0.4]).max() < 1e-4 and np.abs(boxed[1] - over[1]).max() < 1e-6
    a = model.effective_deltas().reshape(2, -1).T
    ref = lsq_linear(a, (frames[0] - model.neutral).reshape(-1), bounds=([0, 0], [3.0, 1.0]), method="bvls",
                     tol=1e-12).x
    assert np.abs(over[0] - ref).max() < 1e-6


def _one_shape_take(face, low: float):
    """A model with one generated shape (the brows) on the true rest, and a take whose brows move
    from ``low`` (below the rest, so the weight is negative there) to 1, evenly."""
    d = expression_fields()["brow_raise"]
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"], deltas=d[None], names=["shape001_face"],
                            shape_group=np.array([0]))
    weights = np.linspace(low, 1.0, 101)
    return model, face.vertices + weights[:, None, None] * d[None], weights


def test_rebased_neutral_takes_the_negative_range_into_one_shape(face):
    from facemorph.blendshapes.generation import REBASE_QUANTILE

    model, frames, weights = _one_shape_take(face, -0.5)
    gen = AutoGenerator(model, GenerationSettings(threshold_mm=1e3, l2=0.0))
    for f in frames:
        gen.step(f)
    assert gen.model.n_shapes == 1 and gen._buffered == len(frames)
    c = gen.rebase_neutral()
    want = np.quantile(weights, REBASE_QUANTILE)  # the weights' 1% quantile (-0.485)
    assert abs(c[0] - want) < 1e-6
    d = model.deltas[0]
    assert np.abs(gen.model.neutral - (face.vertices + want * d)).max() < 1e-9
    assert np.abs(gen.model.deltas[0] - (1 - want) * d).max() < 1e-9
    # every frame now fits with a weight >= 0, 1 still the strongest (a is (w - c) / (1 - c))
    fit = fit_sequence(gen.model, frames, l2=0.0, lip_fit=0.0)
    w = fit.weights[:, 0].astype(np.float64)
    inside = weights >= want
    assert np.abs(w[inside] - (weights[inside] - want) / (1 - want)).max() < 1e-5
    assert w.min() >= 0 and abs(w.max() - 1.0) < 1e-5
    assert np.abs(gen.rebase_neutral()).max() == 0.0  # done once: the low end is at 0 now


def test_rebased_neutral_leaves_a_take_above_the_rest_and_a_given_neutral_alone(face):
    model, frames, _ = _one_shape_take(face, 0.0)
    gen = AutoGenerator(model, GenerationSettings(threshold_mm=1e3, l2=0.0))
    for f in frames:
        gen.step(f)
    assert np.abs(gen.rebase_neutral()).max() == 0.0
    assert np.array_equal(gen.model.neutral, face.vertices)
    # autogen keeps a neutral it is given (the caller's zero)
    _, frames, _ = _one_shape_take(face, -0.5)
    given, _ = autogen(frames, face.faces, neutral=face.vertices)
    assert np.array_equal(given.neutral, face.vertices)


def test_overdrive_is_only_in_the_finished_models_fit(face):
    model = _rig_and_corrective(face)
    gen = AutoGenerator(model, GenerationSettings(overdrive=2.0))
    assert np.array_equal(gen.solver.upper, [1.0, 1.0])  # growth and refinement: weight 1 is the extreme
    assert np.array_equal(gen.output_solver().upper, [2.0, 1.0])
    assert np.array_equal(AutoGenerator(model, GenerationSettings(overdrive=1.0)).output_solver().upper, [1.0, 1.0])


def test_signed_fit_runs_generated_shapes_backwards_and_keeps_the_rig_at_zero_or_more(face):
    model = _rig_and_corrective(face)
    frames = model.evaluate(np.array([[-0.7, -0.5], [0.5, 0.4], [-2.0, 0.2]]))
    signed = fit_sequence(model, frames, l2=0.0, lip_fit=0.0, reverse=1.0)
    w = signed.weights.astype(np.float64)
    # the corrective follows the frame below 0 down to its bound, -1; the rig's jawOpen stops at 0
    assert np.abs(w[0] - [-0.7, 0.0]).max() < 1e-4 and np.abs(w[1] - [0.5, 0.4]).max() < 1e-4
    assert abs(w[2, 0] + 1.0) < 1e-6 and abs(w[2, 1] - 0.2) < 1e-4
    assert np.array_equal(signed.lower, [-1.0, 0.0])
    assert_weights_valid(w, 2, upper=signed.upper, lower=signed.lower)
    with pytest.raises(AssertionError, match=r"outside \[0, upper\]"):
        assert_weights_valid(w, 2, upper=signed.upper)
    plain = fit_sequence(model, frames, l2=0.0, lip_fit=0.0)
    assert plain.weights.min() >= 0 and np.array_equal(plain.lower, [0.0, 0.0])
    a = model.effective_deltas().reshape(2, -1).T
    for f, x in zip(frames, w, strict=True):
        ref = lsq_linear(a, (f - model.neutral).reshape(-1), bounds=([-1.0, 0.0], [3.0, 1.0]), method="bvls",
                         tol=1e-12).x
        assert np.abs(x - ref).max() < 1e-6


@pytest.mark.parametrize("bad", [-0.5, np.nan, np.inf])
def test_bad_reverse_is_refused(face, bad):
    model = _rig_and_corrective(face)
    with pytest.raises(ValueError, match="reverse: expected finite >= 0"):
        fit_sequence(model, model.evaluate(np.zeros((1, 2))), reverse=bad)


@pytest.mark.parametrize("lower, match", [(0.1, r"finite and <= 0"), (np.nan, r"finite and <= 0"),
                                          ([0.0, -1.0], r"expected a number or \(7,\) values")])
def test_bad_lower_bounds_are_refused(field_model, lower, match):
    with pytest.raises(ValueError, match="^lower: .*" + match):
        BoundedSolver(field_model, lower=lower)


@pytest.mark.parametrize("bad", [0.5, np.nan, np.inf, -1.0])
def test_bad_overdrive_is_refused(bad):
    with pytest.raises(ValueError, match="overdrive: expected finite >= 1"):
        GenerationSettings(overdrive=bad)


@pytest.mark.parametrize("upper, match", [(0.9, r"finite and >= 1"), (np.nan, r"finite and >= 1"),
                                          ([1.0, 2.0], r"expected a number or \(7,\) values")])
def test_bad_upper_bounds_are_refused(field_model, upper, match):
    with pytest.raises(ValueError, match="^upper: .*" + match):
        BoundedSolver(field_model, upper=upper)


def test_closed_lip_term_matches_lsq_linear(field_model, lip_frames):
    """Per frame, the fit with the lip term is the bounded least squares of the vertices stacked
    with the closed lips' gap rows (scipy's BVLS, the rows written out); the open frames get none."""
    frames, closed = lip_frames
    lw = 3.0
    solver = BoundedSolver(field_model, l2=0.01, lip_weight=lw)
    k, n0 = field_model.n_shapes, field_model.neutral
    p = inner_lip_pairs()
    eff = field_model.effective_deltas()
    a = eff.reshape(k, -1).T
    d = (eff[:, p[:, 0]] - eff[:, p[:, 1]]).reshape(k, -1).T
    ridge = np.sqrt(np.diag(solver.hessian()) - np.einsum("ij,ij->j", a, a))  # l2 and the Gram's own ridge
    refs = []
    for frame, shut in zip(frames, closed, strict=True):
        rows, rhs = [a, np.diag(ridge)], [(frame - n0).reshape(-1), np.zeros(k)]
        if shut:
            gap = (frame[p[:, 0]] - frame[p[:, 1]]) - (n0[p[:, 0]] - n0[p[:, 1]])
            rows.append(np.sqrt(lw) * d)
            rhs.append(np.sqrt(lw) * gap.reshape(-1))
        refs.append(lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=(0, 1), method="bvls", tol=1e-12).x)
        assert np.abs(solver.solve(frame) - refs[-1]).max() < 1e-9
    refs = np.stack(refs)
    for chain in (True, False):  # the sequence at once: the same answers
        assert np.abs(BoundedSolver(field_model, l2=0.01, lip_weight=lw).solve_many(frames, chain=chain)
                      - refs).max() < 1e-9
    # grown by a shape, it is the solver made fresh
    grown = BoundedSolver(field_model.without_shapes([k - 1]), l2=0.01, lip_weight=lw)
    grown.add_shape(field_model)
    assert np.abs(grown.solve_many(frames, chain=False) - refs).max() < 1e-9
    # each frame warm-started from its own earlier weights (the refinement's reservoir): the same answers,
    # from any start, the closed frames and the open ones each from their rows
    rng = np.random.default_rng(5)
    for start in (refs, rng.uniform(-0.5, 1.5, refs.shape)):
        warm = BoundedSolver(field_model, l2=0.01, lip_weight=lw).solve_many(frames, chain=False, start=start)
        assert np.abs(warm - refs).max() < 1e-9
    # with the temporal term the frames are solved one by one: the same as solving them in turn
    seq = BoundedSolver(field_model, l2=0.01, lt=0.5, lip_weight=lw)
    turn = BoundedSolver(field_model, l2=0.01, lt=0.5, lip_weight=lw)
    assert np.abs(seq.solve_many(frames) - np.stack([turn.solve(f) for f in frames])).max() < 1e-12


def test_warm_starts_of_unrelated_frames_are_checked(field_model):
    from facemorph.blendshapes.bpp import BoxQP

    solver = BoundedSolver(field_model)
    frames = np.repeat(field_model.neutral[None], 3, axis=0)
    with pytest.raises(ValueError, match=r"start: expected \(3, \d+\) weights with chain=False, got \(2, "):
        solver.solve_many(frames, chain=False, start=np.zeros((2, field_model.n_shapes)))
    with pytest.raises(ValueError, match="start: expected"):
        solver.solve_many(frames, chain=True, start=np.zeros((3, field_model.n_shapes)))
    qp = BoxQP(np.eye(2))
    with pytest.raises(ValueError, match=r"x0: expected \(k,\) = \(2,\), or \(3, 2\) with chain=False, got \(3, 3\)"):
        qp.solve_many(np.zeros((3, 2)), np.zeros((3, 3)), chain=False)


def test_closed_lip_term_trades_the_face_for_the_gap(face, field_model, lip_frames):
    """A shape that raises the brows and parts the lips by 0.6 mm, fitted to raised brows with closed
    lips: the term takes weight off it, so the gap gets closer to the frame's and the
    face's own objective gets worse; no more than that. Open frames are fitted as without the term."""
    fields = expression_fields()
    p = inner_lip_pairs()
    parting = np.zeros((468, 3))
    parting[p[:, 1], 1] = -0.06
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"],
                            deltas=np.stack([fields["brow_raise"] + parting, fields["smile_left"]]),
                            names=["brow_parting", "smile"], shape_group=np.zeros(2, np.int64))
    frame = face.vertices + fields["brow_raise"] + 0.5 * fields["smile_left"]
    assert _lips_closed(frame, face.vertices)
    plain, lips = BoundedSolver(model, l2=0.01), BoundedSolver(model, l2=0.01, lip_weight=300.0)
    wp, wl = plain.solve(frame), lips.solve(frame)
    a = model.effective_deltas().reshape(2, -1).T
    ridge = np.diag(plain.hessian()) - np.einsum("ij,ij->j", a, a)

    def face_objective(w):
        return float(np.sum((a @ w - (frame - face.vertices).reshape(-1)) ** 2) + ridge @ w**2)

    def gap_error(w):
        s = model.evaluate(w)
        return float(np.linalg.norm((s[p[:, 0]] - s[p[:, 1]]) - (frame[p[:, 0]] - frame[p[:, 1]])))

    assert wl[0] < wp[0]
    assert gap_error(wl) < 0.8 * gap_error(wp)
    assert face_objective(wl) >= face_objective(wp) - 1e-12
    frames, closed = lip_frames
    for f in frames[~closed]:
        assert np.abs(BoundedSolver(field_model, l2=0.01).solve(f) - BoundedSolver(
            field_model, l2=0.01, lip_weight=3.0).solve(f)).max() < 1e-12


def test_report_units(face):
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"])
    frame = face.vertices + np.array([0.1, 0.0, 0.0])  # every vertex 1 mm off
    res = BoundedSolver(model).fit(frame)
    assert res.rms_mm == pytest.approx(1.0) and res.max_mm == pytest.approx(1.0)
    assert res.sse_cm2 == pytest.approx(468 * 0.01)
    assert res.group_rms_mm.tolist() == pytest.approx([1.0])


def test_unseen_expression_adds_a_shape_seen_one_adds_none(face):
    fields = expression_fields()
    gen = AutoGenerator(initial_model(face.vertices, face.faces, "none"), GenerationSettings(threshold_mm=0.5))
    gen.step(face.vertices + fields["jaw_open"], 0)
    assert gen.model.n_shapes == 1 and gen.added_at == [0]
    res = gen.step(face.vertices + 0.7 * fields["jaw_open"], 1)  # seen: the same expression, weaker
    assert gen.model.n_shapes == 1 and res.rms_mm < 1.0 and res.weights[0] > 0.5
    gen.step(face.vertices + fields["brow_raise"], 2)  # unseen
    assert gen.model.n_shapes == 2 and gen.added_at == [0, 2]


def test_group_shape_moves_nothing_outside_its_weights(face):
    _names, weights = preset_groups("three")
    # the paper's split, one shape per group (the shape over several groups: test_a_motion_over_two_groups_...)
    gen = AutoGenerator(initial_model(face.vertices, face.faces, "three"),
                        GenerationSettings(threshold_mm=0.5, join_growth=False))
    fields = expression_fields()
    gen.step(face.vertices + fields["jaw_open"] + fields["brow_raise"], 0)
    assert gen.model.n_shapes >= 2
    eff = gen.model.effective_deltas()
    for j, g in enumerate(gen.model.shape_group):
        outside = weights[g] == 0
        assert outside.any() and np.abs(eff[j][outside]).max() == 0.0


def test_groups_partition_of_unity_and_soft(face):
    for preset in ("none", "halves", "three", "five"):
        names, w = preset_groups(preset)
        assert w.shape == (len(names), 468)
        assert np.allclose(w.sum(axis=0), 1.0) and w.min() >= 0 and w.max() <= 1
    names, w = preset_groups("halves")
    assert w[names.index("left"), 263] == 1.0 and w[names.index("right"), 33] == 1.0
    assert ((w > 0) & (w < 1)).any()  # a soft band, not a hard cut
    with pytest.raises(ValueError, match="groups: expected one of"):
        preset_groups("seven")
    with pytest.raises(ValueError, match="468-vertex face"):
        preset_groups("three", n_vertices=100)


def test_groups_toml(tmp_path, face):
    good = tmp_path / "g.toml"
    good.write_text("# two groups\n[groups.top]\nvertices = [10, 151]\n[groups.bottom]\nvertices = [152, 17]\n")
    names, w = load_groups_toml(good, face.vertices, face.faces)
    assert names == ["top", "bottom"] and np.allclose(w.sum(axis=0), 1)
    bad = tmp_path / "bad.toml"
    bad.write_text("[groups.top]\nvertices = [10,, 151]\n")
    with pytest.raises(ValueError, match=r"bad.toml.*line"):
        load_groups_toml(bad, face.vertices, face.faces)
    for text, msg in [("[other]\nx = 1\n", "line 1: unknown key 'other'"),
                      ("[groups.a]\nverts = [1]\n", "line 2: unknown key 'verts' in \\[groups.a\\]"),
                      ("[groups.a]\n\nvertices = ['x']\n", "line 3: group 'a': 'vertices' must be a non-empty list"),
                      ("[groups.a]\nvertices = [9999]\n", r"line 2: group 'a': vertex indices must be in \[0, 468\)"),
                      ("[groups.joined]\nvertices = [1]\n", r"line 1: group 'joined': the name is facemorph's own"),
                      ("[groups.rig]\nvertices = [1]\n", r"line 1: group 'rig': the name is facemorph's own")]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_groups_toml(bad, face.vertices, face.faces)
    with pytest.raises(ValueError, match="two groups' cores"):
        harmonic_groups(face.vertices, face.faces, [np.array([1, 2]), np.array([2, 3])])
    from facemorph.blendshapes.groups import JOINED_GROUP, RESERVED_GROUPS
    from facemorph.blendshapes.template import RIG_GROUP

    assert set(RESERVED_GROUPS) == {RIG_GROUP, JOINED_GROUP}  # the engine's own groups, all reserved


def test_laplacian_smoothing_strips_noise_keeps_signal(face):
    smoother = LaplacianSmoother(face.vertices, face.faces)
    signal = expression_fields()["smile_left"]
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 0.05, signal.shape)
    out = smoother(signal + noise)
    # the noise's roughness drops by an order of magnitude
    assert smoother.energy(out - smoother(signal)) < 0.35 * smoother.energy(noise)
    # and the expression survives: the error to the clean signal is below the noise it started with
    assert rms_mm(out, signal) < 0.8 * rms_mm(signal + noise, signal)
    assert np.allclose(LaplacianSmoother(face.vertices, face.faces, lam=0)(signal), signal)
    with pytest.raises(ValueError, match="order"):
        LaplacianSmoother(face.vertices, face.faces, order=3)


def test_lip_contact_keeps_closed_lips_closed(face):
    pairs = inner_lip_pairs()
    assert pairs.shape == (9, 2) and [13, 14] in pairs.tolist()
    rng = np.random.default_rng(4)
    smiled = expression_fields()["smile_left"]
    raw = smiled + rng.normal(0, 0.05, smiled.shape)
    processed = LaplacianSmoother(face.vertices, face.faces)(raw)
    # the lips are at rest (closed) in the frame: every pair keeps the raw relative displacement
    fixed = apply_lip_contact(processed, raw, face.vertices, face.vertices, pairs)
    up, lo = pairs[:, 0], pairs[:, 1]
    gap_raw = (raw[up] - raw[lo])
    assert np.allclose(fixed[up] - fixed[lo], gap_raw)
    assert not np.allclose(processed[up] - processed[lo], gap_raw)  # smoothing alone would open them
    # a frame with the mouth open leaves the pairs alone
    open_frame = face.vertices + expression_fields()["jaw_open"]
    assert np.allclose(apply_lip_contact(processed, raw, open_frame, face.vertices, pairs)[up], processed[up])


def test_paper_policy_defining_behaviour(face):
    fields = expression_fields()
    settings = GenerationSettings(policy="paper", tolerance_sse=1.0, groups="three")
    gen = AutoGenerator(initial_model(face.vertices, face.faces, "three"), settings)
    small = face.vertices + 0.05 * fields["smile_left"]  # SSE well under 1 cm^2
    res = gen.step(small, 0)
    assert gen.model.n_shapes == 0 and res.sse_cm2 < 1.0
    big = face.vertices + fields["jaw_open"]
    gen.step(big, 1)
    # one shape per vertex group, each the frame's full delta
    assert gen.model.n_shapes == 3 and gen.added_at == [1, 1, 1]  # one entry per shape
    assert sorted(gen.model.shape_group.tolist()) == [0, 1, 2]
    for d in gen.model.deltas:
        assert np.allclose(d, big - face.vertices)
    # and the groups together express the frame exactly
    assert np.allclose(gen.model.evaluate(np.ones(3)), big)


def test_default_beats_paper_on_a_synthetic_performance():
    perf = synthetic_performance(600, seed=5)
    tr, te, clean = perf.frames[:400], perf.frames[400:], perf.clean[400:]

    def held_out(settings):
        model, _ = autogen(tr, perf.faces, settings=settings)
        fit = fit_sequence(model, te)
        recon = model.evaluate(fit.weights.astype(np.float64))
        return model.n_shapes, float(np.median(rms_mm(recon, clean)))

    k_def, rms_def = held_out(GenerationSettings())
    k_pap, rms_pap = held_out(GenerationSettings(policy="paper", tolerance_sse=10.0))
    assert rms_def <= rms_pap and k_def <= k_pap + 5


def test_garbage_frames_do_not_grow_the_model(face):
    gen = AutoGenerator(initial_model(face.vertices, face.faces, "three"))
    rng = np.random.default_rng(6)
    for i in range(5):
        gen.step(face.vertices + rng.normal(0, 2.0, face.vertices.shape), i)  # 2 cm noise: tracking garbage
    assert gen.model.n_shapes == 0


def test_the_growth_signal_is_that_of_the_frame_or_none(face):
    """What a frame's growth test compared with the threshold is never a previous frame's: a frame
    that is not tested (grow=False: a covered mouth, a settling track) has none."""
    gen = AutoGenerator(initial_model(face.vertices, face.faces, "three"))
    jaw = face.vertices + 1.5 * expression_fields()["jaw_open"]
    gen.step(jaw, 0)
    assert gen.last_signal_mm > gen.settings.threshold_mm  # a jaw the empty model misses
    gen.step(jaw, 1, grow=False)
    assert np.isnan(gen.last_signal_mm)


def test_neutral_estimate_is_robust():
    perf = synthetic_performance(300, seed=7)
    neutral, used = estimate_neutral(perf.frames)
    single = perf.frames[0]
    assert rms_mm(neutral, perf.neutral) < 0.5 * rms_mm(single, perf.neutral) and len(used) == 60
    with pytest.raises(ValueError, match="no finite frame"):
        estimate_neutral(np.full((3, 468, 3), np.nan))


def test_model_round_trip(tmp_path, field_model):
    path = field_model.save(tmp_path / "m.npz")
    back = BlendshapeModel.load(path)
    for key, value in field_model.arrays().items():
        assert np.array_equal(back.arrays()[key], value), key


def test_model_validation(face):
    ok = {"neutral": face.vertices, "faces": face.faces, "group_weights": np.ones((1, 468)), "group_names": ["f"]}
    BlendshapeModel(**ok)
    cases = [
        ({"neutral": np.zeros((468, 2))}, r"neutral: expected shape \(any, 3\)"),
        ({"faces": np.array([[0, 1, 999]])}, "faces: expected indices < 468"),
        ({"group_weights": np.full((1, 468), 2.0)}, "group_weights"),
        ({"group_names": ["a", "b"]}, "group_names: expected 1"),
        ({"deltas": np.zeros((2, 468, 3)), "names": ["a"]}, "names: expected 2"),
        ({"deltas": np.zeros((1, 468, 3)), "names": ["a"], "shape_group": [3]}, "shape_group"),
        ({"deltas": np.full((1, 468, 3), np.nan), "names": ["a"], "shape_group": [0]}, "deltas: expected finite"),
    ]
    for change, msg in cases:
        with pytest.raises(ValueError, match=msg):
            BlendshapeModel(**{**ok, **change})
    model = BlendshapeModel(**ok)
    with pytest.raises(ValueError, match="weights: expected"):
        model.evaluate(np.zeros(3))
    with pytest.raises(ValueError, match="vertex_weights"):
        BoundedSolver(model, vertex_weights=np.zeros(468))
    with pytest.raises(ValueError, match=r"warm_start: expected \(0,\) weights, got \(2,\)"):
        AutoGenerator(model).set_model(model, warm_start=np.zeros(2))
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="lip_weight: expected finite >= 0"):
            BoundedSolver(model, lip_weight=bad)
        with pytest.raises(ValueError, match="lip_fit: expected finite >= 0"):
            GenerationSettings(lip_fit=bad)
    with pytest.raises(ValueError, match="policy"):
        GenerationSettings(policy="greedy")
    with pytest.raises(ValueError, match="threshold_mm"):
        GenerationSettings(threshold_mm=0)
    with pytest.raises(ValueError, match="smoothing: expected >= 0"):
        GenerationSettings(smoothing=-0.1)
    with pytest.raises(ValueError, match="frames: expected"):
        fit_sequence(model, np.zeros((3, 10, 3)))


def test_model_load_refuses_bad_files(tmp_path, face):
    np.savez(tmp_path / "future.npz", format_version=99, neutral=face.vertices, faces=face.faces)
    with pytest.raises(ValueError, match="newer than this facemorph"):
        BlendshapeModel.load(tmp_path / "future.npz")
    np.savez(tmp_path / "wrong.npz", neutral=face.vertices, faces=face.faces, deltas=np.zeros((2, 10, 3)),
             names=np.array(["a", "b"]))
    with pytest.raises(ValueError, match=r"wrong.npz: deltas"):
        BlendshapeModel.load(tmp_path / "wrong.npz")


def _generator_with(face, deltas, frames_weights, noise_cm, seed=0):
    """A one-group generator whose model is ``deltas`` and whose reservoir holds the frames
    neutral + w @ deltas + noise (the end-of-take state, for the pruning tests)."""
    rng = np.random.default_rng(seed)
    k = len(deltas)
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"], deltas=np.asarray(deltas), names=[f"s{j}" for j in range(k)],
                            shape_group=np.zeros(k, np.int64))
    gen = AutoGenerator(model, GenerationSettings(groups="none"))
    truth = face.vertices + np.einsum("tk,knc->tnc", frames_weights, np.asarray(deltas)[: frames_weights.shape[1]])
    for f in truth + rng.normal(0, noise_cm, truth.shape):
        gen._remember(f)
    return gen


def test_a_shape_that_only_explains_noise_does_not_pay_for_itself(face):
    fields = expression_fields()
    rng = np.random.default_rng(3)
    real = np.stack([fields["jaw_open"], fields["smile_left"]])
    noise_shape = rng.normal(0, 0.05, (468, 3))  # a shape born of landmark noise
    w = rng.uniform(0, 1, (400, 2)) * (rng.uniform(size=(400, 2)) < 0.5)
    gen = _generator_with(face, np.concatenate([real, noise_shape[None]]), w, noise_cm=0.05)
    worth, cos = shape_worth(gen)
    assert worth[:2].min() > 10 and worth[2] < 1.0  # in units of the shape's description cost
    assert np.allclose(np.diag(cos), 1.0)
    removed = prune(gen)
    assert removed == ["s2"] and gen.model.names == ["s0", "s1"]


def test_a_mixed_shape_is_replaced_by_the_motion_the_shapes_missed(face):
    """Three motions, a model with two of them and a mix of those two in place of the third: the
    replacement move puts the missed motion (brow) where the mix was, and the frames' error falls to
    the noise; the count and the names stay."""
    fields = expression_fields()
    rng = np.random.default_rng(11)
    jaw, smile, brow = fields["jaw_open"], fields["smile_left"], fields["brow_raise"]
    w = rng.uniform(0, 1, (400, 3)) * (rng.uniform(size=(400, 3)) < 0.5)
    gen = _generator_with(face, np.stack([jaw, smile, 0.5 * (jaw + smile)]), np.zeros((400, 0)), noise_cm=0.0)
    truth = face.vertices + np.einsum("tk,knc->tnc", w, np.stack([jaw, smile, brow]))
    gen._buffered = gen._seen = 0
    for f in truth + rng.normal(0, 0.01, truth.shape):
        gen._remember(f)
    before = gen.solver.fit_many(gen._buffer[: gen._buffered]).rms_mm
    assert replace_weak(gen) >= 1
    after = gen.solver.fit_many(gen._buffer[: gen._buffered]).rms_mm
    assert gen.model.names == ["s0", "s1", "s2"] and gen.model.n_shapes == 3
    eff = gen.model.effective_deltas().reshape(3, -1)
    cos = eff @ brow.reshape(-1) / (np.linalg.norm(eff, axis=1) * np.linalg.norm(brow))
    assert cos.max() > 0.99  # one shape is the brow now
    # mm: the frames with the brow up were 1-1.6 mm off; the noise (0.17 mm a vertex) is what is left
    assert np.quantile(after, 0.95) < 0.25 and np.quantile(before, 0.95) > 1.0


def test_no_replacement_when_the_shapes_explain_the_frames(face):
    fields = expression_fields()
    rng = np.random.default_rng(12)
    shapes = np.stack([fields["jaw_open"], fields["smile_left"], fields["brow_raise"]])
    w = rng.uniform(0, 1, (300, 3)) * (rng.uniform(size=(300, 3)) < 0.5)
    gen = _generator_with(face, shapes, w, noise_cm=0.01)
    deltas = gen.model.deltas.copy()
    assert replace_weak(gen) == 0
    assert np.array_equal(gen.model.deltas, deltas)  # every refused move is undone exactly


def test_a_motion_split_between_two_shapes_is_merged_into_one(face):
    """Three motions and a model with four shapes, the brow split between two of them (the brow plus
    and minus a third of the smile, each used half the time): the pair merge makes them one brow; the
    frames' error stays at the noise; the shape of least worth is the one removed."""
    fields = expression_fields()
    rng = np.random.default_rng(14)
    jaw, smile, brow = fields["jaw_open"], fields["smile_left"], fields["brow_raise"]
    w = rng.uniform(0, 1, (400, 3)) * (rng.uniform(size=(400, 3)) < 0.5)
    model = [jaw, smile, brow + smile / 3, brow - smile / 3]
    gen = _generator_with(face, np.stack(model), np.zeros((400, 0)), noise_cm=0.0)
    truth = face.vertices + np.einsum("tk,knc->tnc", w, np.stack([jaw, smile, brow]))
    gen._buffered = gen._seen = 0
    for f in truth + rng.normal(0, 0.01, truth.shape):
        gen._remember(f)
    removed = merge_pairs(gen)
    assert len(removed) == 1 and removed[0] in ("s2", "s3") and gen.model.n_shapes == 3
    assert gen.model.names[:2] == ["s0", "s1"]  # the other shapes keep their names and order
    eff = gen.model.effective_deltas().reshape(3, -1)
    cos = eff @ brow.reshape(-1) / (np.linalg.norm(eff, axis=1) * np.linalg.norm(brow))
    assert cos.max() > 0.99
    after = gen.solver.fit_many(gen._buffer[: gen._buffered]).rms_mm
    assert np.quantile(after, 0.95) < 0.25  # mm: the noise (0.17 mm a vertex)


def test_no_pair_merge_between_distinct_motions(face):
    """Both smiles and the left smile alone are close shapes (cosine 0.7) but two motions, used
    apart: merging them costs far more than a shape's description, and each try is undone exactly."""
    fields = expression_fields()
    rng = np.random.default_rng(15)
    both = fields["smile_left"] + fields["smile_right"]
    shapes = np.stack([fields["jaw_open"], both, fields["smile_left"], fields["brow_raise"]])
    w = rng.uniform(0, 1, (300, 4)) * (rng.uniform(size=(300, 4)) < 0.5)
    gen = _generator_with(face, shapes, w, noise_cm=0.01)
    deltas = gen.model.deltas.copy()
    assert merge_pairs(gen) == []
    assert np.array_equal(gen.model.deltas, deltas) and gen.model.names == ["s0", "s1", "s2", "s3"]


def test_strongest_direction_matches_the_svd():
    from facemorph.blendshapes.selection import strongest_direction

    rng = np.random.default_rng(13)
    u, _ = np.linalg.qr(rng.normal(size=(200, 5)))
    v, _ = np.linalg.qr(rng.normal(size=(60, 5)))
    rows = (u * [10.0, 5, 2, 1, 0.5]) @ v.T + 1e-3 * rng.normal(size=(200, 60))
    ref = np.linalg.svd(rows, full_matrices=False)[2][0]
    assert abs(float(strongest_direction(rows) @ ref)) > 1 - 1e-9


def test_parallel_shapes_are_merged_and_the_rest_kept(face):
    fields = expression_fields()
    rng = np.random.default_rng(4)
    jaw, smile = fields["jaw_open"], fields["smile_left"]
    twin = 0.5 * jaw + rng.normal(0, 1e-3, jaw.shape)  # the same motion again (cosine ~1)
    w = rng.uniform(0, 1, (400, 3)) * (rng.uniform(size=(400, 3)) < 0.5)
    gen = _generator_with(face, np.stack([jaw, smile, twin]), w, noise_cm=0.02)
    removed = prune(gen)
    assert len(removed) == 1 and removed[0] in ("s0", "s2") and "s1" in gen.model.names
    # what is left still explains the frames (the survivor absorbed its twin)
    x = gen._buffer[: gen._buffered]
    fit = gen.solver.fit_many(x)
    assert np.median(fit.rms_mm) < 0.5


def test_shapes_that_move_together_across_groups_are_joined(face):
    """A jaw that the halves split into a left and a right shape, always at the same weight, becomes
    one shape in the joined group (the sum of the two effective deltas: the same motion); a brow of
    the left half that moves on its own stays; a motion of one half grows in that half."""
    from facemorph.blendshapes.generation import JOINED_GROUP

    fields = expression_fields()
    base = initial_model(face.vertices, face.faces, "halves")
    jaw, brow = fields["jaw_open"], fields["brow_raise"]
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=base.group_weights,
                            group_names=base.group_names, deltas=np.stack([jaw, jaw, brow]),
                            names=["jaw_l", "jaw_r", "brow_l"], shape_group=np.array([0, 1, 0]))
    rng = np.random.default_rng(8)
    w = rng.uniform(0, 1, (400, 2)) * (rng.uniform(size=(400, 2)) < 0.5)
    gen = AutoGenerator(model, GenerationSettings(groups="halves"))
    motion = model.effective_deltas()
    truth = face.vertices + w[:, 0, None, None] * (motion[0] + motion[1]) + w[:, 1, None, None] * motion[2]
    for f in truth + rng.normal(0, 0.02, truth.shape):
        gen._remember(f)
    removed = prune(gen)
    m = gen.model
    assert m.group_names == [*base.group_names, JOINED_GROUP] and np.allclose(m.group_weights[-1], 1.0)
    assert len(removed) == 1 and m.n_shapes == 2 and "brow_l" in m.names
    joined = m.names.index(({"jaw_l", "jaw_r"} - set(removed)).pop())  # the set keeps one name
    assert m.shape_group[joined] == 2 and m.shape_group[m.names.index("brow_l")] == 0
    cos = np.vdot(m.effective_delta(joined), jaw) / np.linalg.norm(m.effective_delta(joined)) / np.linalg.norm(jaw)
    assert cos > 0.99  # the whole jaw, both halves
    fit = gen.solver.fit_many(truth)
    assert np.median(fit.rms_mm) < 0.1  # the same motion as before, one shape fewer
    assert 2 not in gen._generation_groups()
    gen.step(face.vertices + 1.5 * fields["smile_left"], 0)  # a new motion grows in the halves only
    assert set(gen.model.shape_group[2:].tolist()) <= {0, 1} and gen.model.n_shapes > 2


def test_a_motion_over_two_groups_grows_one_shape_confined_to_them(face):
    """join_growth: a frame whose residual passes the threshold in two groups grows one shape in the
    joined group, the residual weighted by those groups (zero where neither reaches); without it (the
    default), one shape per group (the paper's split). autogen's per-group errors widen with the new
    group."""
    from facemorph.blendshapes.generation import JOINED_GROUP

    fields = expression_fields()
    frame = face.vertices + 1.5 * (fields["jaw_open"] + fields["brow_raise"])
    base = initial_model(face.vertices, face.faces, "three")
    probe = AutoGenerator(base, GenerationSettings())
    _, signal = probe._missed(probe.solver.fit(frame), frame)
    over = np.flatnonzero(signal > GenerationSettings().threshold_mm)
    assert len(over) >= 2  # brows and mouth
    gen = AutoGenerator(base, GenerationSettings(join_growth=True))
    gen.step(frame, 0)
    m = gen.model
    assert m.n_shapes == 1 and m.group_names == [*base.group_names, JOINED_GROUP]
    assert m.shape_group[0] == len(base.group_names)
    reach = base.group_weights[over].sum(axis=0)
    moved = np.linalg.norm(m.effective_delta(0), axis=1)
    assert np.all(moved[reach < 1e-12] < 1e-12) and moved.max() > 0.1
    assert gen.solver.fit(frame).rms_mm < 0.5 * probe.solver.fit(frame).rms_mm
    split = AutoGenerator(base, GenerationSettings())  # the default
    split.step(frame, 0)
    assert sorted(split.model.shape_group.tolist()) == sorted(over.tolist())
    assert split.model.group_names == base.group_names
    frames = np.stack([face.vertices, face.vertices + 0.01 * fields["jaw_open"], frame, frame])
    _, fit = autogen(frames, face.faces, neutral=face.vertices, settings=GenerationSettings(join_growth=True))
    assert fit.group_rms_mm.shape == (4, len(base.group_names) + 1)
    assert np.isnan(fit.group_rms_mm[:2, -1]).all() and np.isfinite(fit.group_rms_mm[2:]).all()


def test_a_joined_shape_splits_into_its_groups_parts_for_matching(face):
    """split_joined gives a joined shape's parts by the groups it was joined across (summing to it,
    owned by it); a geometric match drives a rig of half-face jaws with both halves at ~1."""
    from dataclasses import replace

    from facemorph.blendshapes.generation import JOINED_GROUP, split_joined
    from facemorph.retarget.rigs import match_rigs

    jaw, brow = expression_fields()["jaw_open"], expression_fields()["brow_raise"]
    halves = initial_model(face.vertices, face.faces, "halves")
    model = BlendshapeModel(face.vertices, face.faces, np.vstack([halves.group_weights, np.ones((1, 468))]),
                            [*halves.group_names, JOINED_GROUP], np.stack([brow, jaw]), ["brow_l", "jaw"],
                            np.array([0, 2]))
    parts, owner, names = split_joined(model)
    assert names == ["brow_l", "jaw@left", "jaw@right"] and owner.tolist() == [0, 1, 1]
    assert np.allclose(parts[1] + parts[2], jaw) and np.allclose(parts[0], model.effective_delta(0))
    target = replace(halves, deltas=np.stack([jaw, jaw]), names=["jawLeft_half", "jawRight_half"],
                     shape_group=np.array([0, 1]))
    cmap = match_rigs(model, target, np.arange(468), np.arange(468), sparsity=0.0)
    assert cmap.source_names == ["brow_l", "jaw"] and cmap.matrix.shape == (2, 2)
    assert np.allclose(cmap.matrix[:, 1], 1.0, atol=0.02) and cmap.fit_error[1] < 0.02
    plain = replace(model, group_weights=halves.group_weights, group_names=halves.group_names,
                    shape_group=np.array([0, 0]))
    assert split_joined(plain)[2] == ["brow_l", "jaw"]  # nothing joined: the shapes as they are


def test_named_shapes_are_never_pruned(face):
    fields = expression_fields()
    rng = np.random.default_rng(5)
    idle = rng.normal(0, 0.05, (468, 3))
    w = rng.uniform(0, 1, (300, 1))
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"], deltas=np.stack([fields["jaw_open"], idle]),
                            names=["jawOpen", "mouthClose"], shape_group=np.zeros(2, np.int64))
    gen = AutoGenerator(model, GenerationSettings(groups="none"), prior={"jawOpen": fields["jaw_open"],
                                                                          "mouthClose": idle})
    for f in face.vertices + w[:, :, None] * fields["jaw_open"][None] + rng.normal(0, 0.05, (300, 468, 3)):
        gen._remember(f)
    assert prune(gen) == [] and gen.model.names == ["jawOpen", "mouthClose"]


def test_autogen_weights_follow_the_pruned_model():
    perf = synthetic_performance(400, seed=9)
    model, fit = autogen(perf.frames, perf.faces)
    assert fit.weights.shape == (400, model.n_shapes)
    valid = fit.valid
    assert np.all(fit.weights[valid] >= 0) and np.all(fit.weights[valid] <= 1)
