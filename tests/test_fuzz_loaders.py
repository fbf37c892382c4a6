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


# --- the retargeting and studio loaders (maps, examples, correspondences, settings) -----------------

toml_values = st.one_of(st.floats(allow_nan=False, allow_infinity=False, width=32), st.integers(-3, 3),
                        st.booleans(), st.text(alphabet="abc xyz_", max_size=6))
toml_keys = st.sampled_from(["jaw", "smile", "jawOpen", "mouthSmile", "bogus", "format", "map", "pose", "source",
                             "target", "threshold_mm", "auto_generate", "policy"])


def _toml_text(tables: dict) -> str:
    from facemorph.tomlfile import toml_key, toml_string

    lines = []
    for table, body in tables.items():
        lines.append(f"[{table}]")
        for k, v in body.items():
            text = (("true" if v else "false") if isinstance(v, bool) else toml_string(v) if isinstance(v, str)
                    else repr(v))
            lines.append(f"{toml_key(k)} = {text}")
    return "\n".join(lines) + "\n"


@FAST
@given(tables=st.dictionaries(st.sampled_from(["map.jaw", "map.smile", "map.nose", "pose", "other"]),
                              st.dictionaries(toml_keys, toml_values, max_size=4), max_size=3),
       raw=st.one_of(st.none(), st.text(max_size=60)))
def test_toml_loaders_never_crash(tmp_path, tables, raw):
    from facemorph.retarget.mapping import load_map
    from facemorph.retarget.matching import load_examples
    from facemorph.studio_settings import load_settings

    path = tmp_path / "f.toml"
    path.write_text(_toml_text(tables) if raw is None else raw)
    for load in (lambda p: load_map(p, ["jaw", "smile"], ["jawOpen", "mouthSmile"]),
                 lambda p: load_examples(p, ["jaw", "smile"], ["jawOpen", "mouthSmile"]), load_settings):
        try:
            load(path)
        except ValueError as exc:
            assert str(path) in str(exc)  # names the file (and the line when it can)


@FAST
@given(rows=st.lists(st.lists(st.one_of(st.integers(-5, 500), st.floats(allow_nan=True, width=32),
                                        st.text(alphabet="x,# ", max_size=3)), max_size=5), max_size=8))
def test_pairs_csv_never_crashes(tmp_path, rows):
    from facemorph.retarget.correspondence import load_pairs_csv

    path = tmp_path / "p.csv"
    path.write_text("\n".join(",".join(str(c) for c in row) for row in rows))
    try:
        s, t = load_pairs_csv(path, 468, np.zeros((400, 3)))
        assert len(s) == len(t) >= 3 and s.min() >= 0 and t.max() < 400
    except ValueError as exc:
        assert str(path) in str(exc)


@FAST
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".obj", ".ply", ".off", ".stl"]))
def test_mesh_files_never_crash(tmp_path, data, suffix):
    from facemorph.meshio import read_mesh

    path = tmp_path / f"m{suffix}"
    path.write_bytes(data)
    try:
        v, f = read_mesh(path)
        assert v.ndim == 2 and v.shape[1] == 3 and np.isfinite(v).all()
        assert f.size == 0 or (f.min() >= 0 and f.max() < len(v))
    except ValueError as exc:
        assert str(path) in str(exc)
