"""facemorph.metrics against slow, obviously right oracles on tiny analytic cases; facemorph.testing;
the pytest plugin, through the example suite a user would write."""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facemorph import metrics
from facemorph.canonical import load_canonical_face
from facemorph.testing import assert_meshes_close, assert_weights_valid

ROOT = Path(__file__).resolve().parents[1]
#: Agreement with an oracle that computes the same quantity another way (float64 round-off).
ORACLE_TOL = 1e-9


def cube(shift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The unit cube (cm) as 12 triangles, outward-facing."""
    v = np.array(list(itertools.product((0.0, 1.0), repeat=3))) + np.asarray(shift)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int64)
    return v, f


def test_vertex_errors_against_loops():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 10, 3)), rng.normal(size=(4, 10, 3))
    oracle = np.array([[10 * np.sqrt(sum((a[t, i, c] - b[t, i, c]) ** 2 for c in range(3))) for i in range(10)]
                       for t in range(4)])
    assert np.allclose(metrics.per_vertex_error_mm(a, b), oracle, atol=ORACLE_TOL)
    assert np.allclose(metrics.rms_mm(a, b), [np.sqrt(np.mean(r**2)) for r in oracle], atol=ORACLE_TOL)
    assert np.allclose(metrics.max_error_mm(a, b), oracle.max(axis=1), atol=ORACLE_TOL)
    assert isinstance(metrics.rms_mm(a[0], b[0]), float)
    # a mesh moved 1 mm along x is 1 mm off at every vertex
    assert metrics.rms_mm(a[0] + [0.1, 0, 0], a[0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="actual, expected"):
        metrics.rms_mm(a, b[:, :5])


def test_regions():
    face = load_canonical_face()
    lips = metrics.region_vertices("lips")
    assert set(face.regions["upper_lip"]) <= set(lips) and set(face.regions["lower_lip"]) <= set(lips)
    assert np.array_equal(metrics.region_vertices("left_eyebrow"), np.sort(face.regions["left_eyebrow"]))
    rigid = metrics.region_vertices("rigid")
    assert len(rigid) > 30 and not set(rigid) & set(lips)  # the lips are never rigid
    moved = face.vertices.copy()
    moved[lips] += [0.0, -0.2, 0.0]  # 2 mm down, the lips only
    assert metrics.region_rms_mm(moved, face.vertices, "lips") == pytest.approx(2.0)
    assert metrics.region_rms_mm(moved, face.vertices, "brows") == pytest.approx(0.0)
    with pytest.raises(ValueError, match="region: expected one of"):
        metrics.region_vertices("chin")
    with pytest.raises(ValueError, match="region: expected vertex indices"):
        metrics.region_vertices(np.array([470]))


def test_lip_gap_error_on_a_closed_lip_pair():
    from facemorph.blendshapes.regularise import inner_lip_pairs

    face = load_canonical_face()
    pairs = inner_lip_pairs()
    closed = face.vertices.copy()
    closed[pairs[:, 1]] = closed[pairs[:, 0]]  # the truth: the lips touch at every pair (gap 0)
    gaping = closed.copy()
    gaping[pairs[:, 1], 1] -= 0.15  # the model opens them 1.5 mm
    truth = np.stack([closed, closed, face.vertices.copy()])
    truth[2, pairs[:, 1], 1] -= 1.0  # frame 2: the mouth open 1 cm (not a closed frame)
    recon = np.stack([gaping, closed, truth[2]])
    err, n = metrics.lip_gap_error_mm(recon, truth, face.vertices)
    # the oracle: per pair and closed frame, by hand
    gaps = [abs(np.linalg.norm(recon[t, u] - recon[t, lo]) - np.linalg.norm(truth[t, u] - truth[t, lo]))
            for t in (0, 1) for u, lo in pairs]
    assert n == 2 and err == pytest.approx(10 * np.mean(gaps), abs=ORACLE_TOL) and err == pytest.approx(0.75)
    assert metrics.lip_gap_error_mm(truth[2:], truth[2:], face.vertices) == (pytest.approx(np.nan, nan_ok=True), 0)


def test_known_jitter_and_acceleration():
    face = load_canonical_face()
    rigid = metrics.region_vertices("rigid")
    t = np.arange(20)
    frames = np.repeat(face.vertices[None], 20, axis=0)
    frames[:, :, 0] += np.where(t % 2, 0.03, -0.03)[:, None]  # +-0.3 mm: each step 0.6 mm
    assert metrics.rigid_jitter_mm(frames) == pytest.approx(0.6)
    steps = [10 * np.linalg.norm(frames[i + 1, v] - frames[i, v]) for i in range(19) for v in rigid]
    assert metrics.rigid_jitter_mm(frames) == pytest.approx(np.sqrt(np.mean(np.square(steps))), abs=ORACLE_TOL)
    parabola = np.repeat(face.vertices[None], 20, axis=0)
    parabola[:, :, 1] += 0.01 * t[:, None] ** 2  # x(t) = 0.01 t^2 cm: acceleration 0.02 cm = 0.2 mm per frame^2
    assert metrics.mean_acceleration_mm(parabola) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="frames"):
        metrics.mean_acceleration_mm(frames[:2])


def _point_triangle(p, a, b, c) -> float:
    """Distance from p to triangle abc: the slow way (project, else the nearest edge point by sampling
    the edges finely and taking exact segment distances)."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    q = p - np.dot(p - a, n) * n
    m = np.array([[*(b - a)], [*(c - a)]]).T
    uv = np.linalg.lstsq(m, q - a, rcond=None)[0]
    if uv[0] >= 0 and uv[1] >= 0 and uv.sum() <= 1:
        return float(abs(np.dot(p - a, n)))

    def seg(x, y):
        s = np.clip(np.dot(p - x, y - x) / np.dot(y - x, y - x), 0, 1)
        return np.linalg.norm(p - (x + s * (y - x)))

    return float(min(seg(a, b), seg(b, c), seg(c, a)))


def test_surface_distances_of_a_cube_and_a_shifted_cube():
    v, f = cube()
    w, g = cube((0.25, 0.0, 0.0))  # 2.5 mm along x
    assert metrics.hausdorff_mm(v, f, w, g) == pytest.approx(2.5)
    assert metrics.hausdorff_mm(v, f, v, f) == pytest.approx(0.0)
    d, weights = metrics.surface_distances_mm(v, f, w, g)
    samples, _ = metrics._surface_samples(v, f)
    oracle = [10 * min(_point_triangle(p, *w[t]) for t in g) for p in samples]
    assert np.allclose(d, oracle, atol=1e-7)
    mean = metrics.mean_surface_distance_mm(v, f, w, g, symmetric=False)
    assert mean == pytest.approx(np.sum(np.array(oracle) * weights) / weights.sum(), abs=1e-7)
    assert 0 < mean < 2.5
    with pytest.raises(ValueError, match="b_faces"):
        metrics.hausdorff_mm(v, f, w, g + 10)


def test_pca_bound():
    rng = np.random.default_rng(0)
    neutral = rng.normal(size=(30, 3))
    basis = rng.normal(size=(3, 30, 3))
    train = neutral + np.einsum("tk,knc->tnc", rng.normal(size=(50, 3)), basis)
    test = neutral + np.einsum("tk,knc->tnc", rng.normal(size=(10, 3)), basis)
    assert np.allclose(metrics.pca_reconstruction(train, test, neutral, 3), test)  # rank 3: exact
    assert metrics.rms_mm(metrics.pca_reconstruction(train, test, neutral, 1), test).min() > 0
    assert metrics.pca_bound_ratio(np.full(10, 2.0), train, test, test + 0.1, neutral, 3) == pytest.approx(
        2.0 / np.median(metrics.rms_mm(metrics.pca_reconstruction(train, test + 0.1, neutral, 3), test)))
    with pytest.raises(ValueError, match="k: expected"):
        metrics.pca_reconstruction(train, test, neutral, 0)


def test_group_pca_bound():
    rng = np.random.default_rng(1)
    neutral = rng.normal(size=(20, 3))
    labels = np.repeat([0, 1], 10)
    whole = rng.normal(size=(20, 3))  # one motion of both groups together
    train = neutral + rng.normal(size=(40, 1, 1)) * whole
    test = neutral + rng.normal(size=(8, 1, 1)) * whole
    assert np.allclose(metrics.pca_reconstruction(train, test, neutral, 1), test)
    # the groups apart need one component each for it; with one, the weaker group stays at the neutral
    one = metrics.group_pca_reconstruction(train, test, neutral, labels, 1)
    weaker = 0 if np.linalg.norm(whole[:10]) < np.linalg.norm(whole[10:]) else 1
    assert np.allclose(one[:, labels == weaker], neutral[labels == weaker])
    assert np.allclose(one[:, labels != weaker], test[:, labels != weaker])
    assert np.allclose(metrics.group_pca_reconstruction(train, test, neutral, labels, 2), test)
    # a single group is the whole-face bound
    noisy = train + rng.normal(0, 0.1, train.shape)
    assert np.allclose(metrics.group_pca_reconstruction(noisy, test, neutral, np.zeros(20, np.int64), 3),
                       metrics.pca_reconstruction(noisy, test, neutral, 3))
    with pytest.raises(ValueError, match="labels: expected"):
        metrics.group_pca_reconstruction(train, test, neutral, labels[:5], 1)
    with pytest.raises(ValueError, match="k: expected 1 to 60"):
        metrics.group_pca_reconstruction(train, test, neutral, labels, 61)
    with pytest.raises(ValueError, match="train, test, neutral"):
        metrics.group_pca_reconstruction(train, test[:, :5], neutral, labels, 1)


def test_eye_aperture_error():
    face_lm = np.zeros((2, 478, 3))
    face_lm[:, 33], face_lm[:, 133], face_lm[:, 263], face_lm[:, 362] = [0, 0, 0], [10, 0, 0], [30, 0, 0], [20, 0, 0]
    face_lm[:, 159], face_lm[:, 145], face_lm[:, 386], face_lm[:, 374] = [5, -2, 0], [5, 1, 0], [25, -3, 0], [25, 0, 0]
    closed = face_lm.copy()
    closed[:, 159, 1] = closed[:, 145, 1]
    err = metrics.eye_aperture_error(closed, face_lm)
    assert np.allclose(err[:, 1], 0.3) and np.allclose(err[:, 0], 0.0)  # the right eye (33-133) closed: 3/10


def test_assert_meshes_close_names_the_region_and_the_numbers():
    face = load_canonical_face()
    moved = face.vertices.copy()
    lower = face.regions["lower_lip"]
    moved[lower, 1] -= 0.3
    got = assert_meshes_close(moved, face.vertices, rms_mm=0.01, region="brows")
    assert got["rms_mm"] == pytest.approx(0.0)
    with pytest.raises(AssertionError, match=r"region 'lips': RMS [\d.]+ mm > 1 mm; worst vertices: \d+ "
                                             r"\(lower_lip[^)]*\) 3 mm"):
        assert_meshes_close(moved, face.vertices, rms_mm=1.0, region="lips")
    with pytest.raises(AssertionError, match="max 3 mm > 2 mm in frame 1 of 2"):
        assert_meshes_close(np.stack([face.vertices, moved]), np.stack([face.vertices] * 2), max_mm=2.0)
    with pytest.raises(ValueError, match="at least one bound"):
        assert_meshes_close(moved, face.vertices)
    with pytest.raises(ValueError, match="rms_mm: expected a bound"):
        assert_meshes_close(moved, face.vertices, rms_mm=-1)


def test_assert_weights_valid():
    w = np.array([[0.0, 1.0], [np.nan, np.nan], [0.5, 0.2]])
    assert_weights_valid(w, 2)
    with pytest.raises(AssertionError, match="partly NaN"):
        assert_weights_valid(np.array([[0.1, np.nan]]))
    with pytest.raises(AssertionError, match=r"outside \[0, 1\]: \[0, 1\] = 1.5"):
        assert_weights_valid(np.array([[0.1, 1.5]]))
    with pytest.raises(AssertionError, match="3 columns, expected 2"):
        assert_weights_valid(np.zeros((2, 3)), 2)
    # a finished model's overdrive: per-shape upper bounds
    assert_weights_valid(np.array([[2.5, 1.0]]), upper=np.array([3.0, 1.0]))
    with pytest.raises(AssertionError, match=r"outside \[0, upper\]: \[0, 1\] = 1.2"):
        assert_weights_valid(np.array([[2.5, 1.2]]), upper=np.array([3.0, 1.0]))


def _run_example_suite(tmp_path: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    """The example suite run as a user's: copied out of the project, against the installed package
    (the plugin loads through its entry point: no conftest, no path hacks)."""
    suite = tmp_path / "my_experiments"
    shutil.copytree(ROOT / "examples", suite)
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, **env}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(suite), *args],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)


def test_the_example_suite_runs_as_a_users_would(tmp_path):
    report = tmp_path / "report.json"
    out = _run_example_suite(tmp_path, {}, "--facemorph-report", str(report))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    entry = next(iter(json.loads(report.read_text())["tests"].values()))
    assert entry["outcome"] == "passed" and entry["metrics"]["held-out frames.rms_mm.lips"] < 1.5
    assert entry["metrics"]["lip_gap_mm"] < 0.5
    wrong = _run_example_suite(tmp_path / "wrong", {"FACEMORPH_EXAMPLE_POLICY": "too-few-shapes"})
    assert wrong.returncode == 1
    assert re.search(r"region 'lips': RMS [\d.]+ mm > 1.5 mm", wrong.stdout), wrong.stdout[-3000:]


def test_plugin_fixtures(canonical_face, synthetic_performance):
    assert canonical_face.vertices.shape == (468, 3) and canonical_face.faces.shape[1] == 3
    perf = synthetic_performance(seed=3, shapes=["jaw_open", "pucker"], noise_mm=0.0, frames=40)
    assert perf.frames.shape == (40, 468, 3) and perf.names == ["jaw_open", "pucker"]
    assert_meshes_close(perf.rig().evaluate(perf.weights), perf.clean, max_mm=1e-9)
    with pytest.raises(ValueError, match="shapes: expected 1 to"):
        synthetic_performance(shapes=99)
