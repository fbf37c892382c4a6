"""Batch captures and sweeps on a real local Ray cluster (two nodes on 127.0.0.1)."""

from __future__ import annotations

import csv
import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is the batch extra: pip install 'facemorph-capture[batch]'")

from facemorph import batch  # noqa: E402
from facemorph.capture import CaptureSettings, capture  # noqa: E402
from facemorph.session import Session  # noqa: E402

#: Clips of this many frames (a short take each: the batch machinery is under test, not the capture).
CLIP_FRAMES = 40
#: Sessions from a worker and from a single capture agree this well (weights, and RMS in mm): the same
#: computation, the worker's networks compiled once instead of per clip.
SAME_WEIGHTS = 1e-4
SAME_RMS_MM = 1e-3


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    c.add_node(num_cpus=1)
    ray.init(address=c.address, include_dashboard=False, log_to_driver=False)
    yield c
    ray.shutdown()
    c.shutdown()


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> tuple[list[Path], Path]:
    """Three short synthetic clips (parts of the demo) and a corrupt file named like a video."""
    from facemorph.demo import make_demo_clip, write_clip

    demo = make_demo_clip()
    folder = tmp_path_factory.mktemp("clips")
    paths = []
    for i, start in enumerate((0, 60, 120)):
        cut = slice(start, start + CLIP_FRAMES)
        part = replace(demo, frames=demo.frames[cut], weights=demo.weights[cut],
                       gaze=None if demo.gaze is None else demo.gaze[cut])
        paths.append(write_clip(folder / f"take{i}.mp4", part))
    bad = folder / "broken.mp4"
    bad.write_bytes(os.urandom(4096))
    return paths, bad


SETTINGS = CaptureSettings(autosave_s=1e9)


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / batch.SUMMARY) as fh:
        return list(csv.DictReader(fh))


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def test_good_clips_ok_and_a_corrupt_one_failed_and_sessions_equal_single_captures(cluster, clips, tmp_path):
    paths, bad = clips
    out = tmp_path / "out"
    rows = batch.run([*paths, bad], out, SETTINGS, address=cluster.address, exports=["glb"])
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "failed"]
    assert rows[3]["error"].startswith("facemorph capture: error: ") and "broken.mp4" in rows[3]["error"]
    table = _rows(out)
    assert list(table[0]) == list(batch.COLUMNS) and len(table) == 4
    assert [r["status"] for r in table] == ["ok", "ok", "ok", "failed"]
    # every good clip has its session and export, and nothing else is left behind
    expected = {f"take{i}/{f}" for i in range(3) for f in ("session.npz", f"take{i}.glb")} | {batch.SUMMARY}
    assert _files(out) == expected
    # a worker's session is the one a single capture makes
    for i in (0, 2):
        mine = capture(str(paths[i]), None, replace(SETTINGS))
        theirs = Session.load(out / f"take{i}" / "session.npz")
        assert theirs.model.names == mine.model.names
        assert np.allclose(np.nan_to_num(theirs.weights), np.nan_to_num(mine.weights), atol=SAME_WEIGHTS)
        assert abs(theirs.summary()["rms_mm_median"] - mine.summary()["rms_mm_median"]) < SAME_RMS_MM
        assert int(table[i]["frames"]) == mine.n_frames == CLIP_FRAMES


def test_a_rerun_skips_every_finished_clip_and_redoes_a_changed_one(cluster, clips, tmp_path):
    paths, _ = clips
    out = tmp_path / "out"
    first = batch.run(paths[:2], out, SETTINGS, address=cluster.address)
    assert [r["status"] for r in first] == ["ok", "ok"]
    stamp = (out / "take0" / "session.npz").stat().st_mtime_ns
    again = batch.run(paths[:2], out, SETTINGS, address=cluster.address)
    assert [r["status"] for r in again] == ["skipped", "skipped"]
    assert again[0]["frames"] == first[0]["frames"] and (out / "take0" / "session.npz").stat().st_mtime_ns == stamp
    # other settings: a different key, so the clip is captured again
    other = batch.run(paths[:1], out, replace(SETTINGS, threshold_mm=2.0), address=cluster.address)
    assert other[0]["status"] == "ok"


def test_a_killed_worker_still_ends_with_every_clip_done_once(cluster, clips, tmp_path):
    paths, _ = clips
    out = tmp_path / "out"
    pids: list[int] = []
    result: dict[str, list] = {}
    t = threading.Thread(target=lambda: result.setdefault("rows", batch.run(
        paths, out, SETTINGS, address=cluster.address, workers=2, worker_pids=pids)))
    t.start()
    deadline = time.monotonic() + 120
    while not pids and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pids, "the workers never started"
    work = out / batch.WORK
    while time.monotonic() < deadline and not (work.is_dir() and len(list(work.iterdir())) >= 2):
        time.sleep(0.02)  # both workers mid-clip (each has its staging folder)
    assert work.is_dir() and len(list(work.iterdir())) >= 2
    os.kill(pids[0], signal.SIGKILL)
    t.join(600)
    assert not t.is_alive()
    assert [r["status"] for r in result["rows"]] == ["ok"] * 3
    assert _files(out) == {f"take{i}/session.npz" for i in range(3)} | {batch.SUMMARY}
    for i in range(3):
        assert Session.load(out / f"take{i}" / "session.npz").n_frames == CLIP_FRAMES


def test_inputs_folders_and_manifests(clips, tmp_path):
    paths, bad = clips
    folder = paths[0].parent
    assert batch.collect_inputs([folder]) == sorted([*paths, bad])
    manifest = tmp_path / "list.txt"
    manifest.write_text(f"# two clips\n{paths[1]}\n\n{paths[0]}\n")
    assert batch.collect_inputs([manifest, paths[0]]) == [paths[1], paths[0]]
    images = tmp_path / "imgs"
    images.mkdir()
    (images / "000.png").write_bytes(b"")
    assert batch.collect_inputs([tmp_path]) == [images]  # an image folder is one clip
    a, b = tmp_path / "x" / "take.mp4", tmp_path / "y" / "take.mp4"
    assert batch.clip_names([a, b]) == ["x_take", "y_take"]


def test_bad_batch_requests_raise(clips, tmp_path):
    with pytest.raises(ValueError, match=r"inputs: .* does not exist"):
        batch.collect_inputs([tmp_path / "missing.mp4"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="holds no videos"):
        batch.collect_inputs([empty])
    manifest = tmp_path / "list.txt"
    manifest.write_text("nope.mp4\n")
    with pytest.raises(ValueError, match=r"lists paths that do not exist: nope\.mp4"):
        batch.collect_inputs([manifest])
    with pytest.raises(ValueError, match="exports: expected some of"):
        batch.run(clips[0], tmp_path / "o", exports=["fbx"])
    with pytest.raises(ValueError, match=r"settings\.stream"):
        batch.run(clips[0], tmp_path / "o", replace(SETTINGS, stream="vmc://127.0.0.1:39539"))


def test_cli_batch_prints_totals_and_fails_on_a_bad_clip(cluster, clips, tmp_path, capsys):
    from facemorph.cli import main

    paths, bad = clips
    out = tmp_path / "out"
    code = main(["batch", str(paths[0]), str(bad), "-o", str(out), "--ray", cluster.address, "--json"])
    assert code == 1
    import json

    totals = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert totals["ok"] == 1 and totals["failed"] == 1 and totals["skipped"] == 0 and totals["clips_per_minute"] > 0
    assert main(["batch", str(paths[0]), "-o", str(out), "--export", "fbx"]) == 2
    assert "--export: expected some of" in capsys.readouterr().err


def test_a_small_sweep_writes_the_table_and_the_plots(cluster, tmp_path):
    from facemorph import sweep

    config = tmp_path / "sweep.toml"
    config.write_text('inputs = ["synthetic:1:240", "synthetic:2:240"]\nheld_out = 0.25\n'
                      '[[grid]]\npolicy = ["paper"]\ntolerance_sse = [10.0, 50.0]\n'
                      '[[grid]]\npolicy = ["default"]\nthreshold_mm = [1.0]\n')
    result = sweep.run(sweep.load_config(config), tmp_path / "out", address=cluster.address)
    with open(result.table) as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 6 and {r["status"] for r in table} == {"ok"}
    assert {"policy", "tolerance_sse", "threshold_mm", "shapes", "held_out_rms_mm", "lip_gap_error_mm"} <= set(table[0])
    default = [r for r in table if r["policy"] == "default"]
    paper10 = [r for r in table if r["tolerance_sse"] == "10.0"]
    # the table means what it says: the default beats the paper's policy on held-out frames
    assert all(float(d["held_out_rms_mm"]) < float(p["held_out_rms_mm"]) for d, p in zip(default, paper10, strict=True))
    assert [p.name for p in result.plots] == ["error_over_time.png", "rms_vs_shapes.png", "heatmap.png"]
    import cv2

    for p in result.plots:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 200 and img.std() > 10  # drawn, not blank


def test_bad_sweep_configs_raise(tmp_path):
    from facemorph import sweep

    cases = {
        'held_out = 0.3\n': "inputs: expected a non-empty list",
        'inputs = ["synthetic:1"]\nheld_out = 1.5\n': "held_out: expected a share",
        'inputs = ["synthetic:1"]\n[[grid]]\nwhatever = [1]\n': "grid.whatever: not a setting",
        'inputs = ["synthetic:1"]\n[[grid]]\nthreshold_mm = []\n': "grid.threshold_mm: expected a non-empty list",
        'inputs = ["synthetic:1"]\n[[grid]]\nthreshold_mm = [-1.0]\n': "threshold_mm: expected > 0",
        'inputs = ["synthetic:1"]\nextra = 1\n': "unknown keys extra",
        'inputs = [': "TOML syntax error",
    }
    for text, message in cases.items():
        path = tmp_path / "c.toml"
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            sweep.load_config(path)
    with pytest.raises(ValueError, match=r"config: .*none\.toml: no such file"):
        sweep.load_config(tmp_path / "none.toml")
    (tmp_path / "s.npz").write_bytes(b"PK\x03\x04\xb6\xff" + bytes(20))  # a session given by mistake
    with pytest.raises(ValueError, match=r"config: .*s\.npz: not UTF-8 text, expected a TOML file"):
        sweep.load_config(tmp_path / "s.npz")
