"""Gaze: analytic round trips, the sign conventions, and captures of a synthetic face whose eyes turn
by known rotations."""

from __future__ import annotations

import numpy as np
import pytest

from facemorph.capture import capture_landmarks
from facemorph.gaze import (
    EyeModel,
    calibrate_eyes,
    direction_angles,
    gaze_angles,
    gaze_rotation,
    iris_centres,
    iris_points_for_gaze,
    toward_camera,
)
from facemorph.geometry import FaceGeometry
from facemorph.synthetic import gaze_take, synthetic_eyes

#: Exact synthetic landmarks, no filter: the gaze comes back to this (degrees).
EXACT_DEG = 1e-3
#: With 0.5 px landmark noise and the One-Euro filter (saccades lag it): median and p95 (degrees).
NOISY_MEDIAN_DEG = 1.5
NOISY_P95_DEG = 5.0


def test_rotation_and_angles_round_trip():
    rng = np.random.default_rng(1)
    yaw, pitch = rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.5, 0.5, 50)
    rot = gaze_rotation(yaw, pitch)
    assert np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0)
    back = direction_angles(rot[..., :, 2])
    assert np.allclose(back, np.stack([yaw, pitch], -1), atol=1e-12)


def test_iris_points_and_gaze_angles_are_inverse():
    eyes = synthetic_eyes()
    g = np.random.default_rng(2).uniform(-0.4, 0.4, (30, 2, 2))
    assert np.abs(gaze_angles(iris_points_for_gaze(eyes, g), eyes) - g).max() < 1e-12
    one = iris_points_for_gaze(eyes, g[:1])[0]
    assert gaze_angles(one, eyes).shape == (2, 2)


def test_sign_conventions_in_the_image():
    """Yaw > 0 looks toward the subject's left (larger image x, unmirrored); pitch > 0 looks down."""
    eyes = synthetic_eyes()
    geom = FaceGeometry(640, 480)
    pose = np.eye(4)
    pose[2, 3] = -55.0
    rest = geom.project(iris_points_for_gaze(eyes, np.zeros((1, 2, 2)))[0], pose)
    left = geom.project(iris_points_for_gaze(eyes, np.array([[[0.3, 0.0], [0.3, 0.0]]]))[0], pose)
    down = geom.project(iris_points_for_gaze(eyes, np.array([[[0.0, 0.3], [0.0, 0.3]]]))[0], pose)
    assert np.all(left[:, 0] > rest[:, 0])
    assert np.all(down[:, 1] > rest[:, 1])  # image y grows downward


def test_calibration_recovers_the_eyeball_centres():
    eyes = synthetic_eyes()
    pose = np.tile(np.eye(4), (5, 1, 1))
    pose[:, :3, 3] = [[0, 0, -50], [3, 1, -55], [-2, 0, -60], [0, -2, -45], [1, 1, -52]]
    at_camera = direction_angles(toward_camera(pose, np.broadcast_to(eyes.centres, (5, 2, 3))))
    iris = iris_points_for_gaze(eyes, at_camera)
    got = calibrate_eyes(iris, pose)
    assert np.abs(got.centres - eyes.centres).max() < 1e-9
    assert np.allclose(iris_centres(iris)[:, 0], iris[:, 5])  # the left eye: rows 5-9


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"iris": np.zeros((3, 9, 3)), "pose": np.zeros((3, 4, 4))}, r"iris: expected \(\.\.\., 10, 3\)"),
    ({"iris": np.zeros((3, 10, 3)), "pose": np.zeros((2, 4, 4))}, r"pose: expected \(3, 4, 4\)"),
    ({"iris": np.full((3, 10, 3), np.nan), "pose": np.tile(np.eye(4), (3, 1, 1))}, "no frame with iris"),
    ({"iris": np.zeros((3, 10, 3)), "pose": np.tile(np.eye(4), (3, 1, 1)), "radius_cm": 0.0}, "radius_cm"),
])
def test_calibration_validates(kwargs, match):
    with pytest.raises(ValueError, match=match):
        calibrate_eyes(**kwargs)


def test_validators():
    with pytest.raises(ValueError, match="direction"):
        direction_angles(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="gaze: expected"):
        iris_points_for_gaze(synthetic_eyes(), np.zeros((4, 2)))


def test_capture_recovers_known_eye_rotations():
    take = gaze_take(seconds=6.0)
    s = capture_landmarks(zip(take.timestamps, take.landmarks, strict=True), take.image_size, filter=False)
    assert s.gaze.shape == (len(take.timestamps), 2, 2) and s.eye_centres.shape == (2, 3)
    ok = s.found
    assert ok.all()
    assert np.degrees(np.abs(s.gaze[ok] - take.gaze[ok])).max() < EXACT_DEG
    assert np.abs(s.eye_centres - take.eyes.centres).max() < 1e-6


def test_capture_gaze_with_noise_and_filter():
    take = gaze_take(seconds=10.0, noise_px=0.5, seed=3)
    s = capture_landmarks(zip(take.timestamps, take.landmarks, strict=True), take.image_size)
    err = np.degrees(np.abs(s.gaze - take.gaze))[s.found]
    assert np.median(err) < NOISY_MEDIAN_DEG and np.quantile(err, 0.95) < NOISY_P95_DEG


def test_landmarks_without_iris_give_no_gaze():
    take = gaze_take(seconds=3.0)
    s = capture_landmarks(zip(take.timestamps, take.landmarks[:, :468], strict=True), take.image_size)
    assert s.found.all() and np.isnan(s.gaze).all() and s.eye_centres is None


def test_gaze_round_trips_through_the_session(tmp_path):
    from facemorph.session import Session

    take = gaze_take(seconds=3.0)
    s = capture_landmarks(zip(take.timestamps, take.landmarks, strict=True), take.image_size, tmp_path / "s.npz")
    back = Session.load(tmp_path / "s.npz")
    assert np.array_equal(back.gaze, s.gaze, equal_nan=True)
    assert np.array_equal(back.eye_centres, s.eye_centres)
    assert isinstance(EyeModel(back.eye_centres), EyeModel)
