"""The ARKit rig: the template, its adaptation to a person, the prior, and names across rigs."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facemorph.blendshapes.adapt import TRANSFERS, adapt_template
from facemorph.blendshapes.generation import AutoGenerator, GenerationSettings
from facemorph.blendshapes.template import BLINKS, RIG_GROUP, arkit_rig, data_dir, load_arkit_template
from facemorph.canonical import load_canonical_face
from facemorph.landmarks.arkit import ARKIT_NAMES
from facemorph.names import name_key, name_matrix
from facemorph.retarget.matching import MIN_SHARED_NAMES, match_by_names

#: Equalities up to the transfer's direct solve (cm).
SOLVE_CM = 1e-6


@pytest.fixture(scope="module")
def face():
    return load_canonical_face()


@pytest.fixture(scope="module")
def template():
    return load_arkit_template()


def test_template_names_counts_and_frame(template, face):
    # all of ARKit's 52 but tongueOut (no landmark sees it), in MediaPipe's order, its spelling
    want = [n for n in ARKIT_NAMES if n not in ("_neutral", "tongueOut")]
    assert list(template.names) == want and len(want) == 51
    assert template.deltas.shape == (51, 468, 3) and np.isfinite(template.deltas).all()
    # ICT's face at the canonical face's vertices, in the canonical frame: close, not the same face
    gap = np.linalg.norm(template.neutral - face.vertices, axis=1)
    assert np.median(gap) < 0.2 and gap.max() < 2.0
    size = np.linalg.norm(template.deltas, axis=2).max(axis=1)  # cm
    assert size.min() > 0.1 and size.max() < 5.0
    jaw = template.names.index("jawOpen")
    chin = template.deltas[jaw, 152]  # the chin moves down and back, on the jaw's arc
    assert np.argmax(size) == jaw and chin[1] < -2.0 and chin[2] < -2.0 and abs(chin[0]) < 0.01
    # left is the subject's: +x in the face frame
    left = template.deltas[template.names.index("mouthSmileLeft")]
    assert np.linalg.norm(left[291]) > 3 * np.linalg.norm(left[61])  # 291: the subject's left mouth corner
    # the name map documents every name and what was left out
    doc = tomllib.loads((data_dir() / "names.toml").read_text())
    assert list(doc["names"]) == want
    assert (data_dir() / "README.md").exists() and (data_dir() / "LICENSE-ICT-FaceKit").exists()


@pytest.mark.parametrize("transfer", TRANSFERS)
def test_adaptation_of_a_zero_template_is_zero(template, face, transfer):
    person = face.vertices * 1.1 + np.array([0.0, 0.5, 0.0])
    out = adapt_template(template.neutral, np.zeros((3, 468, 3)), person, face.faces, transfer)
    assert out.shape == (3, 468, 3) and np.abs(out).max() < SOLVE_CM


@pytest.mark.parametrize("transfer", TRANSFERS)
def test_adaptation_follows_a_rigid_motion_and_scale(template, face, transfer):
    rot = Rotation.from_euler("xyz", [0.3, -0.5, 0.2]).as_matrix()
    deltas = template.deltas[:6]
    same = adapt_template(template.neutral, deltas, template.neutral, face.faces, transfer)
    assert np.abs(same - deltas).max() < 1e-4  # onto itself: the template as it is
    moved = 1.2 * template.neutral @ rot.T + np.array([3.0, -2.0, 10.0])
    out = adapt_template(template.neutral, deltas, moved, face.faces, transfer)
    assert np.abs(out - 1.2 * deltas @ rot.T).max() < 1e-4  # turned and scaled with the head, not moved


def test_adaptation_validates(template, face):
    with pytest.raises(ValueError, match="method: expected one of"):
        adapt_template(template.neutral, template.deltas[:1], face.vertices, face.faces, "biharmonic!")
    with pytest.raises(ValueError, match="deltas"):
        adapt_template(template.neutral, template.deltas[:1, :400], face.vertices, face.faces)
    with pytest.raises(ValueError, match="neutral"):
        adapt_template(template.neutral, template.deltas[:1], face.vertices[:400], face.faces)
    with pytest.raises(ValueError, match="neutral"):
        arkit_rig(face.vertices[:, :2], face.faces)


def test_arkit_rig_closes_the_lids(face):
    from facemorph.metrics import eye_aperture

    model, _ = arkit_rig(face.vertices, face.faces)
    assert model.names == list(load_arkit_template().names) and model.group_names[-1] == RIG_GROUP
    assert np.allclose(model.group_weights[-1], 1.0) and (model.shape_group == len(model.group_names) - 1).all()
    w = np.zeros(model.n_shapes)
    for name in BLINKS:
        w[model.names.index(name)] = 1.0
    closed = eye_aperture(model.evaluate(w)[None])[0]
    open_ = eye_aperture(model.neutral[None])[0]
    assert (closed < 0.1).all() and (open_ > 0.2).all(), (closed, open_)  # the metric's "closed" and "open"


def _exercise(model, names: list[str], frames: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames (T, 468, 3) cm that move only ``names`` of ``model``, each in this person's own way (its
    template motion turned 20 degrees about x); the true weights (T, k) and the person's deltas."""
    w = np.zeros((frames, model.n_shapes))
    for name in names:
        w[:, model.names.index(name)] = 0.5 + 0.5 * np.sin(np.linspace(0, 12, frames) + rng.uniform(0, 6))
    d = model.deltas.copy()
    turn = Rotation.from_euler("x", 0.35).as_matrix()
    for name in names:
        d[model.names.index(name)] = d[model.names.index(name)] @ turn.T
    noise = rng.normal(0, 0.005, (frames, 468, 3))
    return model.neutral + np.einsum("tk,kvc->tvc", w, d) + noise, w, d


def test_the_prior_keeps_unexercised_shapes_at_their_template(face):
    model, adapted = arkit_rig(face.vertices * 1.05, face.faces)
    prior = dict(zip(model.names, adapted, strict=True))
    # no correctives (a threshold no frame passes): the named shapes alone take the data; each frame's
    # reading of the named shapes (what MediaPipe's scores are in a capture) is the true weight
    gen = AutoGenerator(model, GenerationSettings(refine_every=50, buffer_frames=200, threshold_mm=50.0,
                                                  score_prior=1.0), prior=prior)
    exercised = ["jawOpen", "mouthSmileLeft"]
    frames, w, person = _exercise(model, exercised, 300, np.random.default_rng(3))
    rms = [gen.step(f, t, named_target=dict(zip(model.names, w[t], strict=True))).rms_mm
           for t, f in enumerate(frames)]
    gen.finish()
    final = gen.model
    assert final.names == model.names and gen.refinements >= 5
    assert np.median(rms[-50:]) < np.median(rms[:50])  # the personalised rig fits better

    def rel(j, a, b):
        return np.linalg.norm(a[j] - b[j]) / np.linalg.norm(adapted[j])

    for name in exercised:  # smile stays smile, and becomes this person's smile
        j = final.names.index(name)
        assert rel(j, final.deltas, person) < 0.5 * rel(j, adapted, person), name
    for j, name in enumerate(final.names):  # the others stay at their template
        if name not in exercised:
            assert rel(j, final.deltas, adapted) < 1e-3, name


def test_name_keys_and_matrix():
    assert name_key("eyeBlink_L") == name_key("EyeBlinkLeft") == name_key("eyeblink left") == "eyeblinkleft"
    assert name_key("jawOpen") == name_key("JawOpen") != name_key("jawOpenLeft")
    src = ["jawOpen", "browInnerUp", "cheekPuff_L", "cheekPuff_R", "corrective_001"]
    tgt = ["JawOpen", "browInnerUp_L", "browInnerUp_R", "CheekPuff", "mouthClose"]
    a = name_matrix(src, tgt)
    want = np.zeros((5, 5))
    want[0, 0] = 1.0  # same name, other case
    want[1, 1] = want[2, 1] = 1.0  # a whole source drives both halves of the target
    want[3, 2] = want[3, 3] = 0.5  # the halves of a split source average into the whole target
    assert np.array_equal(a, want)  # the corrective and mouthClose take part in nothing


def test_match_by_names_validates():
    names = list(load_arkit_template().names)
    cmap = match_by_names([*names, "corrective_001"], [n[0].upper() + n[1:] for n in names])
    assert np.array_equal(cmap.matrix[:, :51], np.eye(51)) and not cmap.matrix[:, 51].any()
    with pytest.raises(ValueError, match=f"at least {MIN_SHARED_NAMES}"):
        match_by_names(["jaw_open", "smile"], names)
