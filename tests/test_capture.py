"""The main job end to end: demo clip, capture, sessions, interruption, resume, live mode, renders."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from facemorph.capture import CaptureSettings, capture
from facemorph.cli import main
from facemorph.demo import make_demo_clip, run_demo, write_clip
from facemorph.metrics import pearson_r
from facemorph.render import DEFAULT_ERROR_SCALE_MM, MeshRenderer, error_colours, error_image
from facemorph.session import Session
from facemorph.sources import Frame, FrameSource


@pytest.fixture(scope="module")
def demo_clip(tmp_path_factory):
    clip = make_demo_clip()
    path = write_clip(tmp_path_factory.mktemp("demo") / "clip.mp4", clip)
    return path, clip


@pytest.fixture(scope="module")
def demo_session(demo_clip, tmp_path_factory):
    path, _ = demo_clip
    out = tmp_path_factory.mktemp("session") / "take.npz"
    return capture(path, out, CaptureSettings(keep_landmarks=True)), out


def _best_correlations(truth: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per field: the best single shape's correlation, and the multiple correlation R of all shapes."""
    w = np.nan_to_num(weights.astype(np.float64))
    single, multiple = [], []
    for j in range(truth.shape[1]):
        c = [np.nan_to_num(pearson_r(truth[:, j], w[:, k])) for k in range(w.shape[1])]
        single.append(max(c))
        x = np.c_[w, np.ones(len(w))]
        coef, *_ = np.linalg.lstsq(x, truth[:, j], rcond=None)
        multiple.append(pearson_r(x @ coef, truth[:, j]))
    return np.array(single), np.array(multiple)


#: The rig issue's bound: each known field of the demo is followed by its named ARKit channel.
NAMED_CHANNEL_R = 0.8
DEMO_CHANNELS = {"jaw_open": ("jawOpen",), "smile": ("mouthSmileLeft", "mouthSmileRight"),
                 "brow_raise": ("browInnerUp", "browOuterUpLeft", "browOuterUpRight"),
                 "blink": ("eyeBlinkLeft", "eyeBlinkRight")}


def test_demo_capture_finds_neutral_and_follows_the_fields(demo_clip, demo_session):
    from facemorph.blendshapes.template import load_arkit_template

    _, clip = demo_clip
    session, _ = demo_session
    assert session.found.all()
    assert len(session.neutral_frames) > 0 and session.neutral_frames.max() < 60  # from the neutral start
    names = session.model.names
    named = list(load_arkit_template().names)
    assert names[: len(named)] == named  # the personal ARKit rig, in the template's order
    correctives = names[len(named) :]
    assert all(n.startswith("corrective_") for n in correctives) and len(correctives) <= 60
    # correctives are created where the expressions are, not during the neutral start
    assert all(a >= 30 for a in session.added_at)
    for j, field in enumerate(clip.names):
        best = max(pearson_r(clip.weights[:, j], session.weights[:, names.index(c)])
                   for c in DEMO_CHANNELS[field])
        assert best >= NAMED_CHANNEL_R, (field, best)
    _, multiple = _best_correlations(clip.weights, session.weights)
    assert multiple.min() >= 0.9, multiple  # and the model as a whole follows every field
    settled = session.rms_mm[90:]
    assert np.nanmedian(settled) < 0.5  # the rig issue's bound on the fit, mm


def test_session_round_trip(demo_session, tmp_path):
    session, path = demo_session
    back = Session.load(path)
    for key, value in session.arrays().items():
        if key == "provenance":
            continue
        assert np.array_equal(back.arrays()[key], value, equal_nan=value.dtype.kind == "f"), key
    copy = back.save(tmp_path / "copy.npz")
    assert np.array_equal(Session.load(copy).weights, back.weights, equal_nan=True)


def test_session_validation(demo_session, tmp_path):
    session, path = demo_session
    np.savez(tmp_path / "future.npz", session_format=99)
    with pytest.raises(ValueError, match="newer than this facemorph"):
        Session.load(tmp_path / "future.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a facemorph session"):
        Session.load(tmp_path / "other.npz")
    arrays = session.arrays()
    arrays["weights"] = arrays["weights"][:, :1]
    np.savez(tmp_path / "edited.npz", **arrays)
    with pytest.raises(ValueError, match=r"edited.npz: weights: expected shape"):
        Session.load(tmp_path / "edited.npz")
    (tmp_path / "trunc.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"trunc\.npz"):
        Session.load(tmp_path / "trunc.npz")


def test_weights_in_bounds_and_gaps_are_nan(demo_clip, tmp_path):
    _, clip = demo_clip
    frames = [Frame(f, i / 30, i) for i, f in enumerate(clip.frames[:120])]
    for i in range(70, 80):
        frames[i] = Frame(np.zeros_like(clip.frames[0]), i / 30, i)  # no face for a third of a second
    src = FrameSource("test", 30.0, len(frames), False, iter(frames))
    session = capture(src, tmp_path / "gaps.npz")
    assert session.found.tolist() == [i < 70 or i >= 80 for i in range(120)]
    w = session.weights
    assert np.isnan(w[70:80]).all() and np.isfinite(w[80:]).all()
    # the rig's shapes in [0, 1]; generated ones up to the finished model's overdrive
    from facemorph.blendshapes.template import rig_group
    from facemorph.testing import assert_weights_valid

    rig = session.model.shape_group == rig_group(session.model)
    assert rig.any() and session.settings["overdrive"] > 1
    assert_weights_valid(w, session.model.n_shapes, upper=np.where(rig, 1.0, session.settings["overdrive"]))
    assert np.nanmax(w[:, rig]) <= 1.0 + 1e-9
    assert np.isnan(session.pose[70:80]).all()


def test_resume_continues_a_session(demo_clip, tmp_path):
    path, clip = demo_clip
    out = tmp_path / "take.npz"
    first = capture(path, out, max_frames=150)
    assert first.n_frames == 150
    resumed = capture(path, out, resume=True)
    assert resumed.n_frames == len(clip.frames)
    assert resumed.model.n_shapes >= first.model.n_shapes
    assert np.allclose(resumed.model.neutral, first.model.neutral)
    assert np.all(np.diff(resumed.timestamps) > 0)


def test_stop_event_saves_a_loadable_session(demo_clip, tmp_path):
    path, _ = demo_clip
    stop = threading.Event()
    out = tmp_path / "stopped.npz"

    def on_frame(cap, item):
        if cap.stats.frames == 100:
            stop.set()

    session = capture(path, out, stop=stop, on_frame=on_frame)
    assert 100 <= session.n_frames < 200
    assert Session.load(out).n_frames == session.n_frames
    assert session.provenance["stats"]["interrupted"] is True


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_capture_leaves_a_loadable_session(demo_clip, tmp_path, sig):
    path, clip = demo_clip
    out = tmp_path / "signalled.npz"
    proc = subprocess.Popen([sys.executable, "-m", "facemorph.cli", "capture", str(path), "-o", str(out), "--live",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the capture is under way (the neutral is set after 2 s of video), then signal
    deadline = time.monotonic() + 120
    seen = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if "neutral set" in line or not line:
            break
    time.sleep(0.5)
    proc.send_signal(sig)
    stdout, rest = proc.communicate(timeout=60)
    stderr = "".join(seen) + rest
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["interrupted"] is True
    session = Session.load(out)
    assert 0 < session.n_frames < len(clip.frames)


def test_live_mode_counts_drops_when_a_stage_is_slow(monkeypatch, demo_clip):
    _, clip = demo_clip
    import facemorph.landmarks.tracker as tracker_mod

    real_call = tracker_mod.FaceTracker.__call__

    calls = []

    def slow(self, image, timestamp=0.0):
        calls.append(timestamp)
        time.sleep(0.1)  # a 10 frames/s landmark stage against a 30 frames/s source
        return real_call(self, image, timestamp)

    monkeypatch.setattr(tracker_mod.FaceTracker, "__call__", slow)
    frames = [Frame(f, i / 30, i) for i, f in enumerate(clip.frames[:60])]
    src = FrameSource("live-test", 30.0, 60, False, iter(frames))
    session = capture(src, None, live=True)
    dropped = session.provenance["stats"]["dropped"]
    assert dropped > 20 and session.n_frames + dropped == 60
    # the slow stage saw only the frames kept, not a backlog of all 60
    assert len(calls) == session.n_frames < 40


def test_live_mode_drops_nothing_from_a_source_it_keeps_up_with(demo_clip):
    # 10 frames/s: several times the time the stages take a frame here, so a hiccup of the machine
    # (the test is about the pacing, not this machine's speed) cannot drop one
    _, clip = demo_clip
    frames = [Frame(f, i / 10, i) for i, f in enumerate(clip.frames[:30])]
    session = capture(FrameSource("live-test", 10.0, 30, False, iter(frames)), None, live=True)
    assert session.provenance["stats"]["dropped"] == 0 and session.n_frames == 30


def test_demo_writes_its_outputs(tmp_path):
    summary = run_demo(tmp_path / "demo")
    names = {p.split("/")[-1] for p in summary["wrote"]}
    assert {"clip.mp4", "session.npz", "error.png", "shapes.png"} <= names
    assert sum(n.startswith("error_") for n in names) >= 4
    assert summary["blendshapes"] > 0


def test_render_colours_match_the_error_scale():
    from facemorph.canonical import load_canonical_face
    from facemorph.render import COLOUR_MAPS, colour_bar, error_scale_mm

    assert error_scale_mm(1.0) == pytest.approx(2.0) and error_scale_mm(None) == pytest.approx(DEFAULT_ERROR_SCALE_MM)
    face = load_canonical_face()
    renderer = MeshRenderer((240, 180))
    # the subject's left half 4 mm off (beyond a 2 mm scale), the right half 0
    err = np.where(face.vertices[:, 0] > 0, 0.4, 0.0)
    img = error_image(renderer, face.vertices, face.faces, err, scale_mm=2.0, threshold_mm=1.0, colour_map="jet")
    face_img = img[:, :240]
    blue = (face_img[..., 2] > 100) & (face_img[..., 0] < 40)
    red = (face_img[..., 0] > 100) & (face_img[..., 2] < 40)
    # subject's left (+x) is on the image's right: red on the right half, blue on the left
    assert red[:, 120:].sum() > 1000 and blue[:, :120].sum() > 1000
    assert red[:, :110].sum() < 50 and blue[:, 130:].sum() < 50
    assert np.allclose(error_colours(np.array([0.0]), 2.0, "jet")[0], [0, 0, 0.5], atol=0.01)  # dark blue at 0
    assert error_colours(np.array([0.5]), 2.0, "jet")[0, 0] > 0.45  # red at and beyond the scale
    # the scale serves the data: a 0.3 mm miss is mid-scale on 0.6 mm, the bottom colour on the paper's 10 mm
    for cmap in COLOUR_MAPS:
        low = error_colours(np.array([0.0]), 1.0, cmap)[0]
        mid = np.abs(error_colours(np.array([0.03]), 0.6, cmap)[0] - low).sum()
        assert mid > 0.9 and mid > 4 * np.abs(error_colours(np.array([0.03]), 10.0, cmap)[0] - low).sum(), cmap
    bar = img[:, 240:]
    assert (bar[..., 0] > 100).any() and (bar[..., 2] > 100).any()  # the colour bar is drawn
    marked = colour_bar(300, 64, 2.0, 1.0)
    unmarked = colour_bar(300, 64, 2.0, None)
    tick = np.flatnonzero((marked[:, 2:6] < 30).all(axis=(1, 2)))  # the black threshold tick, left of the bar
    assert len(tick) and abs(tick.mean() - 150) < 4 and not (unmarked[:, 2:6] < 30).all(axis=(1, 2)).any()
    with pytest.raises(ValueError, match="scale_mm"):
        error_colours(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="colour_map"):
        error_colours(np.zeros(3), 1.0, "rainbow")


def test_cli_capture_info_fit_render(demo_clip, tmp_path, capsys):
    path, _ = demo_clip
    out = tmp_path / "cli.npz"
    assert main(["capture", str(path), "-o", str(out), "--max-frames", "120", "--json", "--keep-landmarks"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("frames", "faces_found", "blendshapes", "rms_mm_median", "rms_mm_p95", "fps", "fps_by_stage"):
        assert key in summary
    assert set(summary["fps_by_stage"]) == {"decode", "landmarks", "arkit", "geometry", "fit"}
    assert main(["capture", str(path), "-o", str(out)]) == 2  # exists: refuses without --resume/--force
    assert "exists" in capsys.readouterr().err
    assert main(["info", str(out)]) == 0
    import re

    assert re.search(r"51 ARKit shapes \+ \d+ correctives \(\d+ added", capsys.readouterr().out)
    refit = tmp_path / "refit.npz"
    assert main(["fit", str(out), str(path), "-o", str(refit), "--max-frames", "60", "--json"]) == 0
    fitted = Session.load(refit)
    captured = Session.load(out)
    assert fitted.n_frames == 60 and fitted.model.n_shapes == captured.model.n_shapes
    # the frozen model reads the same frames as its own take did (its eyes and MediaPipe's rest kept)
    assert np.nanmedian(fitted.rms_mm) < 1.5 * np.nanmedian(captured.rms_mm[:60])
    assert main(["info", str(refit)]) == 0 and f"frozen: the model of {out}" in capsys.readouterr().out
    assert main(["fit", str(out), str(path), "-o", str(refit), "--threshold", "5"]) == 2  # not a fit's flag
    assert main(["render", str(out), "-o", str(tmp_path / "r"), "--frames", "100:103"]) == 0
    assert len(list((tmp_path / "r").glob("*.png"))) == 3
    assert main(["render", str(out), "-o", str(tmp_path / "bad"), "--size", "big"]) == 2


def test_capture_settings_validation(tmp_path):
    with pytest.raises(ValueError, match="not a capture setting"):
        capture("sample:astronaut", None, thresold_mm=1.0)
    with pytest.raises(ValueError, match="no such file"):
        capture(tmp_path / "missing.mp4", None)


def test_capture_streams_vmc_to_a_loopback_receiver(demo_clip):
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    path, _ = demo_clip
    applies, names = [], set()
    disp = Dispatcher()
    disp.map("/VMC/Ext/Blend/Apply", lambda address, *a: applies.append(time.monotonic()))
    disp.map("/VMC/Ext/Blend/Val", lambda address, name, value: names.add(name))
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    session = capture(path, None, max_frames=90, stream=f"vmc://127.0.0.1:{server.server_address[1]}")
    deadline = time.monotonic() + 60  # the datagrams are in flight: wait for them, not a fixed time
    while len(applies) < session.provenance["stats"]["streamed"] and time.monotonic() < deadline:
        time.sleep(0.02)
    server.shutdown()
    streamed = session.provenance["stats"]["streamed"]
    assert streamed > 0 and len(applies) == streamed  # every frame sent after calibration arrived
    # ARKit's names, as perfect-sync avatars look them up, with the tongue from the network's score
    from facemorph.landmarks.arkit import ARKIT_NAMES

    assert set(ARKIT_NAMES[1:]) <= names  # all 52 ("_neutral" is not a shape)


def test_capture_leaves_the_callers_floating_point_state_alone():
    # the landmark thread flushes denormals (faster networks); the caller's thread must not
    tiny = np.finfo(np.float64).tiny
    capture("sample:astronaut", None)
    assert tiny / 4 > 0


def test_a_capture_speaks_arkit_everywhere(demo_clip, demo_session, tmp_path, capsys):
    """Live Link Face CSV, GLB and retargeting onto an ARKit-named rig, straight from a capture."""
    import csv

    import pygltflib

    from facemorph.export.livelink import ARKIT_52, livelink_values

    _, clip = demo_clip
    session, path = demo_session
    # Live Link Face: the rig's own fitted weights under Epic's names, the tongue from the network
    assert main(["export", str(path), "-o", str(tmp_path / "take.csv"), "--format", "livelink"]) == 0
    rows = list(csv.reader((tmp_path / "take.csv").open()))
    col = {n: i for i, n in enumerate(rows[0])}
    values = np.array([[float(r[col[n]]) for n in ARKIT_52] for r in rows[1:]])
    assert values.shape == (session.n_frames, 52)
    for field, channel in (("jaw_open", "JawOpen"), ("blink", "EyeBlinkLeft"), ("blink", "EyeBlinkRight")):
        r = pearson_r(clip.weights[:, clip.names.index(field)], values[:, ARKIT_52.index(channel)])
        assert r >= NAMED_CHANNEL_R, (channel, r)
    assert np.allclose(values[:, ARKIT_52.index("TongueOut")], np.nan_to_num(session.tongue_out), atol=1e-5)
    # GLB: the morph targets carry the rig's names
    assert main(["export", str(path), "-o", str(tmp_path / "take.glb")]) == 0
    names = pygltflib.GLTF2().load(str(tmp_path / "take.glb")).meshes[0].extras["targetNames"]
    assert names == session.model.names and "eyeBlinkLeft" in names and "jawOpen" in names
    # retarget onto a rig that spells ARKit as ICT does (eyeBlink_L, browInnerUp split in halves):
    # no correspondences, no matching; the correctives drive nothing
    from dataclasses import replace

    from facemorph.names import name_key

    model = session.model
    ict = [n[:-4] + "_L" if n.endswith("Left") else n[:-5] + "_R" if n.endswith("Right") else n
           for n in model.names if not n.startswith("corrective_")]
    split = ict.index("browInnerUp")
    ict[split:split + 1] = ["browInnerUp_L", "browInnerUp_R"]
    src = [model.names.index(n) for n in model.names if not n.startswith("corrective_")]
    deltas = model.deltas[src]
    deltas = np.concatenate([deltas[:split], deltas[split:split + 1] / 2, deltas[split:]])
    target = replace(model, deltas=deltas, names=ict, shape_group=np.zeros(len(ict), np.int64),
                     group_weights=np.ones((1, 468)), group_names=["face"])
    target.save(tmp_path / "ict_like.npz")
    capsys.readouterr()
    assert main(["retarget", str(path), "--target-model", str(tmp_path / "ict_like.npz"), "-o",
                 str(tmp_path / "r.npz"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["target_shapes"] == len(ict) and summary["nonzero"] == len(ict)
    back = Session.load(tmp_path / "r.npz")
    assert back.provenance["retarget"] == {"solved": "names"}
    assert np.allclose(livelink_values(back), livelink_values(session), atol=1e-5, equal_nan=True)
    assert name_key(back.model.names[0]) == name_key(model.names[0])
    assert np.array_equal(back.gaze, session.gaze, equal_nan=True)  # the eyes come along
    capsys.readouterr()
    assert main(["retarget", str(path), "--target-model", str(tmp_path / "ict_like.npz"), "-o",
                 str(tmp_path / "r2.npz"), "--by-name", "--auto"]) == 2
    err = capsys.readouterr().err
    assert "one way to match" in err and len(err.splitlines()) == 1


def test_export_textured_by_the_neutral_frame(demo_session, tmp_path):
    from facemorph.export import read_glb

    _, path = demo_session
    out = tmp_path / "textured.glb"
    assert main(["export", str(path), "-o", str(out), "--texture", "neutral-frame"]) == 0
    back = read_glb(out)
    tex, uv = back["texture"], back["texcoords"]
    assert back["material"]["textured"] and uv.shape == (468, 2) and (uv >= 0).all() and (uv <= 1).all()
    # the nose tip (vertex 1) samples the lit, warm skin of the photo
    h, w = tex.shape[:2]
    nose = tex[int(uv[1, 1] * (h - 1)), int(uv[1, 0] * (w - 1))].astype(int)
    assert nose.sum() > 250 and nose[0] > nose[2]  # lit, warmer than blue


def test_without_the_rig_an_estimated_neutral_is_rebased_and_a_given_one_kept(tmp_path):
    from facemorph.blendshapes import fit_sequence
    from facemorph.capture import capture_landmarks
    from facemorph.synthetic import expression_fields, landmark_stream

    def take(**kw) -> Session:
        return capture_landmarks(landmark_stream(8.0, seed=5), (640, 480),
                                 settings=CaptureSettings(rig="none", keep_landmarks=True, **kw))

    rebased, kept = take(), take(relax_neutral=False)
    assert not np.array_equal(rebased.model.neutral, kept.model.neutral)
    assert np.array_equal(rebased.neutral_frames, kept.neutral_frames)  # the same estimate, moved at the end
    # a signed fit of the take's own frames needs no weight far below 0 on the re-based neutral
    frames = rebased.metric[rebased.found].astype(np.float64)
    low = np.nanquantile(fit_sequence(rebased.model, frames, reverse=1.0).weights, 0.01, axis=0)
    assert low.min() > -0.05, low
    # a neutral from a file is the caller's: half an open jaw, which the take's frames go below
    given = kept.model.neutral + 0.5 * expression_fields()["jaw_open"]
    np.savez(tmp_path / "neutral.npz", neutral=given)
    assert np.array_equal(take(neutral=str(tmp_path / "neutral.npz")).model.neutral, given)
