"""Robustness: long captures, determinism, lost cameras, failed writes, kill -9 and SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from facemorph.capture import CaptureSettings, capture, capture_landmarks
from facemorph.files import save_npz
from facemorph.meshio import read_mesh
from facemorph.session import Session
from facemorph.synthetic import landmark_stream

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_five_minute_capture_has_bounded_memory_model_and_file():
    """benchmarks/long_capture.py --minutes 5 (9,000 frames) in its own process (a clean RSS)."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "long_capture.py"), "--minutes", "5", "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert res["frames"] == 9000 and res["faces_found"] > 8500
    assert 0 < res["shapes"] <= res["max_shapes"]
    assert res["rms_mm_median"] < 1.0
    # From minute 3 to 5 (3,600 frames) memory grows by the session's rows (~1 MB blocks) and the
    # allocator's one step (5-9 MB, somewhere in minutes 1-5: inside this window or not; measured
    # 0.1-10 MB), and over 15 minutes by less than the session's own rows (6-18 MB);
    # a leak of one landmark frame a frame (11 kB) would add 40 MB.
    assert res["rss_growth_mb_late"] < 20.0, res["rss_marks"]
    # the file is O(frames x shapes), no landmark meshes unless asked for
    assert not res["has_landmarks"]
    assert res["session_file_bytes_per_frame"] < 4 * res["shapes"] + 300


def test_same_input_same_session():
    def run() -> Session:
        return capture_landmarks(landmark_stream(12.0, seed=3), (640, 480), input_name="synthetic")

    a, b = run(), run()
    da, db = a.arrays(), b.arrays()
    assert set(da) == set(db)
    for key in da:
        if key == "provenance":  # the creation time
            continue
        x, y = np.asarray(da[key]), np.asarray(db[key])
        same = np.array_equal(x, y, equal_nan=True) if x.dtype.kind in "fc" else np.array_equal(x, y)
        assert same, key
    assert a.model.n_shapes > 0


class _VanishingCamera:
    """cv2.VideoCapture stand-in: delivers ``n`` frames, then nothing (the cable is pulled)."""

    def __init__(self, n: int, image: np.ndarray) -> None:
        self.n, self.image, self.reads = n, image, 0

    def isOpened(self) -> bool:
        return True

    def get(self, prop) -> float:
        return 30.0 if prop == 5 else 0.0  # CAP_PROP_FPS

    def read(self):
        self.reads += 1
        if self.reads > self.n:
            return False, None
        return True, self.image[..., ::-1].copy()

    def release(self) -> None:
        pass


def test_camera_that_disappears_mid_capture_saves_and_stops(monkeypatch, tmp_path, caplog):
    import cv2

    from facemorph.sources import sample_image

    fake = _VanishingCamera(40, sample_image("astronaut"))
    monkeypatch.setattr(cv2, "VideoCapture", lambda *a, **k: fake)
    out = tmp_path / "cam.npz"
    t0 = time.monotonic()
    session = capture("cam:0", out, CaptureSettings())
    assert time.monotonic() - t0 < 60  # it stops: no spinning on a dead device
    # a camera is live: frames that arrive while the landmark stage is busy are dropped, and counted
    dropped = session.provenance["stats"]["dropped"]
    assert fake.reads == 41 and session.n_frames >= 1 and session.n_frames + dropped == 40
    assert Session.load(out).n_frames == session.n_frames
    assert any("camera stopped delivering frames after 40 frames" in r.message for r in caplog.records)


def test_missing_camera_is_a_clear_error(monkeypatch):
    import cv2

    from facemorph.sources import open_source

    class Closed:
        def isOpened(self):
            return False

    monkeypatch.setattr(cv2, "VideoCapture", lambda *a, **k: Closed())
    with pytest.raises(ValueError, match="cam:3: no camera at device 3"):
        open_source("cam:3")


def test_failed_write_leaves_the_old_file(monkeypatch, tmp_path):
    path = save_npz(tmp_path / "s.npz", {"x": np.arange(3)})
    before = path.read_bytes()

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match=r"cannot write .*s\.npz: No space left on device \(the previous file is "):
        save_npz(path, {"x": np.arange(5)})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.npz"]  # no temp file left behind


def test_unwritable_output_is_one_line_exit_2(tmp_path, capsys):
    from facemorph.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["capture", "sample:astronaut", "-o", str(blocker / "s.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot write" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_meshes_with_nan_or_nothing_are_refused(tmp_path):
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=r"nan\.obj: 1 vertices have NaN"):
        read_mesh(nan)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.ply: empty file"):
        read_mesh(empty)
    text = tmp_path / "faces_only.obj"
    text.write_text("# no vertices\n")
    with pytest.raises(ValueError, match="no vertices"):
        read_mesh(text)


@pytest.mark.slow
def test_kill_9_then_resume_finishes_the_take(tmp_path):
    from facemorph.demo import make_demo_clip, write_clip

    clip = make_demo_clip()
    path = write_clip(tmp_path / "clip.mp4", clip)
    out = tmp_path / "take.npz"
    cmd = [sys.executable, "-m", "facemorph.cli", "capture", str(path), "-o", str(out)]
    proc = subprocess.Popen([*cmd, "--live", "--autosave", "1"], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (out.exists() and Session.load(out).n_frames > 60):
        time.sleep(0.2)
    proc.kill()  # SIGKILL: no handler runs, only the autosave survives
    proc.wait(timeout=30)
    saved = Session.load(out)
    assert 0 < saved.n_frames < len(clip.frames)
    rc = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr[-2000:]
    final = Session.load(out)
    assert final.n_frames == len(clip.frames)
    assert np.array_equal(final.timestamps[: saved.n_frames], saved.timestamps)


def test_sigterm_during_transfer_writes_nothing_half(tmp_path):
    """SIGTERM mid-transfer: exit 130 with one line, and no output or temp file."""
    import igl

    from facemorph.blendshapes.generation import initial_model
    from facemorph.canonical import load_canonical_face
    from facemorph.synthetic import expression_fields

    face = load_canonical_face()
    model = initial_model(face.vertices, face.faces, "none")
    for name, field in expression_fields().items():
        model = model.with_shape(field, name)
    src = model.save(tmp_path / "m.npz")
    v, f = igl.upsample(face.vertices, face.faces, 4)  # ~110k vertices: seconds of work
    mesh = tmp_path / "big.ply"
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(v), np.asarray(f, np.int32)))
    ms.save_current_mesh(str(mesh))
    out = tmp_path / "out.npz"
    proc = subprocess.Popen([sys.executable, "-m", "facemorph.cli", "transfer", str(src), "--target", str(mesh),
                             "--auto", "-o", str(out)], stderr=subprocess.PIPE, text=True)
    # signal once the transfer is under way (the registration is done, the solve starts): an event, not
    # a fixed time, so that a cold machine still importing is never signalled before the handler is in
    seen = []
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if "registration (" in line or not line:
            break
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=120)
    err = "".join(seen) + rest
    if proc.returncode == 0:  # finished before the signal: then the output must be whole
        assert out.exists()
        return
    assert proc.returncode == 130, err
    assert "interrupted; nothing half-written" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".out.npz.*"))


def test_text_named_mp4_and_truncated_video(tmp_path):
    from facemorph.demo import make_demo_clip, write_clip
    from facemorph.sources import open_source

    fake = tmp_path / "notes.mp4"
    fake.write_text("hello, not a video")
    with pytest.raises(ValueError, match=r"notes\.mp4: cannot open video"):
        open_source(fake)
    clip = write_clip(tmp_path / "clip.mp4", make_demo_clip())
    data = clip.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])  # mp4v keeps its index at the end: a truncated file
    try:
        frames = list(open_source(cut))
    except ValueError as exc:  # refused clearly, naming the file
        assert "cut.mp4" in str(exc)
    else:  # or decoded as far as it goes
        assert all(f.image.ndim == 3 for f in frames)


def test_old_session_format_is_refused_clearly(tmp_path):
    np.savez(tmp_path / "old.npz", session_format=0)
    with pytest.raises(ValueError, match=r"old\.npz: session format 0 is unknown"):
        Session.load(tmp_path / "old.npz")


def _face_box(image):
    from facemorph.landmarks import FaceTracker

    d = FaceTracker().detect(image)[0]
    (x0, y0), (x1, y1) = (d.center - d.size).astype(int).clip(0), (d.center + d.size).astype(int)
    return x0, y0, x1, y1


def _covered_mouth(image):
    """``image`` with a plain skin-coloured block (a still hand) over the mouth."""
    x0, y0, x1, y1 = _face_box(image)
    hand = image.copy()
    mouth_y = y0 + int(0.68 * (y1 - y0))
    hand[mouth_y - 20 : mouth_y + 35, x0 + 25 : x1 - 25] = (205, 160, 135)
    return hand


def _frames_folder(folder, images):
    import cv2

    folder.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return folder


def test_hard_frames_are_gaps_or_fits_never_crashes(astronaut, grace_hopper):
    """A face under 40 px, a face filling the frame, a hand over the mouth, two faces crossing."""
    import cv2

    from facemorph.landmarks import FaceTracker, track_landmarks
    from facemorph.sources import Frame

    x0, y0, x1, y1 = _face_box(astronaut)
    face_a = astronaut[y0:y1, x0:x1]
    gx0, gy0, gx1, gy1 = _face_box(grace_hopper)
    face_b = grace_hopper[gy0:gy1, gx0:gx1]
    frames = []
    tiny = np.full((480, 640, 3), 90, np.uint8)
    tiny[200:232, 300:332] = cv2.resize(face_a, (32, 32), interpolation=cv2.INTER_AREA)
    frames.append(tiny)
    frames.append(cv2.resize(face_a, (640, 480)))  # the face fills the frame
    hand = astronaut.copy()
    mouth_y = y0 + int(0.68 * (y1 - y0))
    hand[mouth_y - 25 : mouth_y + 40, x0 + 20 : x1 - 20] = (205, 160, 135)  # a skin-coloured block
    frames.append(hand)
    for step in range(8):  # two faces sliding past each other
        canvas = np.full((300, 600, 3), 60, np.uint8)
        a, b = 20 + 50 * step, 380 - 50 * step
        canvas[50:250, a : a + 200] = cv2.resize(face_a, (200, 200))
        canvas[50:250, b : b + 200] = cv2.resize(face_b, (200, 200))
        frames.append(canvas)
    track = track_landmarks([Frame(f, i / 30, i) for i, f in enumerate(frames)], FaceTracker(), decode_thread=False)
    assert track.landmarks.shape[1:] == (478, 3)
    for found, lm in zip(track.found, track.landmarks, strict=True):
        assert np.isfinite(lm).all() if found else np.isnan(lm).all()
    assert track.found[1]  # a frame-filling face is found


def test_an_occluded_mouth_does_not_grow_the_model(tmp_path, astronaut):
    """Two seconds of a still face, then four seconds with a hand over the mouth: no new shape."""
    hand = _covered_mouth(astronaut)
    folder = _frames_folder(tmp_path / "frames", [astronaut if i < 60 else hand for i in range(180)])
    session = capture(folder, None, CaptureSettings(refit=False))
    assert session.n_frames == 180
    assert [int(a) for a in session.added_at if a >= 60] == [], session.added_at
    assert session.provenance["stats"]["covered_frames"] == 120
    # without the image check, the made-up mouth grows the model: the check is what prevents it
    unchecked = capture(folder, None, CaptureSettings(refit=False, occlusion_check=False))
    assert any(a >= 60 for a in unchecked.added_at)


def test_expressions_are_not_taken_for_a_covered_mouth(tmp_path):
    from facemorph.demo import make_demo_clip, write_clip

    clip = write_clip(tmp_path / "clip.mp4", make_demo_clip())
    session = capture(clip, None, CaptureSettings(refit=False))
    assert session.provenance["stats"]["covered_frames"] == 0


def test_a_resumed_take_keeps_the_covered_mouth_check(tmp_path, astronaut):
    hand = _covered_mouth(astronaut)
    folder = _frames_folder(tmp_path / "frames", [astronaut if i < 60 else hand for i in range(150)])
    out = tmp_path / "take.npz"
    first = capture(folder, out, CaptureSettings(refit=False, max_frames=90))
    assert first.n_frames == 90 and first.provenance["mouth_texture_ref"] > 0
    second = capture(folder, out, CaptureSettings(refit=False), resume=True)
    assert second.n_frames == 150 and second.provenance["stats"]["covered_frames"] == 60
    assert [int(a) for a in second.added_at if a >= 60] == []
