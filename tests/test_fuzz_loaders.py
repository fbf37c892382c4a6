"""Property tests: every loader turns any input into a result or one clean ValueError, never a crash."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facemorph.blendshapes import BlendshapeModel
from facemorph.blendshapes.groups import load_groups_toml
from facemorph.canonical import load_canonical_face
from facemorph.files import load_npz
from facemorph.sequence import load_sequence
from facemorph.session import Session

# derandomized: CI runs the same examples every time (a found bug is fixed, not a flaky run)
FAST = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

arrays = st.one_of(
    st.builds(lambda shape, fill: np.full(shape, fill), st.lists(st.integers(0, 4), max_size=3).map(tuple),
              st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 500))),
    st.builds(lambda s: np.array(list(s)), st.text(max_size=5)),
    st.just(np.zeros((3, 468, 3))), st.just(np.zeros((2, 3), np.int64)), st.just(np.array("{}")),
)
keys = st.sampled_from(["frames", "faces", "neutral", "deltas", "names", "group_weights", "shape_group",
                        "format_version", "session_format", "timestamps", "found", "weights", "pose",
                        "rms_mm", "max_mm", "sse_cm2", "group_rms_mm", "model.neutral", "model.faces",
                        "settings", "provenance", "x"])


def _npz(tmp_path, content: dict) -> object:
    path = tmp_path / "f.npz"
    np.savez(path, **content)
    return path


@FAST
@given(content=st.dictionaries(keys, arrays, max_size=8))
def test_npz_loaders_never_crash(tmp_path, content):
    path = _npz(tmp_path, content)
    for loader in (Session.load, BlendshapeModel.load, load_sequence):
        try:
            loader(path)
        except ValueError as exc:
            assert str(exc)  # a message, naming the problem


@FAST
@given(data=st.binary(max_size=400))
def test_garbage_bytes_are_refused_cleanly(tmp_path, data):
    path = tmp_path / "g.npz"
    path.write_bytes(data)
    with pytest.raises(ValueError):
        load_npz(path)


@FAST
@given(cut=st.integers(0, 2000))
def test_truncated_archives_are_refused_cleanly(tmp_path, cut):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("frames.npy", b"\x93NUMPY" + bytes(3000))
    path = tmp_path / "t.npz"
    path.write_bytes(buf.getvalue()[:cut])
    with pytest.raises(ValueError):
        load_npz(path)


@FAST
@given(text=st.text(max_size=200))
def test_groups_toml_never_crashes(tmp_path, text):
    face = load_canonical_face()
    path = tmp_path / "g.toml"
    path.write_text(text)
    try:
        names, w = load_groups_toml(path, face.vertices, face.faces)
        assert w.shape == (len(names), 468)
    except ValueError as exc:
        assert "g.toml" in str(exc)
