"""Export: GLB (validated by the Khronos glTF-Validator, re-imported with pygltflib), CSV, OBJ."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from facemorph.blendshapes import BlendshapeModel
from facemorph.cli import main
from facemorph.export import read_glb, write_csv, write_glb, write_obj_shapes
from facemorph.export.animation import hold_gaps
from facemorph.meshio import read_obj
from facemorph.session import Session
from facemorph.synthetic import expression_fields

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / "tools" / "gltf_validate.mjs"


def _session() -> Session:
    from facemorph.canonical import load_canonical_face

    face = load_canonical_face()
    fields = expression_fields()
    names = ["jaw_open", "smile_left", "brow_raise"]
    model = BlendshapeModel(neutral=face.vertices, faces=face.faces, group_weights=np.ones((1, 468)),
                            group_names=["face"], deltas=np.stack([fields[n] for n in names]), names=names,
                            shape_group=np.zeros(3, np.int64))
    t = 40
    rng = np.random.default_rng(0)
    weights = rng.uniform(0, 1, (t, 3)).astype(np.float32)
    found = np.ones(t, bool)
    found[10:13] = False
    weights[~found] = np.nan
    pose = np.tile(np.eye(4), (t, 1, 1))
    pose[:, :3, 3] = [0, 0, -50]
    angles = np.linspace(0, 0.3, t)
    c, sn = np.cos(angles), np.sin(angles)
    pose[:, 0, 0], pose[:, 0, 2], pose[:, 2, 0], pose[:, 2, 2] = c, sn, -sn, c  # a yaw turn
    pose[~found] = np.nan
    return Session(model=model, timestamps=np.arange(t) / 30.0, found=found, weights=weights, pose=pose,
                   rms_mm=np.zeros(t), max_mm=np.zeros(t), sse_cm2=np.zeros(t), group_rms_mm=np.zeros((t, 1)))


def validate(path: Path) -> dict:
    if shutil.which("node") is None or not (ROOT / "tools" / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the glTF validator is not installed: run `make setup` (npm install in tools/)")
    out = subprocess.run(["node", str(VALIDATOR), str(path)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_glb_validates_and_round_trips(tmp_path):
    s = _session()
    path = write_glb(tmp_path / "take.glb", s.model, s.weights, s.timestamps, s.pose)
    report = validate(path)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    back = read_glb(path)
    assert np.allclose(back["neutral"], s.model.neutral, atol=1e-5)  # float32 metres -> cm
    assert np.allclose(back["deltas"], s.model.effective_deltas(), atol=1e-5)
    assert np.array_equal(back["faces"], s.model.faces)
    assert back["names"].tolist() == s.model.names
    assert np.allclose(back["times"], s.timestamps, atol=1e-6)
    w = back["weights"]
    assert w.min() >= 0 and w.max() <= 1
    ok = s.found
    assert np.allclose(w[ok], s.weights[ok], atol=1e-6)
    assert np.allclose(w[10:13], w[9])  # gaps hold the last frame, never zero
    assert np.allclose(back["translation"][ok], s.pose[ok, :3, 3], atol=1e-4)
    from scipy.spatial.transform import Rotation

    assert np.allclose(Rotation.from_quat(back["rotation"][ok]).as_matrix(), s.pose[ok, :3, :3], atol=1e-5)


def test_overdriven_weights_reach_the_glb_and_csv_and_clamp_in_the_arkit_stream(tmp_path):
    from dataclasses import replace

    from facemorph.export.livelink import HEADER, write_livelink_csv

    s = _session()
    weights = s.weights.copy()
    weights[:, 0] *= 2.5  # a take that goes past the learning take's extreme (the fit's overdrive)
    with pytest.raises(ValueError, match=r"weights: expected values in \[0, 1\]"):
        replace(s, weights=weights)  # a session without an overdrive stays in the box
    over = replace(s, weights=weights, settings={"overdrive": 3.0})
    with pytest.raises(ValueError, match=r"weights: expected values in \[0, 3\]"):
        replace(over, weights=weights * 2)
    path = write_glb(tmp_path / "over.glb", over.model, over.weights, over.timestamps, over.pose)
    report = validate(path)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    back = read_glb(path)["weights"]
    ok = over.found
    assert back.max() > 1.5 and np.allclose(back[ok], weights[ok], atol=1e-6)
    rows = list(csv.reader(write_csv(tmp_path / "over.csv", over).open()))
    assert max(float(r[2]) for r in rows[1:]) == pytest.approx(float(np.nanmax(weights[:, 0])), abs=1e-5)
    # the ARKit channels are in [0, 1]: Live Link clamps
    names = ["jawOpen", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L", "browInnerUp_R", "mouthSmile_L",
             "mouthSmile_R", "mouthFunnel", "mouthPucker", "cheekPuff_L", "cheekPuff_R", "noseSneer_L"]
    k = len(names)
    named = np.tile(np.linspace(0.05, 0.6, k, dtype=np.float32), (s.n_frames, 1))
    named[:, 0] = 2.5
    named[~s.found] = np.nan
    rig = replace(over, model=replace(s.model, deltas=np.zeros((k, 468, 3)), names=names,
                                      shape_group=np.zeros(k, np.int64)), weights=named)
    live = list(csv.reader(write_livelink_csv(tmp_path / "ll.csv", rig, fps=30).open()))
    jaw = [float(r[HEADER.index("JawOpen")]) for r in live[1:]]
    assert max(jaw) == pytest.approx(1.0) and min(jaw) >= 0


def test_a_glb_over_the_formats_4_gib_is_refused_and_nothing_is_written(tmp_path, monkeypatch):
    from facemorph.export import gltf

    s = _session()
    monkeypatch.setattr(gltf, "GLB_MAX_BYTES", 10_000)  # this rig's GLB is larger
    with pytest.raises(ValueError, match="4 GiB"):
        write_glb(tmp_path / "big.glb", s.model)
    assert list(tmp_path.iterdir()) == []  # no GLB, no temporary file left


def test_a_glb_whose_json_outgrows_its_room_moves_the_binary_chunk_and_stays_valid(tmp_path, monkeypatch,
                                                                                   caplog):
    """The binary chunk is written in place after room for the JSON; JSON longer than the room
    foreseen moves it along, and the file is the same GLB (valid, the same arrays)."""
    from facemorph.export import gltf

    s = _session()
    with caplog.at_level("WARNING", logger="facemorph.export.gltf"):
        roomy = write_glb(tmp_path / "roomy.glb", s.model, s.weights, s.timestamps, s.pose)
    assert not caplog.records  # the room foreseen was enough
    monkeypatch.setattr(gltf, "JSON_ROOM_BASE", 0)
    monkeypatch.setattr(gltf, "JSON_ROOM_PER_SHAPE", 0)
    with caplog.at_level("WARNING", logger="facemorph.export.gltf"):
        tight = write_glb(tmp_path / "tight.glb", s.model, s.weights, s.timestamps, s.pose)
    assert "moving the" in caplog.text
    report = validate(tight)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    a, b = read_glb(roomy), read_glb(tight)
    for key in ("neutral", "deltas", "faces", "normals", "weights", "rotation", "translation"):
        np.testing.assert_array_equal(a[key], b[key])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["roomy.glb", "tight.glb"]


def test_a_glb_split_at_uv_seams_gathers_each_shape_and_shades_smoothly_across_them(tmp_path):
    from facemorph.export.material import textured
    from facemorph.render import vertex_normals
    from facemorph.texture import split_at_seams

    model = _session().model
    corner = model.neutral[model.faces][:, :, :2] / 20 + 0.5  # a planar projection as UVs
    left = model.neutral[model.faces][:, :, 0].mean(axis=1) < 0
    corner[left] *= 0.5  # the left half on its own island: a seam down the middle
    source, faces, uv = split_at_seams(model.faces, corner)
    assert len(source) > model.n_vertices  # the seam's vertices twice
    image = np.full((8, 8, 3), 200, np.uint8)
    path = write_glb(tmp_path / "seams.glb", model, material=textured(image, uv), seam_split=(source, faces))
    report = validate(path)
    assert report["numErrors"] == 0, report["messages"]
    back = read_glb(path)
    assert np.array_equal(back["faces"], faces)
    assert np.allclose(back["neutral"], model.neutral[source], atol=1e-5)
    assert np.allclose(back["deltas"], model.effective_deltas()[:, source], atol=1e-5)
    assert np.allclose(back["texcoords"], uv, atol=1e-6)
    # the model's normals, not the split mesh's: both copies of a seam vertex shade alike
    assert np.allclose(back["normals"], vertex_normals(model.neutral, model.faces)[source], atol=1e-6)
    with pytest.raises(ValueError, match="seam_split: expected source"):
        write_glb(tmp_path / "x.glb", model, seam_split=(source + model.n_vertices, faces))
    with pytest.raises(ValueError, match="seam_split faces"):
        write_glb(tmp_path / "x.glb", model, seam_split=(source, faces + len(source)))
    with pytest.raises(ValueError, match=r"material\.texcoords"):
        write_glb(tmp_path / "x.glb", model, material=textured(image, uv))
    assert not (tmp_path / "x.glb").exists()


def test_gltf_json_validates_and_reads_back(tmp_path):
    s = _session()
    path = write_glb(tmp_path / "take.gltf", s.model, s.weights, s.timestamps, s.pose)
    assert path.read_text().lstrip().startswith("{")
    report = validate(path)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    assert np.allclose(read_glb(path)["weights"][s.found], s.weights[s.found], atol=1e-6)


def test_shapes_only_glb_validates(tmp_path):
    s = _session()
    report = validate(write_glb(tmp_path / "shapes.glb", s.model))
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]


def test_csv_columns_and_rows(tmp_path):
    s = _session()
    rows = list(csv.reader(write_csv(tmp_path / "take.csv", s).open()))
    assert rows[0][:2] == ["time_s", "face_found"] and rows[0][2:5] == s.model.names
    assert rows[0][-6:] == ["head_rx_deg", "head_ry_deg", "head_rz_deg", "head_tx_cm", "head_ty_cm", "head_tz_cm"]
    assert len(rows) == 1 + s.n_frames
    assert rows[11][1] == "0" and rows[11][2:5] == rows[10][2:5]  # a gap holds the weights
    assert float(rows[1][-1]) == pytest.approx(-50.0)


def test_obj_shapes_keep_vertex_order(tmp_path):
    s = _session()
    paths = write_obj_shapes(tmp_path / "obj", s.model)
    assert [p.name for p in paths] == ["neutral.obj", "jaw_open.obj", "smile_left.obj", "brow_raise.obj"]
    v, f = read_obj(paths[1])
    assert np.allclose(v, s.model.neutral + s.model.effective_deltas()[0], atol=1e-5)
    assert np.array_equal(f, s.model.faces)


def test_hold_gaps():
    x = np.array([[np.nan], [1.0], [np.nan], [np.nan], [2.0]])
    assert hold_gaps(x).ravel().tolist() == [1.0, 1.0, 1.0, 1.0, 2.0]


def test_cli_export(tmp_path, capsys):
    s = _session()
    s.save(tmp_path / "s.npz")
    assert main(["export", str(tmp_path / "s.npz"), "-o", str(tmp_path / "a.glb"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 40
    assert validate(tmp_path / "a.glb")["numErrors"] == 0
    assert main(["export", str(tmp_path / "s.npz"), "-o", str(tmp_path / "a.csv")]) == 0
    assert main(["export", str(tmp_path / "s.npz"), "-o", str(tmp_path / "objs"), "--format", "obj"]) == 0
    assert len(list((tmp_path / "objs").glob("*.obj"))) == 4
    assert main(["export", str(tmp_path / "s.npz"), "-o", str(tmp_path / "a.fbx")]) == 2


def test_vmc_stream_loopback_receives_every_frame_in_order():
    """A loopback receiver sees each frame's bundle: every shape value, Apply, then the head."""
    import threading

    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    from facemorph.export.vmc import VmcStreamer, parse_vmc_url

    got: list[tuple] = []
    lock = threading.Lock()

    def handler(address, *args):
        with lock:
            got.append((address, *args))

    disp = Dispatcher()
    disp.set_default_handler(handler)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    s = _session()
    streamer = VmcStreamer(f"vmc://127.0.0.1:{port}")
    frames = [i for i in range(s.n_frames) if s.found[i]]
    import time

    for i in frames:
        streamer.send(s.model.names, s.weights[i], s.pose[i])
        time.sleep(0.002)
    streamer.close()
    deadline = time.monotonic() + 60
    per_frame = len(s.model.names) + 2
    while time.monotonic() < deadline and len(got) < per_frame * len(frames):
        time.sleep(0.02)
    server.shutdown()
    assert streamer.dropped == 0 and len(got) == per_frame * len(frames)
    for n, i in enumerate(frames):
        chunk = got[n * per_frame : (n + 1) * per_frame]
        assert [c[0] for c in chunk[:3]] == ["/VMC/Ext/Blend/Val"] * 3
        assert [c[1] for c in chunk[:3]] == s.model.names
        assert np.allclose([c[2] for c in chunk[:3]], s.weights[i], atol=1e-6)  # in order, frame by frame
        assert chunk[3][0] == "/VMC/Ext/Blend/Apply" and chunk[4][:2] == ("/VMC/Ext/Bone/Pos", "Head")
        assert chunk[4][4] == pytest.approx(-0.5)  # z in metres
    assert parse_vmc_url("vmc://10.0.0.2:4000") == ("10.0.0.2", 4000)
    with pytest.raises(ValueError, match="vmc://"):
        parse_vmc_url("http://x:1")


def test_livelink_csv_has_epics_63_columns_and_matches_names(tmp_path):
    from facemorph.export.livelink import ARKIT_52, HEADER, write_livelink_csv
    from facemorph.names import name_key

    assert len(HEADER) == 63 and len(ARKIT_52) == 52
    assert name_key("eyeBlink_L") == name_key("EyeBlinkLeft") == name_key("eyeblink_left") == "eyeblinkleft"
    s = _session()
    with pytest.raises(ValueError, match="ARKit"):
        write_livelink_csv(tmp_path / "no.csv", s)
    # an ARKit rig as ICT names its shapes: _L/_R suffixes, browInnerUp split in two
    names = ["jawOpen", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L", "browInnerUp_R", "mouthSmile_L",
             "mouthSmile_R", "mouthFunnel", "mouthPucker", "cheekPuff_L", "cheekPuff_R", "noseSneer_L"]
    k = len(names)
    from dataclasses import replace

    model = replace(s.model, deltas=np.zeros((k, 468, 3)), names=names, shape_group=np.zeros(k, np.int64))
    weights = np.tile(np.linspace(0.05, 0.6, k, dtype=np.float32), (s.n_frames, 1))
    weights[~s.found] = np.nan
    arkit = replace(s, model=model, weights=weights)
    rows = list(csv.reader(write_livelink_csv(tmp_path / "ll.csv", arkit, fps=30).open()))
    assert tuple(rows[0]) == HEADER and all(len(r) == 63 for r in rows)
    col = {n: i for i, n in enumerate(HEADER)}
    assert float(rows[1][col["JawOpen"]]) == pytest.approx(weights[0, 0], abs=1e-6)
    assert float(rows[1][col["EyeBlinkRight"]]) == pytest.approx(weights[0, 2], abs=1e-6)
    assert float(rows[1][col["BrowInnerUp"]]) == pytest.approx(weights[0, 3:5].mean(), abs=1e-6)
    assert float(rows[1][col["TongueOut"]]) == 0.0
    assert rows[2][0] == "00:00:00:01.000"


def test_usd_round_trip_through_usdskel(tmp_path):
    from pxr import Usd, UsdSkel

    from facemorph.export.usd import write_usd

    s = _session()
    path = write_usd(tmp_path / "take.usda", s, fps=30.0)
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath("/Face"))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Face/Skeleton")))
    anim_query = skel_query.GetAnimQuery()
    assert list(anim_query.GetBlendShapeOrder()) == s.model.names
    for i in (0, 5, 11, 30):
        got = np.array(anim_query.ComputeBlendShapeWeights(i))
        want = s.weights[i] if s.found[i] else s.weights[9]  # gaps hold
        assert np.allclose(got, want, atol=1e-6)
    binding = cache.ComputeSkelBinding(root, UsdSkel.Skeleton(stage.GetPrimAtPath("/Face/Skeleton")),
                                       Usd.PrimDefaultPredicate)
    assert len(binding.GetSkinningTargets()) == 1


def _gazing_session() -> Session:
    """The test session with known gaze: the left eye sweeps in yaw, the right in pitch; a gap."""
    from dataclasses import replace

    s = _session()
    t = s.n_frames
    gaze = np.zeros((t, 2, 2), np.float32)
    gaze[:, 0, 0] = np.linspace(-0.3, 0.3, t)
    gaze[:, 1, 1] = np.linspace(0.2, -0.2, t)
    gaze[~s.found] = np.nan
    return replace(s, gaze=gaze, eye_centres=np.array([[3.1, 0.6, -0.2], [-3.1, 0.6, -0.2]]))


def test_glb_eye_nodes_validate_and_carry_the_gaze(tmp_path):
    from scipy.spatial.transform import Rotation

    from facemorph.export import write_session_glb
    from facemorph.gaze import gaze_rotation

    s = _gazing_session()
    path = write_session_glb(tmp_path / "eyes.glb", s)
    report = validate(path)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    back = read_glb(path)
    assert back["eye_rotation"].shape == (2, s.n_frames, 4)
    assert np.allclose(back["eye_centres"], s.eye_centres, atol=1e-5)
    ok = s.found
    for e in range(2):
        want = gaze_rotation(s.gaze[ok, e, 0], s.gaze[ok, e, 1])
        assert np.allclose(Rotation.from_quat(back["eye_rotation"][e][ok]).as_matrix(), want, atol=1e-5)
    held = Rotation.from_quat(back["eye_rotation"][0][10:13]).as_matrix()
    assert np.allclose(held, Rotation.from_quat(back["eye_rotation"][0][9]).as_matrix(), atol=1e-6)
    # no gaze: no eye nodes
    assert "eye_rotation" not in read_glb(write_session_glb(tmp_path / "plain.glb", _session()))


def test_csv_and_livelink_carry_the_gaze(tmp_path):
    from dataclasses import replace

    from facemorph.export.csv import GAZE_COLUMNS
    from facemorph.export.livelink import HEADER, write_livelink_csv

    s = _gazing_session()
    rows = list(csv.reader(write_csv(tmp_path / "g.csv", s).open()))
    assert tuple(rows[0][-4:]) == GAZE_COLUMNS
    assert float(rows[1][-4]) == pytest.approx(s.gaze[0, 0, 0], abs=1e-4)
    assert float(rows[1][-1]) == pytest.approx(s.gaze[0, 1, 1], abs=1e-4)
    names = ["jawOpen", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L", "browInnerUp_R", "mouthSmile_L",
             "mouthSmile_R", "mouthFunnel", "mouthPucker", "cheekPuff_L", "cheekPuff_R", "noseSneer_L"]
    model = replace(s.model, deltas=np.zeros((len(names), 468, 3)), names=names,
                    shape_group=np.zeros(len(names), np.int64))
    w = np.zeros((s.n_frames, len(names)), np.float32)
    w[~s.found] = np.nan
    ll = list(csv.reader(write_livelink_csv(tmp_path / "ll.csv", replace(s, model=model, weights=w)).open()))
    col = {n: i for i, n in enumerate(HEADER)}
    assert float(ll[5][col["LeftEyeYaw"]]) == pytest.approx(s.gaze[4, 0, 0], abs=1e-5)
    assert float(ll[5][col["RightEyePitch"]]) == pytest.approx(s.gaze[4, 1, 1], abs=1e-5)
    assert float(ll[5][col["LeftEyeRoll"]]) == 0.0
    assert float(ll[12][col["LeftEyeYaw"]]) == pytest.approx(s.gaze[9, 0, 0], abs=1e-5)  # a gap holds


def test_vmc_bundle_has_eye_bones():
    from facemorph.export.vmc import frame_bundle
    from facemorph.gaze import gaze_rotation

    centres = np.array([[3.1, 0.6, -0.2], [-3.1, 0.6, -0.2]])
    gaze = np.array([[0.2, -0.1], [0.15, 0.05]])
    dgram = frame_bundle(["a"], np.array([0.5]), np.eye(4), gaze, centres)
    from pythonosc.osc_bundle import OscBundle
    from scipy.spatial.transform import Rotation

    msgs = [m for m in OscBundle(dgram.dgram)]
    bones = {m.params[0]: m.params[1:] for m in msgs if m.address == "/VMC/Ext/Bone/Pos"}
    assert set(bones) == {"Head", "LeftEye", "RightEye"}
    assert np.allclose(bones["LeftEye"][:3], centres[0] * 0.01, atol=1e-6)
    got = Rotation.from_quat(bones["RightEye"][3:]).as_matrix()
    assert np.allclose(got, gaze_rotation(gaze[1, 0], gaze[1, 1]), atol=1e-6)


def test_every_face_has_a_real_material(tmp_path):
    """Not glTF's default (fully metallic, black without an environment map): a non-metallic skin in
    GLB and USD, and a texture with its coordinates when one is given."""
    from pxr import Usd, UsdShade

    from facemorph.export.material import Material, projected_texture, skin_material
    from facemorph.export.usd import write_usd

    s = _session()
    back = read_glb(write_glb(tmp_path / "plain.glb", s.model, s.weights, s.timestamps, s.pose))
    mat = back["material"]
    assert mat["metallic"] == 0.0 and 0.3 <= mat["roughness"] <= 0.9 and not mat["textured"]
    r, g, b, a = mat["base_colour"]
    assert r > g > b > 0.1 and a == 1.0  # a warm skin tone, linear RGB
    assert validate(tmp_path / "plain.glb")["numErrors"] == 0
    # a texture: a gradient image projected onto the face's x, y
    image = np.zeros((200, 300, 3), np.uint8)
    image[..., 0] = np.linspace(0, 255, 300, dtype=np.uint8)[None]
    image[..., 1] = np.linspace(0, 255, 200, dtype=np.uint8)[:, None]
    v = s.model.neutral
    px = np.c_[150 + 10 * v[:, 0], 100 - 10 * v[:, 1]]  # 10 px per cm, y down
    material = projected_texture(image, px)
    path = write_glb(tmp_path / "textured.glb", s.model, s.weights, s.timestamps, s.pose, material=material)
    report = validate(path)
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
    back = read_glb(path)
    assert back["material"]["textured"] and back["material"]["base_colour"] == [1.0, 1.0, 1.0, 1.0]
    assert np.allclose(back["texcoords"], material.texcoords, atol=1e-6)
    assert np.array_equal(back["texture"], material.texture)  # PNG: lossless
    # the texture coordinates point at the image where each vertex was projected
    tex = back["texture"]
    h, w = tex.shape[:2]
    u, vv = back["texcoords"][:, 0] * (w - 1), back["texcoords"][:, 1] * (h - 1)
    x0 = px[:, 0].min() - 0.08 * np.ptp(px[:, 0])
    want_r = np.interp(px[:, 0], [0, 299], [0, 255])
    assert np.abs(tex[vv.round().astype(int), u.round().astype(int), 0] - want_r).max() < 6, x0
    # USD: a UsdPreviewSurface, the texture beside the file, st flipped to USD's convention
    usd = write_usd(tmp_path / "take.usda", s, fps=30.0, material=material)
    stage = Usd.Stage.Open(str(usd))
    bound, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Face/Mesh")).ComputeBoundMaterial()
    surface = UsdShade.Shader(stage.GetPrimAtPath(f"{bound.GetPath()}/surface"))
    assert surface.GetInput("metallic").Get() == 0.0
    assert (tmp_path / "take_texture.png").exists()
    plain = write_usd(tmp_path / "plain.usda", s, fps=30.0)
    stage = Usd.Stage.Open(str(plain))
    bound, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Face/Mesh")).ComputeBoundMaterial()
    colour = UsdShade.Shader(stage.GetPrimAtPath(f"{bound.GetPath()}/surface")).GetInput("diffuseColor").Get()
    assert np.allclose(tuple(colour), skin_material().base_colour, atol=1e-6)
    with pytest.raises(ValueError, match="texture, texcoords"):
        Material(texture=image)
    with pytest.raises(ValueError, match="roughness"):
        Material(roughness=2.0)
    with pytest.raises(ValueError, match=r"material\.texcoords"):
        write_glb(tmp_path / "bad.glb", s.model, material=projected_texture(image, px[:100]))


def test_export_fps_resamples_and_keeps_the_duration(tmp_path):
    from facemorph.export.animation import resampled_session

    s = _session()  # 40 frames at 30 fps: 1.3 s
    path = s.save(tmp_path / "s.npz")
    assert main(["export", str(path), "-o", str(tmp_path / "new" / "deep" / "t.csv"), "--fps", "10"]) == 0
    rows = list(csv.reader((tmp_path / "new" / "deep" / "t.csv").open()))[1:]
    times = np.array([float(r[0]) for r in rows])
    assert len(rows) == 14 and np.allclose(np.diff(times), 0.1) and times[-1] == pytest.approx(1.3)
    assert main(["export", str(path), "-o", str(tmp_path / "t.glb"), "--fps", "10"]) == 0
    back = read_glb(tmp_path / "t.glb")
    assert len(back["times"]) == 14 and back["times"][-1] == pytest.approx(1.3, abs=1e-5)  # not stretched 3x
    r = resampled_session(s, 10.0)
    # weights at t = 0.1 s (frame 3 of the original, exactly on a sample) and halfway between frames
    assert np.allclose(r.weights[1], s.weights[3], atol=1e-6)
    r60 = resampled_session(s, 60.0)
    assert np.allclose(r60.weights[1], (s.weights[0] + s.weights[1]) / 2, atol=1e-5)
    # rotations by slerp: the yaw halfway between two frames is halfway
    from scipy.spatial.transform import Rotation

    yaw = Rotation.from_matrix(r60.pose[1, :3, :3]).as_euler("YXZ")[0]
    want = np.mean([Rotation.from_matrix(s.pose[i, :3, :3]).as_euler("YXZ")[0] for i in (0, 1)])
    assert yaw == pytest.approx(want, abs=1e-6)
    assert not r.found[4] and r.found[5]  # t = 0.4 s is nearest the gap's frame 12, 0.5 s frame 15
    assert main(["export", str(path), "-o", str(tmp_path / "x.csv"), "--fps", "0"]) == 2


THREE_CHECK = ROOT / "tools" / "three_check.mjs"


def three_js(path: Path, times: list[float]) -> dict:
    """What three.js (GLTFLoader, AnimationMixer) shows of a GLB in headless Chromium."""
    if not (ROOT / "tools" / "node_modules" / "three").is_dir() or shutil.which("chromium") is None:
        pytest.fail("three.js or Chromium is not installed: run `make setup` (npm install in tools/, apt chromium)")
    out = subprocess.run(["node", str(THREE_CHECK), str(path), ",".join(f"{t:.6f}" for t in times)],
                         capture_output=True, text=True, timeout=180)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert out.returncode == 0 and "error" not in result, (result, out.stderr[-2000:])
    return result


def test_three_js_plays_the_glb_and_the_face_is_not_black(tmp_path):
    """As the README says three.js works: in a real browser the names match, the morph influences at
    keyframes are the file's weights, and the face renders lit (glTF's default metallic material,
    shown for contrast, renders black under the same lights)."""
    import pygltflib

    from facemorph.export.animation import weight_track

    s = _session()
    path = write_glb(tmp_path / "take.glb", s.model, s.weights, s.timestamps, s.pose)
    frames = [0, 3, 11, 20, 39]  # 11: inside the gap (held)
    got = three_js(path, [float(s.timestamps[i] - s.timestamps[0]) for i in frames])
    assert got["names"] == s.model.names
    assert np.allclose(got["influences"], weight_track(s.weights)[frames], atol=1e-5)
    assert got["face"]["coverage"] > 0.02 and got["face"]["luminance"] > 60, got["face"]
    bare = pygltflib.GLTF2().load(str(path))
    bare.meshes[0].primitives[0].material = None
    bare.materials = []
    bare.save(str(tmp_path / "default_material.glb"))
    assert three_js(tmp_path / "default_material.glb", [0.0])["face"]["luminance"] < 10
