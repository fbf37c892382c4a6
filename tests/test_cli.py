"""The command line as a careful new user finds it: each defect found that way, and the polish."""

from __future__ import annotations

import logging
import os
import re
import stat

import numpy as np
import pytest

from facemorph.blendshapes import BlendshapeModel
from facemorph.canonical import load_canonical_face
from facemorph.cli import build_parser, main
from facemorph.session import Session
from facemorph.synthetic import expression_fields


def _session(frames: int = 30) -> Session:
    face = load_canonical_face()
    fields = expression_fields()
    names = ["jaw_open", "smile_left", "brow_raise"]
    model = BlendshapeModel(face.vertices, face.faces, np.ones((1, 468)), ["face"],
                            np.stack([fields[n] for n in names]), names, np.zeros(3, np.int64))
    t = np.arange(frames) / 30.0
    w = (0.5 + 0.5 * np.sin(t[:, None] * [3.0, 5.0, 7.0])).astype(np.float32)
    pose = np.tile(np.eye(4), (frames, 1, 1))
    pose[:, 2, 3] = -50.0
    rms = np.full(frames, 0.2)
    return Session(model, t, np.ones(frames, bool), w, pose, rms, rms, rms, np.zeros((frames, 1)),
                   added_at=np.array([3, 7]), metric=model.evaluate(w.astype(np.float64)).astype(np.float32),
                   settings={"threshold_mm": 1.0, "policy": "default"}, provenance={"input": "take.mp4"},
                   image_size=(640, 480))


def test_a_png_output_is_the_shapes_sheet_and_never_a_folder(tmp_path, capsys):
    path = _session().save(tmp_path / "s.npz")
    assert main(["render", str(path), "-o", str(tmp_path / "sheet.png")]) == 0
    assert (tmp_path / "sheet.png").is_file()
    assert main(["render", str(path), "-o", str(tmp_path / "frames.png"), "--view", "model"]) == 2
    assert not (tmp_path / "frames.png").exists()
    assert "--view model writes frames" in capsys.readouterr().err
    bare = Session.load(path)
    bare.metric = None
    bare.save(tmp_path / "bare.npz")
    assert main(["render", str(tmp_path / "bare.npz"), "-o", str(tmp_path / "err.mp4")]) == 2
    assert "capture with --keep-landmarks, or render --view model or -o shapes.png" in capsys.readouterr().err


def test_usd_and_every_output_have_a_plain_files_mode(tmp_path):
    old = os.umask(0o022)
    try:
        path = _session().save(tmp_path / "s.npz")
        for name in ("take.usda", "take.glb", "take.csv"):
            assert main(["export", str(path), "-o", str(tmp_path / name)]) == 0
            assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
    finally:
        os.umask(old)


def test_missing_output_folders_are_made_by_every_verb(tmp_path):
    path = _session().save(tmp_path / "s.npz")
    assert main(["export", str(path), "-o", str(tmp_path / "a" / "b" / "take.glb")]) == 0
    assert main(["render", str(path), "-o", str(tmp_path / "c" / "d" / "sheet.png")]) == 0
    assert main(["export", str(path), "-o", str(tmp_path / "e" / "objs"), "--format", "obj"]) == 0
    assert (tmp_path / "a" / "b" / "take.glb").is_file() and (tmp_path / "e" / "objs" / "neutral.obj").is_file()
    (tmp_path / "file").write_text("x")
    assert main(["export", str(path), "-o", str(tmp_path / "file" / "take.glb")]) == 2  # a file in the way


def test_a_folder_given_for_a_session_says_what_it_is(tmp_path, capsys):
    assert main(["info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is a folder; expected an .npz file" in err and len(err.splitlines()) == 1


def test_a_retargeted_session_shows_what_made_it(tmp_path, capsys):
    from facemorph.retarget.mapping import ConversionMap
    from facemorph.retarget.rigs import retarget_session

    s = _session()
    out = retarget_session(s, ConversionMap(s.model.names, s.model.names, np.eye(3)), s.model,
                           {"solved": "names"})
    assert main(["info", str(out.save(tmp_path / "r.npz"))]) == 0
    text = capsys.readouterr().out
    assert "retargeted onto a 3-shape rig" in text and "by names" in text
    assert "shapes added at frames" not in text and "threshold" not in text  # the source's history is not its


def test_a_poor_geometric_match_warns(caplog):
    from facemorph.retarget.matching import match_by_geometry

    face = load_canonical_face()
    fields = expression_fields()
    src = np.stack([fields["jaw_open"], fields["brow_raise"]])
    tgt = np.stack([fields["smile_left"]])  # nothing like the source's shapes
    with caplog.at_level(logging.WARNING):
        match_by_geometry(face.vertices, src, ["jaw", "brow"], face.vertices, tgt, ["smile"], np.arange(468))
    assert any("express the source's poorly" in r.message for r in caplog.records)


@pytest.mark.parametrize("args, flag", [
    (["--threshold", "-1"], "--threshold: expected > 0 mm, got -1.0"),
    (["--max-shapes", "0"], "--max-shapes: expected >= 1"),
    (["--fov", "0"], "--fov: expected in (1, 179] degrees"),
    (["--filter-min-cutoff", "0"], "--filter-min-cutoff: expected > 0 Hz"),
    (["--score-prior", "-2"], "--score-prior: expected >= 0"),
    (["--smoothing", "-0.1"], "--smoothing: expected >= 0 cm^2"),
    (["--lip-fit", "-1"], "--lip-fit: expected finite >= 0"),
    (["--overdrive", "0.5"], "--overdrive: expected finite >= 1"),
])
def test_bad_values_are_refused_by_their_flag_before_any_model_loads(tmp_path, capsys, monkeypatch, args, flag):
    import facemorph.landmarks.tracker as tracker_mod

    loaded = []
    real_init = tracker_mod.FaceTracker.__init__

    def recording_init(self, *a, **kw):
        loaded.append(1)
        real_init(self, *a, **kw)

    monkeypatch.setattr(tracker_mod.FaceTracker, "__init__", recording_init)
    assert main(["capture", "sample:astronaut", "-o", str(tmp_path / "x.npz"), *args]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.npz").exists() and not loaded  # refused before the networks load


@pytest.mark.parametrize("args, message", [
    (["render", "s.npz", "-o", "r", "--frames", "5:2"], "--frames: expected A < B (frames A to B-1), got '5:2'"),
    (["render", "s.npz", "-o", "r", "--frames", "a:b"], "--frames: expected A:B frame indices, got 'a:b'"),
    (["autogen", "seq.npz", "-o", "m.npz", "--neutral-frames", "10"],
     "--neutral-frames: expected A:B frame indices, got '10'"),
])
def test_frame_ranges_are_refused_by_their_own_flag(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)  # the files need not exist: the range is read first
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("verb", ["capture", "batch"])
def test_the_generation_flags_reach_the_capture_generator(verb):
    from facemorph.cli import build_parser
    from facemorph.cli.capture_verbs import capture_settings

    args = build_parser().parse_args([verb, "clip.mp4", "-o", "out", "--source", "delta", "--smoothing", "0.25",
                                      "--lip-fit", "2", "--overdrive", "1.5"])
    generation = capture_settings(args).generation()
    assert generation.source == "delta" and generation.smoothing == pytest.approx(0.25)
    assert generation.lip_fit == pytest.approx(2.0) and generation.overdrive == pytest.approx(1.5)


def _fit_with_flag(tmp_path, capsys, model, frames, flag: str, values: tuple[str, ...], bad: str, message: str):
    """``facemorph fit MODEL SEQ --flag value`` for each value: the weights, each checked against
    fit_sequence with that setting; then a bad value, refused by its flag in one line."""
    from facemorph.blendshapes import fit_sequence
    from facemorph.files import load_npz

    model_path = model.save(tmp_path / "m.npz")
    seq = tmp_path / "seq.npz"
    np.savez(seq, frames=frames, faces=model.faces, neutral=model.neutral)
    got = {}
    for value in values:
        out = tmp_path / f"w{value}.npz"
        assert main(["fit", str(model_path), str(seq), "-o", str(out), flag, value]) == 0
        got[value] = load_npz(out)["weights"]
        want = fit_sequence(model, frames, **{flag[2:].replace("-", "_"): float(value)}).weights
        assert np.allclose(got[value], want, atol=1e-6)
    assert main(["fit", str(model_path), str(seq), "-o", str(tmp_path / "bad.npz"), flag, bad]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    return got


def test_fit_with_a_model_takes_the_lip_fit_weight(tmp_path, capsys):
    model = _session().model
    rng = np.random.default_rng(3)
    frames = model.evaluate(rng.uniform(0, 1, (12, model.n_shapes))) + rng.normal(0, 0.02, (12, 468, 3))
    frames[::2] = model.neutral + rng.normal(0, 0.02, (6, 468, 3))  # lips closed in every other frame
    got = _fit_with_flag(tmp_path, capsys, model, frames, "--lip-fit", ("0", "4"), "nan",
                         "--lip-fit: expected finite >= 0")
    assert not np.allclose(got["0"], got["4"], atol=1e-6)  # the term changed the closed frames' fit


def test_fit_with_a_model_takes_the_overdrive(tmp_path, capsys):
    model = _session().model
    rng = np.random.default_rng(4)
    frames = model.evaluate(rng.uniform(0, 2.5, (8, model.n_shapes)))  # a take stronger than the model's
    got = _fit_with_flag(tmp_path, capsys, model, frames, "--overdrive", ("1", "3"), "inf",
                         "--overdrive: expected finite >= 1")
    assert got["1"].max() <= 1 + 1e-6 and got["3"].max() <= 3 + 1e-6
    assert got["3"].max() > 1.5  # past the learning take's extreme


def test_fit_takes_only_the_flags_it_uses(tmp_path, capsys):
    path = _session().save(tmp_path / "s.npz")
    for flag in (["--threshold", "5"], ["--max-shapes", "3"], ["--rig", "none"], ["--policy", "paper"]):
        assert main(["fit", str(path), "sample:astronaut", "-o", str(tmp_path / "f.npz"), *flag]) == 2
        assert "unrecognized arguments" in capsys.readouterr().err


def test_every_flag_shows_its_default_and_every_verb_its_purpose():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "verb")
    for name, verb in sub.choices.items():
        text = verb.format_help()
        text = text[text.index("options:"):]  # the flags' own lines, not the usage
        assert verb.description, name
        for action in verb._actions:
            if action.option_strings and action.default not in (None, False) and action.dest != "help":
                option = max(action.option_strings, key=len)
                block = text[text.index(option):]
                block = block[: (re.search(r"\n  -", block[2:]) or re.search(r"$", block)).start() + 2]
                assert "default" in block, (name, option, block)
    export = sub.choices["export"].format_help()
    assert all(f in export for f in (".usd", ".gltf", "livelink", "obj"))
    assert "sample:grace_hopper" in sub.choices["capture"].format_help()


def test_resume_of_a_finished_take_says_nothing_is_left(tmp_path, caplog):
    from facemorph.preview import VideoWriter

    clip = tmp_path / "c.mp4"
    with VideoWriter(clip, 30.0, (64, 48)) as writer:
        for _ in range(30):
            writer.write(np.zeros((48, 64, 3), np.uint8))
    path = _session(30).save(tmp_path / "s.npz")
    before = path.read_bytes()
    with caplog.at_level(logging.INFO):
        assert main(["capture", str(clip), "-o", str(path), "--resume"]) == 0
    assert any("nothing left to do" in r.message for r in caplog.records) and path.read_bytes() == before


def test_join_growth_reaches_the_generation_settings(tmp_path, capsys, monkeypatch):
    """--join-growth (one shape over the groups a motion passes in; tests/test_blendshapes.py has the
    behaviour) turns join_growth on for autogen and for a capture's settings; off by default."""
    import facemorph.blendshapes as blendshapes
    from facemorph.canonical import load_canonical_face
    from facemorph.cli import build_parser
    from facemorph.cli.capture_verbs import make_capture_settings

    face = load_canonical_face()
    seq = tmp_path / "seq.npz"
    np.savez(seq, frames=np.stack([face.vertices] * 3), faces=face.faces)
    seen = []
    real = blendshapes.autogen
    monkeypatch.setattr(blendshapes, "autogen", lambda *a, **k: seen.append(a[3].join_growth) or real(*a, **k))
    for flags in ([], ["--join-growth"]):
        assert main(["autogen", str(seq), "-o", str(tmp_path / "m.npz"), *flags]) == 0
    assert seen == [False, True]
    capsys.readouterr()
    parser = build_parser()
    for flags, expected in (([], False), (["--join-growth"], True)):
        settings = make_capture_settings(parser.parse_args(["capture", "clip.mp4", "-o", "s.npz", *flags]))
        assert settings.join_growth is expected and settings.generation().join_growth is expected


def test_autogen_keeps_the_estimated_neutral_when_asked(tmp_path, capsys):
    from facemorph.blendshapes import BlendshapeModel
    from facemorph.blendshapes.neutral import estimate_neutral
    from facemorph.canonical import load_canonical_face
    from facemorph.synthetic import expression_fields

    face = load_canonical_face()
    # the brows from half lowered to raised: the frames nearest the median sit part way
    d = expression_fields()["brow_raise"]
    frames = face.vertices + np.linspace(-0.5, 1.0, 120)[:, None, None] * d
    seq = tmp_path / "seq.npz"
    np.savez(seq, frames=frames, faces=face.faces)
    for keep in (False, True):
        out = tmp_path / f"m{keep}.npz"
        assert main(["autogen", str(seq), "-o", str(out), *(["--keep-neutral-expression"] if keep else [])]) == 0
        neutral = BlendshapeModel.load(out).neutral
        if keep:
            assert np.array_equal(neutral, estimate_neutral(frames)[0])
        else:  # moved to one end of the brows' range
            assert np.abs(neutral - estimate_neutral(frames)[0]).max() > 0.1 * np.abs(d).max()
    capsys.readouterr()


def test_the_error_plot_leaves_the_programs_matplotlib_alone(tmp_path):
    import cv2
    import matplotlib
    import matplotlib.pyplot as plt

    from facemorph.demo import plot_error

    before = matplotlib.get_backend()
    matplotlib.use("pdf")  # the calling program's own choice (a notebook's or an app's backend)
    try:
        open_figures = plt.get_fignums()
        path = plot_error(_session(), tmp_path / "error.png", 1.0)
        assert matplotlib.get_backend() == "pdf"
        assert plt.get_fignums() == open_figures  # pyplot holds nothing of it
    finally:
        matplotlib.use(before)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 300
    assert [p.name for p in tmp_path.iterdir()] == ["error.png"]  # written in place, no temporary left
