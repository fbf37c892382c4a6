"""The studio: its engine (no display), its settings file, and the Open3D window under Xvfb."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from facemorph.blendshapes import BlendshapeModel
from facemorph.canonical import load_canonical_face
from facemorph.session import Session
from facemorph.studio import StudioEngine
from facemorph.studio_settings import StudioSettings, load_settings, save_settings
from facemorph.synthetic import expression_fields

#: Offset (cm) given to the subject's left half of the captured mesh: past the 1 cm end of the scale,
#: so that half must show the scale's red, the other half (no error) its dark blue.
KNOWN_ERROR_CM = 1.5


def _session(frames: int = 60) -> Session:
    face = load_canonical_face()
    fields = expression_fields()
    names = list(fields)[:3]
    model = BlendshapeModel(face.vertices, face.faces, np.ones((1, 468)), ["face"],
                            np.stack([fields[n] for n in names]), names, np.zeros(3, np.int64))
    t = np.arange(frames) / 30.0
    w = (0.5 + 0.5 * np.sin(t[:, None] * [3.0, 5.0, 7.0])).astype(np.float32)
    recon = model.evaluate(w.astype(np.float64))
    metric = recon.copy()
    metric[:, face.vertices[:, 0] > 0.5, 2] += KNOWN_ERROR_CM
    nan = np.full(frames, 0.3)
    s = Session(model, t, np.ones(frames, bool), w, np.tile(np.eye(4), (frames, 1, 1)), nan, nan, nan,
                np.zeros((frames, 1)), added_at=np.array([10, 30]), metric=metric.astype(np.float32),
                image_size=(640, 480))
    return s


def test_settings_round_trip_and_errors(tmp_path):
    path = tmp_path / "studio.toml"
    s = StudioSettings(threshold_mm=0.7, policy="paper", auto_generate=False, last_input='clip "a".mp4')
    save_settings(s, path)
    assert load_settings(path) == s
    assert load_settings(tmp_path / "missing.toml") == StudioSettings()
    bad = {"threshold_mm = 1.0\ncolour = 'red'\n": "line 2: unknown key 'colour'",
           "threshold_mm = 1.0\n\nauto_generate = 3\n": "line 3: auto_generate must be bool",
           "colour_map = 'rainbow'\n": "line 1: colour_map must be one of",
           "error_scale_mm = -1.0\n": "error_scale_mm must be >= 0",
           "threshold_mm = [\n": "TOML syntax error"}
    for text, message in bad.items():
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_settings(path)


def _wait(pred, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError("timed out")
        time.sleep(0.02)


def test_engine_plays_a_session_and_reports_errors(tmp_path):
    path = _session().save(tmp_path / "s.npz")
    seen = []
    eng = StudioEngine(str(path), realtime=False, on_snapshot=lambda: seen.append(1)).start()
    try:
        _wait(lambda: eng.latest() is not None and eng.latest().frame >= 20)
        snap = eng.latest()
        assert snap.captured.shape == (468, 3) and snap.model.shape == (468, 3)
        left = load_canonical_face().vertices[:, 0] > 0.5
        assert np.allclose(snap.error_cm[left], KNOWN_ERROR_CM, atol=1e-5) and np.allclose(snap.error_cm[~left], 0,
                                                                                            atol=1e-5)
        assert len(snap.history_mm) >= 20 and list(snap.added_t) == pytest.approx([10 / 30, 1.0])
        eng.pause()
        time.sleep(0.1)
        frozen = eng.latest().frame
        time.sleep(0.2)
        assert eng.latest().frame == frozen
        eng.step()
        _wait(lambda: eng.latest().frame != frozen)
        eng.command("rename", 0, "jaw")
        eng.play()
        _wait(lambda: eng.latest().names[0] == "jaw")
        out = eng.export(tmp_path / "x.glb")
        assert out.stat().st_size > 0
    finally:
        eng.stop()
    assert seen


def test_engine_capture_commands(tmp_path):
    """A real capture on the demo clip: threshold, automatic generation off, add a shape by hand,
    set the neutral, delete a shape."""
    from facemorph.demo import make_demo_clip, write_clip

    clip = write_clip(tmp_path / "clip.mp4", make_demo_clip())
    eng = StudioEngine(str(clip), StudioSettings(auto_generate=False), realtime=False)
    eng.start()
    try:
        _wait(lambda: eng.current_model() is not None and eng.latest() is not None and eng.latest().model is not None,
              120)
        eng.pause()
        rig = eng.current_model().n_shapes
        assert rig == 51  # the ARKit rig; generation off: no corrective appeared by itself
        eng.command("threshold", 0.5)
        eng.command("add_shape", None)  # one per correctives' group (three groups)
        eng.step()
        _wait(lambda: eng.current_model().n_shapes == rig + 3)
        assert eng._cap.settings.threshold_mm == 0.5 and eng._cap.generator.settings.threshold_mm == 0.5
        eng.command("delete", rig)
        eng.step()
        _wait(lambda: eng.current_model().n_shapes == rig + 2)
        eng.command("add_shape", 0)
        eng.command("add_shape", 0)
        eng.step()
        _wait(lambda: eng.current_model().n_shapes == rig + 4)
        eng.command("merge", rig + 2, rig + 3)  # two shapes of group 0 become one
        eng.command("merge", rig, rig + 1)  # different groups: refused, logged
        eng.step()
        _wait(lambda: eng.current_model().n_shapes == rig + 3)
        assert "+" in eng.current_model().names[rig + 2]
        eng.command("paint", 0, np.arange(10), 1.0)
        eng.step()
        _wait(lambda: np.allclose(eng.current_model().group_weights[0, :10], 1.0))
        gw = eng.current_model().group_weights
        assert np.allclose(gw[:-1].sum(axis=0), 1.0) and np.allclose(gw[-1], 1.0)  # the rig's group stays whole
        eng.command("set_neutral")
        eng.step()
        _wait(lambda: eng.current_model().n_shapes == rig)
    finally:
        eng.stop()
    assert eng.error is None


XVFB = shutil.which("xvfb-run")


@pytest.mark.skipif(XVFB is None, reason="xvfb-run is not installed (scripts/install_system_packages.sh)")
def test_studio_window_screenshot(tmp_path):
    """facemorph studio SESSION --screenshot out.png --quit-after 5 under Xvfb at 1280x800."""
    session = _session(300).save(tmp_path / "s.npz")
    shot = tmp_path / "shot.png"
    env_cfg = tmp_path / "studio.toml"
    # the paper's jet on a 0-15 mm scale: the offset half at the top colour (red), the other dark blue
    save_settings(StudioSettings(colour_map="jet", error_scale_mm=10 * KNOWN_ERROR_CM), env_cfg)
    cmd = [XVFB, "-a", "-s", "-screen 0 1280x800x24", sys.executable, "-m", "facemorph.cli", "studio", str(session),
           "--screenshot", str(shot), "--quit-after", "5", "--settings", str(env_cfg)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import cv2

    img = cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB).astype(int)
    assert img.shape == (800, 1280, 3)
    from facemorph_studio.app import BAR_W, LEFT_W, RIGHT_W

    view = img[60:740, LEFT_W + 10 : 1280 - RIGHT_W - BAR_W - 12]
    background = np.median(view.reshape(-1, 3), axis=0)
    not_bg = np.abs(view - background).sum(axis=2) > 60
    assert not_bg.mean() > 0.05  # the meshes are drawn
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    red = (r > 90) & (r > 2 * g) & (r > 2 * b)  # the left half: 1.5 cm, the top of the scale
    blue = (b > 90) & (b > 2 * r) & (b > 1.5 * g)  # the other half: no error
    assert red.mean() > 0.01 and blue.mean() > 0.01
    bar = img[40:340, 1280 - RIGHT_W - BAR_W - 4 : 1280 - RIGHT_W]
    assert ((bar[..., 0] > 150) & (bar[..., 2] < 80)).any() and ((bar[..., 2] > 100) & (bar[..., 0] < 60)).any()
    assert env_cfg.exists()  # settings persisted on exit


def test_a_view_shows_meshes_only_when_enough_of_it_differs_from_its_background():
    from facemorph.studio import view_shows_meshes

    bare = np.empty((200, 300, 3), np.uint8)
    bare[:] = (230, 225, 219)  # white as the renderer's tone mapping shows it
    assert not view_shows_meshes(bare)  # the bare background: the meshes not on screen yet
    dithered = bare.copy()
    dithered[::7, ::5] -= 15  # dithering and antialiasing stay under the delta
    assert not view_shows_meshes(dithered)
    drawn = bare.copy()
    drawn[50:110, 80:200] = (200, 40, 40)  # a mesh over 12% of the view
    assert view_shows_meshes(drawn)
    speck = bare.copy()
    speck[50:52, 80:90] = (200, 40, 40)  # 0.03%: not the meshes
    assert not view_shows_meshes(speck)
    assert not view_shows_meshes(np.zeros_like(bare))  # a view not yet cleared
    with pytest.raises(ValueError, match=r"pixels: expected an \(h, w, 3\) RGB image, got shape \(200, 300\)"):
        view_shows_meshes(bare[..., 0])


def test_error_plot_draws_the_curve_threshold_and_markers():
    from facemorph.render import error_plot_image

    t = np.arange(300) / 30.0
    img = error_plot_image(t, 0.5 + 0.2 * np.sin(t), np.array([3.0]), 1.0, (320, 200)).astype(int)
    assert img.shape == (200, 320, 3)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert ((r > 150) & (g < 90) & (b < 80)).any()  # the dashed threshold
    assert ((b > 120) & (r < 80)).any()  # the error curve
    assert ((r > 200) & (g > 100) & (g < 150) & (b < 60)).any()  # a shape-added marker
    empty = error_plot_image(np.zeros(0), np.zeros(0), np.zeros(0), 1.0)
    assert empty.shape == (200, 320, 3)
    # with the growth signal: its grey curve, and the marker on it (where it crossed), not on the RMS
    from facemorph.render import PLOT_ADDED_RGB, PLOT_SIGNAL_RGB

    signal = np.where(np.abs(t - 3.0) < 0.2, 1.6, 0.8)
    rms = np.full(len(t), 0.2)
    img = error_plot_image(t, rms, np.array([3.0]), 1.0, (320, 200), signal).astype(int)
    grey = (np.abs(img - PLOT_SIGNAL_RGB) < 25).all(axis=2)
    assert grey.sum() > 100
    rows = np.flatnonzero((np.abs(img - PLOT_ADDED_RGB) < 20).all(axis=2).any(axis=1))
    plot_h = 200 - 6 - 20
    top_of_marker_mm = (200 - 20 - rows.max()) / plot_h * 2.0  # the scale runs to 2x the threshold
    assert top_of_marker_mm > 1.0  # the marker's tip is at the signal's 1.6 mm, above the threshold
    with pytest.raises(ValueError, match=r"signal_mm: expected \(300,\) like times_s, got \(3,\)"):
        error_plot_image(t, rms, np.zeros(0), 1.0, signal_mm=np.zeros(3))


def _rig_session(frames: int = 120) -> tuple[Session, np.ndarray]:
    """A session with the ARKit rig on a person 5% larger than the canonical face, whose jawOpen is
    their own (its template motion 30% deeper) and one corrective; and the adapted template's jaw."""
    from dataclasses import replace

    from facemorph.blendshapes.template import arkit_rig

    face = load_canonical_face()
    rig, adapted = arkit_rig(face.vertices * 1.05, face.faces)
    jaw = rig.names.index("jawOpen")
    deltas = np.concatenate([rig.deltas, 0.2 * rig.deltas[jaw:jaw + 1]])
    deltas[jaw] *= 1.3
    model = replace(rig, deltas=deltas, names=[*rig.names, "corrective_001"],
                    shape_group=np.append(rig.shape_group, 0))
    t = np.arange(frames) / 30.0
    w = np.zeros((frames, model.n_shapes), np.float32)
    w[:, jaw] = 0.5 + 0.5 * np.sin(3 * t)
    recon = model.evaluate(w.astype(np.float64))
    nan = np.full(frames, 0.3)
    s = Session(model, t, np.ones(frames, bool), w, np.tile(np.eye(4), (frames, 1, 1)), nan, nan, nan,
                np.zeros((frames, len(model.group_names))), metric=recon.astype(np.float32), image_size=(640, 480),
                settings={"rig": "arkit", "rig_transfer": "deformation"})
    return s, model.neutral + adapted[jaw]


def test_engine_shows_a_named_shape_against_its_template(tmp_path):
    session, template_jaw = _rig_session()
    eng = StudioEngine(str(session.save(tmp_path / "rig.npz")), realtime=False).start()
    try:
        _wait(lambda: eng.latest() is not None)
        jaw = eng.current_model().names.index("jawOpen")
        assert np.abs(eng.template_shape(jaw) - template_jaw).max() < 1e-6  # the adapted template's jaw
        assert eng.template_shape(eng.current_model().n_shapes - 1) is None  # a corrective has none
        assert eng.template_shape(999) is None
    finally:
        eng.stop()


@pytest.mark.skipif(XVFB is None, reason="xvfb-run is not installed (scripts/install_system_packages.sh)")
def test_studio_solo_shows_the_template_beside_the_personal_shape(tmp_path):
    session, _ = _rig_session(300)
    shot = tmp_path / "solo.png"
    cmd = [XVFB, "-a", "-s", "-screen 0 1280x800x24", sys.executable, "-m", "facemorph.cli", "studio",
           str(session.save(tmp_path / "rig.npz")), "--solo", "jawOpen", "--screenshot", str(shot),
           "--quit-after", "5", "--settings", str(tmp_path / "studio.toml")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import cv2

    img = cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB).astype(int)
    from facemorph_studio.app import BAR_W, LEFT_W, RIGHT_W

    view = img[60:740, LEFT_W + 10 : 1280 - RIGHT_W - BAR_W - 12]
    background = np.median(view.reshape(-1, 3), axis=0)
    drawn = np.abs(view - background).sum(axis=2) > 60
    thirds = np.array_split(drawn, 3, axis=1)
    assert all(t.mean() > 0.02 for t in thirds), [t.mean() for t in thirds]  # captured, personal, template
    # the personal jaw is 30% deeper than the template's: its chin is coloured warm (distance shown)
    r, b = view[..., 0], view[..., 2]
    warm = (r > 120) & (r > 1.5 * b)
    assert warm[:, view.shape[1] // 3 : 2 * view.shape[1] // 3].mean() > 0.002


@pytest.mark.skipif(XVFB is None, reason="xvfb-run is not installed (scripts/install_system_packages.sh)")
def test_studio_screenshot_of_nothing_is_an_error(tmp_path):
    """A screenshot waits for the meshes; when the engine fails there are none: no file, exit 2."""
    bad = tmp_path / "broken.npz"
    bad.write_bytes(_session().save(tmp_path / "s.npz").read_bytes()[:2000])
    shot = tmp_path / "never.png"
    cmd = [XVFB, "-a", "-s", "-screen 0 1280x800x24", sys.executable, "-m", "facemorph.cli", "studio", str(bad),
           "--screenshot", str(shot), "--quit-after", "1", "--settings", str(tmp_path / "studio.toml")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2 and not shot.exists()
    assert "broken.npz" in proc.stderr.splitlines()[-1]


def test_playback_shows_the_source_video_in_step(tmp_path):
    """A played session shows its recorded input, frame by frame, with the fit drawn over it; a
    session whose input is gone says so."""
    from dataclasses import replace

    from facemorph.playback import SessionVideo, find_source, projected_reconstruction
    from facemorph.preview import VideoWriter

    frames = 60
    clip = tmp_path / "take.mp4"
    with VideoWriter(clip, 30.0, (640, 480)) as writer:
        for i in range(frames):  # each frame's grey level is its index x 4: which frame is shown is readable
            writer.write(np.full((480, 640, 3), 4 * i, np.uint8))
    pose = np.tile(np.eye(4), (frames, 1, 1))
    pose[:, 2, 3] = -50.0  # the face 50 cm in front of the camera
    session = replace(_session(frames), pose=pose, provenance={"input": str(clip)})
    video = SessionVideo(session, find_source(session))
    for i in (0, 17, 42, 5):  # forward, then back (a loop reopens the file)
        assert abs(float(video.frame_at(session.timestamps[i]).mean()) - 4 * i) < 3, i
    lm = projected_reconstruction(session, 10)
    assert lm.shape == (468, 3) and (np.abs(lm[:, :2] - [320, 240]) < 240).all()  # around the image centre
    # beside the session when the recorded path is gone
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "take.mp4").write_bytes(clip.read_bytes())
    path = replace(session, provenance={"input": "/gone/take.mp4"}).save(moved / "s.npz")
    assert find_source(Session.load(path), path) == moved / "take.mp4"
    eng = StudioEngine(str(path), realtime=False).start()
    try:
        _wait(lambda: eng.latest() is not None and eng.latest().image is not None)
        snap = eng.latest()
        assert snap.status.startswith("playback with take.mp4") and snap.image.shape[2] == 3
    finally:
        eng.stop()
    (moved / "take.mp4").unlink()
    eng = StudioEngine(str(path), realtime=False).start()
    try:
        _wait(lambda: eng.latest() is not None)
        assert "no video (/gone/take.mp4 not found)" in eng.latest().status
    finally:
        eng.stop()
