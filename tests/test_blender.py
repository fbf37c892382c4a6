"""Blender imports facemorph's GLB: shape keys, their animated values and the head's rotation.

Run alone with ``pytest -m blender``. Blender (bpy 5.0 from PyPI) lives in ``.venv-blender``, made by
``make setup``: it needs Python 3.11 and numpy < 2.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facemorph.export import write_glb
from facemorph.export.animation import pose_tracks, weight_track

from .test_export import _session

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PY = ROOT / ".venv-blender" / "bin" / "python"
#: The issue's bound on sampled shape-key values.
VALUE_TOL = 1e-4
#: glTF (+Y up) -> Blender (+Z up): the importer's axis change.
GLTF_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])

pytestmark = pytest.mark.blender


@pytest.mark.parametrize("overdrive", [False, True])
def test_blender_imports_shape_keys_animation_and_head(tmp_path, overdrive):
    if not BLENDER_PY.exists():
        pytest.fail("Blender is not installed: run `make setup` (it makes .venv-blender with bpy)")
    s = _session()
    if overdrive:  # a finished model's fit past weight 1: Blender's shape keys carry it, not clamp it
        from dataclasses import replace

        w = s.weights.copy()
        w[:, 0] *= 2.5
        s = replace(s, weights=w, settings={"overdrive": 3.0})
    path = write_glb(tmp_path / "take.glb", s.model, s.weights, s.timestamps, s.pose)
    frames = [0, 7, 11, 23, 39]  # 11 is inside the no-face gap: held
    # an overdriven take is read with facemorph's add-on enabled: its import hook widens the sliders
    addon = ["--addon", str(ROOT / "apps" / "blender_addon")] if overdrive else []
    out = subprocess.run([str(BLENDER_PY), str(ROOT / "tools" / "blender_check.py"), str(path), "30",
                          *map(str, frames), *addon], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(x for x in out.stdout.splitlines() if x.startswith("FACEMORPH_JSON "))
    got = json.loads(line.split(" ", 1)[1])
    assert got["names"] == s.model.names and got["meshes"] == 1
    weights = weight_track(s.weights)
    quat, _ = pose_tracks(s.pose)
    if overdrive:  # the hook widened each slider to its animated values, and nothing was clamped
        assert max(v[0] for v in got["values"]) > 1.2
        assert np.all(np.array(got["slider_max"]) >= np.nanmax(weights, axis=0) - VALUE_TOL)
    for f, values, rot in zip(frames, got["values"], got["rotations"], strict=True):
        assert np.allclose(values, weights[f], atol=VALUE_TOL), f
        want = GLTF_TO_BLENDER @ Rotation.from_quat(quat[f]).as_matrix() @ GLTF_TO_BLENDER.T
        assert np.allclose(np.array(rot), want, atol=VALUE_TOL), f


def test_blender_addon_registers_and_applies_a_received_bundle(tmp_path):
    import socket

    from facemorph.export.vmc import frame_bundle

    if not BLENDER_PY.exists():
        pytest.fail("Blender is not installed: run `make setup` (it makes .venv-blender with bpy)")
    names = ["jawOpen", "eyeBlinkLeft", "brow_raise"]  # the add-on's avatar spells one "EyeBlinkLeft"
    keys = ["jawOpen", "EyeBlinkLeft", "brow_raise"]
    values = [0.25, 0.5, 0.75]
    bundle = tmp_path / "bundle.bin"
    bundle.write_bytes(frame_bundle(names, np.array(values), np.eye(4)).dgram)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free loopback port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = subprocess.run([str(BLENDER_PY), str(ROOT / "tools" / "blender_addon_check.py"),
                          str(ROOT / "apps" / "blender_addon"), str(bundle), str(port)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(next(x for x in out.stdout.splitlines() if x.startswith("FACEMORPH_JSON ")).split(" ", 1)[1])
    assert got["applied"] == 1
    assert np.allclose([got["values"][k] for k in keys], values, atol=1e-6)  # names match without case


def test_addon_osc_parser_reads_python_osc_bundles():
    import sys

    sys.path.insert(0, str(ROOT / "apps" / "blender_addon"))
    import facemorph_vmc

    from facemorph.export.vmc import frame_bundle

    msgs = facemorph_vmc.parse_osc(frame_bundle(["a", "b"], np.array([0.1, 0.9]), np.eye(4)).dgram)
    assert [m[0] for m in msgs] == ["/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply",
                                    "/VMC/Ext/Bone/Pos"]
    assert msgs[0][1][0] == "a" and msgs[1][1][1] == pytest.approx(0.9)
    assert msgs[3][1][0] == "Head" and len(msgs[3][1]) == 8


def test_blender_opens_a_transferred_rig_with_the_targets_texture(tmp_path):
    from facemorph.export import read_glb

    from .test_scan_transfer import textured_rig

    if not BLENDER_PY.exists():
        pytest.fail("Blender is not installed: run `make setup` (it makes .venv-blender with bpy)")
    path = textured_rig(tmp_path, "obj")
    out = subprocess.run([str(BLENDER_PY), str(ROOT / "tools" / "blender_check.py"), str(path), "30"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(next(x for x in out.stdout.splitlines() if x.startswith("FACEMORPH_JSON ")).split(" ", 1)[1])
    back = read_glb(path)
    assert got["names"] == ["jaw_open", "smile_left"] and got["uv_layers"] == 1
    assert [96, 64] in got["images"]
    # Blender merges no vertices on import: the GLB's, split at the UV seam
    assert got["vertices"] == len(back["neutral"])


def test_addon_weight_range_reads_linear_and_cubic_samplers():
    import sys

    sys.path.insert(0, str(ROOT / "apps" / "blender_addon"))
    import facemorph_vmc

    # two targets, three keys, key-major as glTF stores them (the importer gives 1-tuples)
    linear = [(0.2,), (0.0,), (2.5,), (0.4,), (1.1,), (0.9,)]
    assert facemorph_vmc.weight_range(linear, 2, cubic=False) == [(0.2, 2.5), (0.0, 0.9)]
    # CUBICSPLINE: each key is in-tangents, values, out-tangents; the tangents are not weights
    cubic = [(9.0,), (9.0,), (0.5,), (1.5,), (-9.0,), (-9.0,), (9.0,), (9.0,), (2.0,), (0.1,), (-9.0,), (-9.0,)]
    assert facemorph_vmc.weight_range(cubic, 2, cubic=True) == [(0.5, 2.0), (0.1, 1.5)]
    assert facemorph_vmc.weight_range([], 2, cubic=False) == [(0.0, 0.0), (0.0, 0.0)]
