"""The capture's neutral calibration stage (facemorph.neutral_stage): when it is ready, what it chooses."""

import logging

import numpy as np
import pytest

from facemorph.blendshapes.neutral import estimate_neutral
from facemorph.canonical import load_canonical_face
from facemorph.geometry import FaceGeometry
from facemorph.neutral_stage import NeutralStage, load_neutral
from facemorph.synthetic import landmark_stream
from facemorph.tolerances import LENGTH_EPS_CM

SIZE = (640, 480)


def _frames(seconds: float) -> list[tuple[float, np.ndarray]]:
    """A synthetic take's image landmarks (30 fps, a neutral first 2 s, no gaps)."""
    return list(landmark_stream(seconds, image_size=SIZE, gap_fraction=0.0))


def test_auto_waits_for_its_seconds_then_averages_the_most_neutral_frames():
    stage = NeutralStage("auto", seconds=0.5)
    assert not stage.ready(0) and stage.choose(FaceGeometry(*SIZE)) is None
    ready_at = None
    for row, (t, lm) in enumerate(_frames(1.0)):
        stage.add(row, lm, t, float(row))
        if stage.ready(row + 1):
            ready_at = row
            break
    assert ready_at == 15  # the buffered frames span 0.5 s at frame 15 (30 fps)
    lm = np.stack([lm for _, lm in _frames(1.0)[:16]]).astype(np.float64)
    choice = stage.choose(FaceGeometry(*SIZE))
    assert len(stage) == 0 and np.array_equal(choice.rows, np.arange(16))
    expected, local = estimate_neutral(FaceGeometry(*SIZE).solve_sequence(lm).metric)
    assert np.abs(choice.neutral - expected).max() < LENGTH_EPS_CM
    assert np.array_equal(choice.used, np.arange(16)[local]) and choice.of_neutral.sum() == len(local)
    assert choice.texture_ref == pytest.approx(float(np.median(choice.used)))  # the textures are the rows
    assert choice.landmarks.shape == (16, 478, 3) and np.allclose(choice.times, np.arange(16) / 30.0)


def test_a_frame_index_waits_for_that_frame_and_takes_the_nearest_with_a_face(caplog):
    stage = NeutralStage("3")
    frames = _frames(0.3)
    for row in (0, 1, 2):
        stage.add(row, frames[row][1], frames[row][0], np.nan)
        assert not stage.ready(row + 1)
    stage.add(4, frames[4][1], frames[4][0], np.nan)  # frame 3 had no face
    assert stage.ready(5)
    with caplog.at_level(logging.WARNING, logger="facemorph.neutral_stage"):
        choice = stage.choose(FaceGeometry(*SIZE))
    assert np.array_equal(choice.used, [2]) and "frame 3 has no face; using frame 2" in caplog.text
    assert np.isnan(choice.texture_ref)
    buffered = np.stack([frames[r][1] for r in (0, 1, 2, 4)]).astype(np.float64)  # solved together
    metric = FaceGeometry(*SIZE).solve_sequence(buffered).metric[2]
    assert np.abs(choice.neutral - metric).max() < LENGTH_EPS_CM


def test_a_given_neutral_is_ready_at_once_and_kept_as_given(tmp_path):
    face = load_canonical_face().vertices + 0.1
    path = tmp_path / "neutral.npz"
    np.savez(path, neutral=face)
    stage = NeutralStage(str(path))
    assert stage.ready(0) and np.array_equal(stage.fixed, face)
    t, lm = _frames(0.1)[0]
    stage.add(7, lm, t, 2.0)
    stage.add(8, lm, t + 0.1, 4.0)
    choice = stage.choose(FaceGeometry(*SIZE))
    assert np.array_equal(choice.neutral, face) and len(choice.used) == 0 and not choice.of_neutral.any()
    assert choice.texture_ref == pytest.approx(3.0)  # the median of every buffered frame's
    stage.add(9, lm, t, 1.0)
    stage.clear()
    assert len(stage) == 0 and stage.choose(FaceGeometry(*SIZE)) is None


def test_load_neutral_names_what_is_wrong(tmp_path):
    np.savez(tmp_path / "other.npz", frames=np.zeros((2, 468, 3)))
    with pytest.raises(ValueError, match="no 'neutral' array"):
        load_neutral(str(tmp_path / "other.npz"))
    np.savez(tmp_path / "short.npz", neutral=np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"neutral: expected \(468, 3\) finite cm, got \(10, 3\)"):
        NeutralStage(str(tmp_path / "short.npz"))
