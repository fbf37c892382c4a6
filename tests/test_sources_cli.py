"""Frame sources and the command line."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from facemorph.cli import main
from facemorph.files import load_npz, save_npz
from facemorph.session import Session
from facemorph.sources import open_source, prefetch, read_image, to_rgb8


def _write_clip(path, image, frames=12, fps=30.0):
    h, w = image.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in range(frames):
        shifted = np.roll(image, 2 * i, axis=1)
        writer.write(cv2.cvtColor(shifted, cv2.COLOR_RGB2BGR))
    writer.release()


def test_to_rgb8_handles_grey_16bit_and_alpha():
    grey = np.full((4, 5), 200, np.uint8)
    assert to_rgb8(grey).shape == (4, 5, 3)
    deep = np.full((4, 5, 3), 65535, np.uint16)
    assert to_rgb8(deep).max() == 255 and to_rgb8(deep).dtype == np.uint8
    bgra = np.zeros((4, 5, 4), np.uint8)
    bgra[..., 0] = 255  # blue in BGR order
    assert to_rgb8(bgra)[0, 0].tolist() == [0, 0, 255]


def test_folder_skips_non_images(tmp_path, astronaut, caplog):
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(astronaut, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "b.png"), cv2.cvtColor(astronaut, cv2.COLOR_RGB2GRAY))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 truncated")
    frames = list(open_source(tmp_path))
    assert [f.index for f in frames] == [0, 1]
    assert all(f.image.shape == (512, 512, 3) and f.image.dtype == np.uint8 for f in frames)
    assert "notes.txt" in caplog.text and "broken.jpg" in caplog.text


def test_video_timestamps_come_from_the_container(tmp_path, astronaut):
    clip = tmp_path / "clip.mp4"
    _write_clip(clip, astronaut, frames=6, fps=25.0)
    src = open_source(clip)
    assert src.fps == pytest.approx(25.0) and src.frame_count == 6
    ts = [f.timestamp for f in prefetch(src)]
    assert np.allclose(ts, np.arange(6) / 25.0)


def test_mirror_and_rotate(astronaut, tmp_path):
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), cv2.cvtColor(astronaut, cv2.COLOR_RGB2BGR))
    mirrored = next(iter(open_source(path, mirror=True))).image
    assert np.array_equal(mirrored, astronaut[:, ::-1])
    turned = next(iter(open_source(path, rotate=90))).image
    assert np.array_equal(turned, cv2.rotate(astronaut, cv2.ROTATE_90_CLOCKWISE))


def _bad_input(tmp_path, kind):
    path = tmp_path / {"missing": "missing.mp4", "empty": "empty.mp4", "suffix": "x.xyz",
                       "image": "bad.png", "folder": "d", "text_mp4": "text.mp4"}[kind]
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "suffix":
        path.write_text("?")
    elif kind == "image":
        path.write_text("not a png")
    elif kind == "folder":
        path.mkdir()
    return path


@pytest.mark.parametrize(
    ("kind", "message"),
    [("missing", "no such file"), ("empty", "empty file"), ("suffix", "unsupported input type"),
     ("image", "not a readable image"), ("folder", "holds no images")],
)
def test_bad_inputs_raise_naming_the_file(tmp_path, kind, message):
    path = _bad_input(tmp_path, kind)
    with pytest.raises(ValueError, match=message) as info:
        open_source(path)
    assert path.name in str(info.value)


def test_bad_rotate_and_camera_spec():
    with pytest.raises(ValueError, match="rotate"):
        open_source("sample:astronaut", rotate=45)
    with pytest.raises(ValueError, match="cam:N"):
        open_source("cam:front")
    with pytest.raises(ValueError, match="sample"):
        open_source("sample:mona_lisa")


def test_read_image_missing(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        read_image(tmp_path / "nope.png")


def test_npz_round_trip_and_refuses_pickles(tmp_path):
    save_npz(tmp_path / "a.npz", {"x": np.arange(3), "name": np.array(["a", "b"])})
    data = load_npz(tmp_path / "a.npz")
    assert data["x"].tolist() == [0, 1, 2] and data["name"].tolist() == ["a", "b"]
    np.savez(tmp_path / "evil.npz", x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="refused"):
        load_npz(tmp_path / "evil.npz")
    (tmp_path / "trunc.npz").write_bytes((tmp_path / "a.npz").read_bytes()[:40])
    with pytest.raises(ValueError, match="npz"):
        load_npz(tmp_path / "trunc.npz")
    # what is not an archive is named as such, not taken for a pickle (np.load's reading)
    (tmp_path / "clip.mp4").write_bytes(b"\x00\x00\x00\x1cftypisom" + bytes(100))
    with pytest.raises(ValueError, match=r"clip\.mp4: not an npz file") as err:
        load_npz(tmp_path / "clip.mp4")
    assert "Python objects" not in str(err.value)
    np.save(tmp_path / "one.npy", np.arange(3))
    with pytest.raises(ValueError, match=r"single NumPy array \(\.npy\)"):
        load_npz(tmp_path / "one.npy")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        load_npz(tmp_path / "empty.npz")


def test_large_npz_are_stored_small_ones_compressed(tmp_path, monkeypatch):
    import zipfile

    from facemorph import files

    x = np.zeros((1000, 3))
    save_npz(tmp_path / "small.npz", {"x": x})
    monkeypatch.setattr(files, "COMPRESS_MAX_BYTES", x.nbytes - 1)  # x is now "large"
    save_npz(tmp_path / "large.npz", {"x": x})
    kinds = {name: {i.compress_type for i in zipfile.ZipFile(tmp_path / name).infolist()}
             for name in ("small.npz", "large.npz")}
    assert kinds == {"small.npz": {zipfile.ZIP_DEFLATED}, "large.npz": {zipfile.ZIP_STORED}}
    assert np.array_equal(load_npz(tmp_path / "large.npz")["x"], x)


def test_cli_landmarks_on_a_clip(tmp_path, astronaut, capsys):
    clip = tmp_path / "clip.mp4"
    _write_clip(clip, astronaut, frames=10)
    out = tmp_path / "lm.npz"
    preview = tmp_path / "preview.mp4"
    assert main(["landmarks", str(clip), "-o", str(out), "--preview", str(preview), "--metric", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 10 and summary["faces_found"] == 10
    data = load_npz(out)
    assert data["landmarks"].shape == (10, 478, 3) and data["landmarks"].dtype == np.float32
    assert data["presence"].shape == (10,) and data["timestamps"].dtype == np.float64
    assert int(data["width"]) == 512 and int(data["height"]) == 512
    assert data["metric"].shape == (10, 468, 3) and data["metric"].dtype == np.float32
    assert data["pose"].shape == (10, 4, 4) and data["scale"].shape == (10,)
    # metric face: cm, centred, about 13-17 cm wide
    width = np.linalg.norm(data["metric"][0, 234] - data["metric"][0, 454])
    assert 11.0 < width < 19.0
    cap = cv2.VideoCapture(str(preview))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10


def test_cli_no_face_frames_are_nan(tmp_path, capsys, caplog):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.zeros((64, 64, 3), np.uint8))
    assert main(["landmarks", str(folder), "-o", str(tmp_path / "x.npz"), "--json"]) == 0
    data = load_npz(tmp_path / "x.npz")
    assert np.isnan(data["landmarks"]).all() and (data["presence"] == 0).all()
    assert json.loads(capsys.readouterr().out)["faces_found"] == 0
    # a capture of them says so in words (not "RMS median None mm"), and still keeps the take's record
    with caplog.at_level(logging.INFO, logger="facemorph"):
        assert main(["capture", str(folder), "-o", str(tmp_path / "c.npz")]) == 0
    said = [r.getMessage() for r in caplog.records]
    assert said[-1] == (f"3 frames, no face found in any (check the input: lighting, size, --rotate): the "
                        f"session holds no model -> {tmp_path / 'c.npz'}"), said
    assert Session.load(tmp_path / "c.npz").found.sum() == 0


def test_cli_user_error_is_one_line_exit_2(tmp_path, capsys):
    assert main(["landmarks", str(tmp_path / "missing.mp4"), "-o", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.mp4" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o.npz").exists()


def test_cli_models_check(capsys):
    assert main(["models", "--check", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_cli_models_missing_dir_says_what_to_run(tmp_path, capsys):
    assert main(["models", "--check", "--dir", str(tmp_path)]) == 2
    assert "facemorph models" in capsys.readouterr().err


def test_console_script_runs(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "facemorph.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "facemorph" in out.stdout


def test_autogen_and_fit_read_a_landmarks_file_with_metric_meshes(tmp_path):
    """`facemorph landmarks --metric` writes a mesh sequence: autogen and fit take it, frames without a
    face (NaN rows) as gaps; without --metric the file is refused with what to do."""
    from facemorph.sequence import load_sequence
    from facemorph.synthetic import synthetic_performance

    perf = synthetic_performance(240, seed=3)
    metric = perf.frames.astype(np.float32)
    metric[100:105] = np.nan  # no face there
    t = len(metric)
    lm = {"landmarks": np.zeros((t, 478, 3), np.float32), "presence": np.ones(t, np.float32),
          "timestamps": np.arange(t) / 30.0, "width": np.int64(640), "height": np.int64(480)}
    save_npz(tmp_path / "pixels.npz", lm)
    save_npz(tmp_path / "lm.npz", {**lm, "metric": metric})
    seq = load_sequence(tmp_path / "lm.npz")
    assert seq.frames.shape == (t, 468, 3) and np.array_equal(seq.faces, perf.faces)
    assert np.isnan(seq.frames[100:105]).all() and np.isfinite(seq.frames[:100]).all()
    assert main(["autogen", str(tmp_path / "lm.npz"), "-o", str(tmp_path / "m.npz")]) == 0
    assert main(["fit", str(tmp_path / "m.npz"), str(tmp_path / "lm.npz"), "-o", str(tmp_path / "w.npz")]) == 0
    fitted = load_npz(tmp_path / "w.npz")
    assert fitted["valid"].sum() == t - 5 and np.nanmedian(fitted["rms_mm"]) < 1.0
    with pytest.raises(ValueError, match=r"pixels\.npz: landmarks in image pixels, no mesh sequence; write them with "
                       r"`facemorph landmarks INPUT --metric`"):
        load_sequence(tmp_path / "pixels.npz")

