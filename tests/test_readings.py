"""The rig's readings (facemorph.readings): scores against the neutral's, the gaze held under a closing
lid, and what a model without a rig reads."""

from __future__ import annotations

import numpy as np
import pytest

from facemorph.blendshapes import AutoGenerator
from facemorph.blendshapes.generation import initial_model
from facemorph.blendshapes.template import arkit_rig
from facemorph.canonical import load_canonical_face
from facemorph.gaze import EYE_LOOK_NAMES, direction_angles, eye_look, iris_points_for_gaze, toward_camera
from facemorph.landmarks.arkit import ARKIT_NAMES
from facemorph.readings import BLINK_GATE, RigReadings
from facemorph.synthetic import synthetic_eyes

#: Gaze angles come back from exact iris points to this (rad), and the eyeball centres to this (cm).
EXACT_RAD = 1e-9
EXACT_CM = 1e-9


@pytest.fixture(scope="module")
def rig_generator() -> AutoGenerator:
    face = load_canonical_face()
    model, adapted = arkit_rig(face.vertices, face.faces)
    prior = dict(zip(model.names, adapted, strict=True))
    driven = tuple(n for n in EYE_LOOK_NAMES if n in prior)
    return AutoGenerator(model, prior=prior, driven=driven)


def _scores(value: float) -> np.ndarray:
    return np.full(len(ARKIT_NAMES), value, np.float32)


def test_scores_are_read_against_the_neutral(rig_generator):
    readings = RigReadings(arkit_rest=np.full(len(ARKIT_NAMES), 0.2))
    out = readings.named_target(rig_generator, _scores(0.6), None)
    scored = [n for n in rig_generator.prior if n in ARKIT_NAMES and n not in rig_generator.driven]
    assert sorted(out) == sorted(scored) and scored
    # (0.6 - 0.2) / (1 - 0.2): halfway from the neutral's reading to the top
    assert np.allclose(list(out.values()), 0.5, atol=1e-6)
    # below the neutral's reading is the neutral: 0, never negative
    assert all(v == 0.0 for v in readings.named_target(rig_generator, _scores(0.1), None).values())
    # the gaze-driven eyeLook shapes are not read from the scores
    assert not set(rig_generator.driven) & set(out)


def test_no_neutral_reading_takes_the_scores_as_they_are(rig_generator):
    out = RigReadings().named_target(rig_generator, _scores(0.3), None)
    assert np.allclose(list(out.values()), 0.3, atol=1e-6)


def test_a_frame_without_scores_reads_only_the_gaze(rig_generator):
    readings = RigReadings(gaze_rest=np.zeros((2, 2)))
    gaze = np.array([[0.2, 0.0], [0.2, 0.0]])
    nan_scores = _scores(np.nan)
    out = readings.named_target(rig_generator, nan_scores, gaze)
    assert out == eye_look(gaze, np.zeros((2, 2)))


def test_a_model_without_a_rig_reads_nothing():
    face = load_canonical_face()
    gen = AutoGenerator(initial_model(face.vertices, face.faces))
    assert RigReadings().named_target(gen, _scores(0.5), None) is None
    assert RigReadings().named_target(None, _scores(0.5), None) is None


def test_calibrated_eyes_give_the_gaze_and_rest():
    eyes = synthetic_eyes()
    pose = np.tile(np.eye(4), (3, 1, 1))
    pose[:, :3, 3] = [[0, 0, -50], [3, 1, -55], [-2, 0, -60]]  # the face in front of the camera
    at_camera = direction_angles(toward_camera(pose, np.broadcast_to(eyes.centres, (3, 2, 3))))
    readings = RigReadings()
    assert readings.gaze(np.zeros((10, 3)), None) is None  # before calibration
    readings.calibrate_eyes(iris_points_for_gaze(eyes, at_camera), pose)
    assert np.abs(readings.eyes.centres - eyes.centres).max() < EXACT_CM
    assert np.abs(readings.gaze_rest - np.median(at_camera, axis=0)).max() < EXACT_RAD
    look = np.array([[[0.3, -0.1], [0.25, -0.1]]])
    got = readings.gaze(iris_points_for_gaze(eyes, look)[0], None)
    assert np.abs(got - look[0]).max() < EXACT_RAD


def test_a_closing_eye_keeps_its_open_gaze():
    eyes = synthetic_eyes()
    readings = RigReadings(eyes=eyes)
    open_look = np.array([[0.2, 0.1], [0.2, 0.1]])
    down = np.array([[0.2, -0.4], [0.2, -0.4]])  # the iris follows a closing lid down
    scores = _scores(0.0)
    readings.gaze(iris_points_for_gaze(eyes, open_look[None])[0], scores)
    blink_left = scores.copy()
    blink_left[ARKIT_NAMES.index("eyeBlinkLeft")] = BLINK_GATE + 0.1
    got = readings.gaze(iris_points_for_gaze(eyes, down[None])[0], blink_left)
    # eye 0 (the subject's left, eyeBlinkLeft) held where it was open; eye 1 follows the iris
    assert np.abs(got[0] - open_look[0]).max() < EXACT_RAD
    assert np.abs(got[1] - down[1]).max() < EXACT_RAD


def test_calibration_ignores_frames_without_an_iris():
    readings = RigReadings()
    readings.calibrate_eyes(np.full((2, 10, 3), np.nan), np.repeat(np.eye(4)[None], 2, axis=0))
    assert readings.eyes is None and readings.gaze_rest is None
    readings.calibrate_scores(np.full((2, len(ARKIT_NAMES)), np.nan))
    assert readings.arkit_rest is None
    readings.calibrate_scores(np.stack([_scores(0.1), _scores(0.3), _scores(np.nan)]))
    assert np.allclose(readings.arkit_rest, 0.2, atol=1e-6)


def test_readings_validate(rig_generator):
    readings = RigReadings(eyes=synthetic_eyes())
    with pytest.raises(ValueError, match=r"arkit: expected shape \(52\), got \(51,\)"):
        readings.named_target(rig_generator, np.zeros(51), None)
    with pytest.raises(ValueError, match=r"arkit: expected shape \(52\)"):
        readings.gaze(np.zeros((10, 3)), np.zeros((2, 52)))
    with pytest.raises(ValueError, match=r"gaze: expected shape \(2, 2\), got \(4,\)"):
        readings.named_target(rig_generator, None, np.zeros(4))
    with pytest.raises(ValueError, match=r"iris: expected"):
        readings.gaze(np.zeros((9, 3)), None)
