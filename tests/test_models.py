"""The ONNX models: pinned, verified, and equal to the TFLite originals on a real photo."""

from __future__ import annotations

import numpy as np
import pytest

from facemorph import models
from facemorph.landmarks.networks import DetectorNet, IrisNet, LandmarkNet
from facemorph.landmarks.roi import Roi, crop

#: The issue's bound: ONNX landmarks within 0.01 px of the TFLite interpreter's.
LANDMARK_TOL_PX = 0.01


def test_models_verify():
    status = models.check_models()
    assert status and all(v == "ok" for v in status.values()), status


def test_missing_model_names_the_command(tmp_path):
    with pytest.raises(models.ModelsMissingError, match="facemorph models"):
        models.require_model("face_landmark", folder=tmp_path)


def test_unknown_model_name():
    with pytest.raises(ValueError, match="name: expected one of"):
        models.require_model("nope")


def _tflite(name: str, x_nhwc: np.ndarray) -> dict[str, np.ndarray]:
    interp_mod = pytest.importorskip("ai_edge_litert.interpreter")
    it = interp_mod.Interpreter(model_path=str(models.require_model(name, kind="tflite")))
    it.allocate_tensors()
    it.set_tensor(it.get_input_details()[0]["index"], x_nhwc.astype(np.float32))
    it.invoke()
    return {d["name"]: it.get_tensor(d["index"]) for d in it.get_output_details()}


def _input(net, image):
    net._load(image)
    return net._input.transpose(0, 2, 3, 1).copy()


def test_landmark_model_matches_tflite(fresh, astronaut):
    result = fresh(astronaut)
    roi = Roi(*result.roi)
    image = crop(astronaut, roi, 192, np.zeros((192, 192, 3), np.uint8))
    net = LandmarkNet()
    points, logit = net(image)
    ref = _tflite("face_landmark", _input(net, image))
    ref_points = ref["conv2d_20"].reshape(468, 3)
    assert np.abs(points - ref_points).max() < LANDMARK_TOL_PX
    assert abs(logit - float(ref["conv2d_30"].reshape(()))) < 1e-3


def test_detector_matches_tflite(astronaut):
    import cv2

    image = cv2.resize(astronaut, (128, 128), interpolation=cv2.INTER_AREA)
    net = DetectorNet()
    regressors, logits = net(image)
    ref = _tflite("face_detection_short_range", _input(net, image))
    # regressors are box and keypoint offsets in 128-px input pixels
    assert np.abs(regressors - ref["regressors"].reshape(-1, 16)).max() < LANDMARK_TOL_PX
    assert np.abs(logits - ref["classificators"].reshape(-1)).max() < 1e-2


def test_iris_model_matches_tflite(fresh, astronaut):
    lm = fresh(astronaut).landmarks
    eye = lm[[33, 133], :2]
    centre = eye.mean(axis=0)
    size = 2.3 * float(np.linalg.norm(eye[1] - eye[0]))
    image = crop(astronaut, Roi(float(centre[0]), float(centre[1]), size, 0.0), 64, np.zeros((64, 64, 3), np.uint8))
    net = IrisNet()
    contour, iris = net(image)
    ref = _tflite("iris_landmark", _input(net, image))
    assert np.abs(contour - ref["output_eyes_contours_and_brows"].reshape(71, 3)).max() < LANDMARK_TOL_PX
    assert np.abs(iris - ref["output_iris"].reshape(5, 3)).max() < LANDMARK_TOL_PX
    # and the iris centre lies inside the crop, near its middle: a real eye was found
    assert np.all(np.abs(iris[0, :2] - 32) < 16)


def test_network_rejects_wrong_input():
    with pytest.raises(ValueError, match=r"image: expected \(192, 192, 3\) uint8"):
        LandmarkNet()(np.zeros((100, 100, 3), np.uint8))
