"""Retargeting: conversion maps, least-squares matching, correspondences and dense transfer."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facemorph.blendshapes import BlendshapeModel
from facemorph.canonical import load_canonical_face
from facemorph.cli import main
from facemorph.meshio import inspect_mesh, read_mesh
from facemorph.retarget.correspondence import ibug68_indices, load_landmarks68, load_pairs_csv, register_face
from facemorph.retarget.mapping import ConversionMap, load_map, save_map
from facemorph.retarget.matching import load_examples, match_by_examples, match_by_geometry
from facemorph.retarget.rigs import load_rig, retarget_session, transfer_model
from facemorph.retarget.transfer import DeformationTransfer
from facemorph.session import Session
from facemorph.synthetic import expression_fields

#: Equalities that hold up to solver round-off (cm): the factorised solve is direct, ~1e-12 relative.
SOLVE_CM = 1e-7


@pytest.fixture(scope="module")
def face():
    return load_canonical_face()


@pytest.fixture(scope="module")
def source(face):
    fields = expression_fields()
    names = list(fields)
    return BlendshapeModel(face.vertices, face.faces, np.ones((1, 468)), ["face"], np.stack([fields[n] for n in names]),
                           names, np.zeros(len(names), np.int64))


@pytest.fixture(scope="module")
def dense(face):
    """The canonical face subdivided twice (7k vertices); the first 468 vertices are the originals."""
    import igl

    v, f = igl.upsample(face.vertices, face.faces, 2)
    return np.asarray(v), np.asarray(f, np.int64)


def test_zero_deltas_give_zero(source, dense):
    dt = DeformationTransfer(*dense, np.arange(468), source.neutral)
    assert np.abs(dt.transfer(np.zeros((2, 468, 3)))).max() == 0.0


def test_constraints_are_met_exactly(source, dense):
    out = DeformationTransfer(*dense, np.arange(468), source.neutral).transfer(source.deltas)
    assert out.shape == (source.n_shapes, len(dense[0]), 3)
    assert np.abs(out[:, :468] - source.deltas).max() < SOLVE_CM
    # and between the constraints the field is smooth: each new vertex lies within its neighbours' range
    assert np.abs(out[:, 468:]).max() <= np.abs(source.deltas).max() * 1.5


def test_rigid_transform_of_the_target_transforms_the_deltas(source, dense):
    r = Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix()
    t = np.array([3.0, -40.0, 12.0])
    base = DeformationTransfer(*dense, np.arange(468), source.neutral).transfer(source.deltas)
    moved = DeformationTransfer(dense[0] @ r.T + t, dense[1], np.arange(468), source.neutral).transfer(source.deltas)
    assert np.abs(moved - base @ r.T).max() < 1e-6


def test_scale_and_units_follow_the_target(source, dense):
    """A target in metres gets deltas in metres (the similarity carries the scale)."""
    base = DeformationTransfer(*dense, np.arange(468), source.neutral).transfer(source.deltas[:1])
    metres = DeformationTransfer(dense[0] / 100, dense[1], np.arange(468), source.neutral).transfer(source.deltas[:1])
    assert np.abs(metres * 100 - base).max() < 1e-6


def test_far_components_stay_still_or_move_rigidly(source, dense):
    v, f = dense
    stray = v[:3] + np.array([0.0, 0.0, -30.0])  # a triangle behind the head, a separate component
    v2 = np.vstack([v, stray, [[99.0, 99.0, 99.0]]])  # plus one unreferenced vertex
    f2 = np.vstack([f, [[len(v), len(v) + 1, len(v) + 2]]])
    still = DeformationTransfer(v2, f2, np.arange(468), source.neutral).transfer(source.deltas[:1])
    assert np.abs(still[0, len(v):]).max() == 0.0
    shift = np.broadcast_to([0.5, -0.2, 0.1], (1, 468, 3))  # a pure translation of every constraint
    rigid = DeformationTransfer(v2, f2, np.arange(468), source.neutral, far="rigid").transfer(shift)
    assert np.abs(rigid[0, len(v):] - shift[0, 0]).max() < 1e-6


def _half_face(dense):
    """Correspondences on the subject's right half only (x < -1 cm): the other half is out of reach at
    every distance; returns the constrained vertices and each vertex's distance to them (cm)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(dense[0][:468, 0] < -1.0)
    return idx, cKDTree(dense[0][idx]).query(dense[0])[0]


def _biharmonic_energy(v, f, x):
    """x^T L M^-1 L x summed over the coordinates of x (n, 3): the smoothness the transfer minimises."""
    import igl

    lap = -igl.cotmatrix(v, f)
    mass = np.asarray(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal())
    lx = lap @ x
    return float(np.sum(lx * lx / mass[:, None]))


def test_motion_fades_out_between_far_distance_and_its_falloff(source, dense):
    idx, dist = _half_face(dense)
    shift = np.broadcast_to([0.0, 0.5, 0.0], (1, len(idx), 3))
    kw = {"far_distance": 1.5}
    wall = DeformationTransfer(*dense, idx, source.neutral[idx], falloff=1.0, **kw)
    fade = DeformationTransfer(*dense, idx, source.neutral[idx], falloff=2.0, **kw)
    assert wall.report.n_fading == 0 and fade.report.n_fading > 0
    hard, soft = wall.transfer(shift)[0], fade.transfer(shift)[0]
    assert np.abs(hard[dist > 1.5]).max() == 0.0  # the hard edge: nothing moves beyond the reach
    assert np.abs(soft[dist > 3.0]).max() == 0.0  # the fade's end
    band = (dist > 1.6) & (dist < 2.9)
    assert (np.linalg.norm(soft[band], axis=1) > 1e-3).mean() > 0.9  # inside the fade, motion left
    assert np.abs(soft[idx] - shift[0]).max() < SOLVE_CM  # the constraints still hold exactly
    # the hard edge's field is feasible for the fade's problem, at no pull: the fade is never less smooth
    assert _biharmonic_energy(*dense, soft) <= _biharmonic_energy(*dense, hard)
    # and the fade goes down with distance: mean motion per 0.3 cm ring
    rings = [np.linalg.norm(soft[(dist > a) & (dist <= a + 0.3)], axis=1).mean() for a in np.arange(1.5, 3.0, 0.3)]
    assert np.all(np.diff(rings) < 0), rings


def test_the_fade_pulls_toward_the_rigid_motion_in_rigid_mode(source, dense):
    idx, _ = _half_face(dense)
    shift = np.broadcast_to([0.3, -0.2, 0.4], (1, len(idx), 3))  # a pure translation of every constraint
    out = DeformationTransfer(*dense, idx, source.neutral[idx], far="rigid", far_distance=1.5).transfer(shift)
    assert np.abs(out[0] - shift[0, 0]).max() < 1e-6  # constraints, fade and far all follow it


def test_transfer_validates_its_input(source, dense):
    with pytest.raises(ValueError, match="target_index"):
        DeformationTransfer(*dense, np.array([0, 1, 10**7]), source.neutral[:3])
    with pytest.raises(ValueError, match="order"):
        DeformationTransfer(*dense, np.arange(468), source.neutral, order=5)
    with pytest.raises(ValueError, match="far"):
        DeformationTransfer(*dense, np.arange(468), source.neutral, far="wobble")
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="falloff: expected a finite number >= 1"):
            DeformationTransfer(*dense, np.arange(468), source.neutral, falloff=bad)
    with pytest.raises(ValueError, match="far_distance: expected > 0"):
        DeformationTransfer(*dense, np.arange(468), source.neutral, far_distance=0.0)
    with pytest.raises(ValueError, match="deltas"):
        DeformationTransfer(*dense, np.arange(468), source.neutral).transfer(np.zeros((1, 10, 3)))


def test_a_point_cloud_target_is_refused(tmp_path, source, dense, capsys):
    """A target without faces is named for it: by the file, the registration and the transfer."""
    no_faces = np.zeros((0, 3), np.int64)
    with pytest.raises(ValueError, match=r"target_faces: expected a triangle mesh with >= 1 faces, got 0"):
        register_face(source.neutral, source.faces, dense[0], no_faces)
    with pytest.raises(ValueError, match=r"target_faces: expected a triangle mesh with >= 1 faces, got 0"):
        transfer_model(source, dense[0], no_faces, np.arange(468), np.arange(468))
    cloud = tmp_path / "cloud.obj"
    cloud.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in dense[0][:50]))
    session = tmp_path / "s.npz"
    source.save(session)
    assert main(["transfer", str(session), "--target", str(cloud), "-o", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("cloud.obj: no faces (50 vertices): a target is a triangle mesh, not a point cloud")
    assert not (tmp_path / "t.npz").exists()


@pytest.mark.parametrize("kind", ["triangles", "quads", "slashes", "mixed"])
def test_obj_faces_read_as_the_line_by_line_reading_gives(tmp_path, kind):
    from facemorph.meshio import read_obj

    rng = np.random.default_rng(5)
    sizes = {"triangles": [3], "quads": [4], "slashes": [3], "mixed": [3, 4, 5]}[kind]
    polygons = [rng.choice(50, size=rng.choice(sizes), replace=False) for _ in range(200)]
    lines = [f"v {x} {y} {z}" for x, y, z in rng.normal(size=(50, 3))]
    for poly in polygons:
        corners = [f"{i + 1}/{i + 1}/{i + 1}" if kind == "slashes" else str(i + 1) for i in poly]
        lines.append("f " + " ".join(corners))
    path = tmp_path / "m.obj"
    path.write_text("\n".join(lines) + "\n")
    # the oracle: each polygon fanned from its first corner, in file order
    expected = [[poly[0], poly[i], poly[i + 1]] for poly in polygons for i in range(1, len(poly) - 1)]
    assert np.array_equal(read_obj(path)[1], np.asarray(expected))


def test_messy_mesh_from_a_file_keeps_its_vertex_order(tmp_path, source, dense):
    """Quads, a duplicate vertex (a UV seam), a degenerate face and a stray component."""
    v, f = dense
    extra = np.vstack([v[5], [0.0, 0.0, -40.0], [1.0, 0.0, -40.0], [1.0, 1.0, -40.0], [0.0, 1.0, -40.0]])
    vv = np.vstack([v, extra])
    n = len(v)
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vv]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    lines += [f"f {n + 2} {n + 3} {n + 4} {n + 5}", "f 1 1 2", f"f {n + 1} 7 8"]
    path = tmp_path / "messy.obj"
    path.write_text("\n".join(lines) + "\n")
    for p in (path,):
        rv, rf = read_mesh(p)
        assert np.allclose(rv, vv, atol=1e-6) and len(rf) == len(f) + 2 + 1 + 1
    ply = tmp_path / "messy.ply"
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vv, rf.astype(np.int32)))
    ms.save_current_mesh(str(ply))
    pv, pf = read_mesh(ply)
    proper = rf[(rf[:, 0] != rf[:, 1]) & (rf[:, 1] != rf[:, 2]) & (rf[:, 0] != rf[:, 2])]
    assert np.allclose(pv, vv, atol=1e-5) and np.array_equal(pf, proper)  # pymeshlab drops repeated-index faces
    rep = inspect_mesh(rv, rf)
    assert rep.n_duplicates == 1 and (~rep.good_faces).sum() == 1 and rep.n_components == 2
    out = DeformationTransfer(rv, rf, np.arange(468), source.neutral).transfer(source.deltas)
    assert np.allclose(out[:, n], out[:, 5])  # the duplicate moves with its twin
    assert np.abs(out[:, n + 1 :]).max() == 0.0  # the stray quad stays still


def test_registration_recovers_a_moved_face(face, dense):
    """Auto and landmark-guided registration onto a rotated, scaled, denser copy."""
    v, f = dense
    r = Rotation.from_euler("y", 12, degrees=True).as_matrix()
    target = 1.1 * v @ r.T + np.array([1.0, 2.0, 0.5])
    for guide in (None, (ibug68_indices(), ibug68_indices())):
        reg = register_face(face.vertices, face.faces, target, f, guide)
        err = np.linalg.norm(target[reg.target_index] - target[:468], axis=1)
        assert np.median(err) < 0.05 and np.quantile(err, 0.95) < 0.5, guide is not None  # cm
        assert reg.scale == pytest.approx(1.1, rel=0.02)


def test_pairs_csv_and_landmarks_json(tmp_path, dense):
    v, _ = dense
    good = tmp_path / "pairs.csv"
    good.write_text("source_index,target_index\n0,0\n1,1\n2,2\n3," + ",".join(f"{x}" for x in v[3]) + "\n")
    s, t = load_pairs_csv(good, 468, v)
    assert s.tolist() == [0, 1, 2, 3] and t.tolist() == [0, 1, 2, 3]
    for text, match in (("0,1\n1,2\n2,x\n", "line 3"), ("0,1\n1,2\n999,2\n", "line 3: source index"),
                        ("0,1\n1,2,3\n", "line 2"), ("0,1\n", "at least 3"), ("0,1\n1,1\n2,1.5\n", "integer")):
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_pairs_csv(bad, 468, v)
    js = tmp_path / "lm.json"
    js.write_text(json.dumps({"landmarks68": list(range(68))}))
    assert load_landmarks68(js, len(v)).tolist() == list(range(68))
    for payload, match in (([1, 2], "68 integer"), ([True] * 68, "68 integer"), ([1.5] * 68, "68 integer"),
                           ([10**6] * 68, "must be in")):
        js.write_text(json.dumps(payload))
        with pytest.raises(ValueError, match=match):
            load_landmarks68(js, len(v))
    js.write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_landmarks68(js, 10)


# --- conversion maps -----------------------------------------------------------------------------


def test_map_applies_clamps_and_keeps_gaps():
    cmap = ConversionMap(["a", "b"], ["x", "y", "z"], np.array([[1.0, 0.0], [0.5, 0.8], [0.0, 0.0]]))
    w = np.array([[1.0, 1.0], [0.2, 0.0], [np.nan, np.nan]])
    out = cmap.apply(w)
    assert out.dtype == np.float32 and out.shape == (3, 3)
    assert np.allclose(out[0], [1.0, 1.0, 0.0]) and np.allclose(out[1], [0.2, 0.1, 0.0])
    assert np.isnan(out[2]).all()
    with pytest.raises(ValueError, match="weights"):
        cmap.apply(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="matrix"):
        ConversionMap(["a"], ["x"], np.array([[-1.0]]))


def test_map_toml_round_trip(tmp_path):
    cmap = ConversionMap(["jaw open", "smile"], ["jawOpen", "mouthSmile_L", "mouthSmile_R"],
                         np.array([[1.0, 0.0], [0.0, 0.7], [0.0, 0.7]]), np.array([0.1, 0.2]))
    path = save_map(tmp_path / "map.toml", cmap)
    back = load_map(path, cmap.source_names, cmap.target_names)
    assert np.allclose(back.matrix, cmap.matrix, atol=1e-4)
    assert "fit error 10.0%" in path.read_text()


@pytest.mark.parametrize("text, match", [
    ("format = 1\n[map.jaw]\njawOpen = 1.0\n[map.nose]\njawOpen = 1.0\n", "line 4: unknown source shape 'nose'"),
    ("format = 1\n[map.jaw]\njawOpen = 1.0\nbogus = 0.5\n", "line 4: unknown target shape 'bogus'"),
    ("[map.jaw]\n\njawOpen = -0.5\n", "line 3: weight of 'jawOpen' .* must be >= 0"),
    ("[map.jaw]\njawOpen = \"lots\"\n", "line 2: weight of 'jawOpen' .* must be a number"),
    ("[map.jaw]\njawOpen = = 1\n", "line 2"),
    ("format = 1\ncolour = 3\n", "line 2: unknown key 'colour'"),
    ("format = 9\n[map.jaw]\n", "line 1: format 9 is not supported"),
])
def test_map_toml_errors_name_the_line(tmp_path, text, match):
    path = tmp_path / "map.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_map(path, ["jaw", "smile"], ["jawOpen", "mouthSmile"])


# --- matching ------------------------------------------------------------------------------------


def test_geometry_matching_recovers_the_identity(source, dense):
    """The source's own shapes, densified, as the target rig: A is (nearly) the identity."""
    v, f = dense
    target_deltas = DeformationTransfer(v, f, np.arange(468), source.neutral).transfer(source.deltas)
    cmap = match_by_geometry(source.neutral, source.deltas, source.names, v, target_deltas, source.names,
                             np.arange(468))
    diag = np.diag(cmap.matrix)
    assert diag.min() > 0.9 and (diag / cmap.matrix.sum(axis=0)).min() > 0.9
    assert cmap.fit_error.max() < 0.1


def test_example_matching_recovers_a_known_matrix():
    rng = np.random.default_rng(3)
    a_true = np.zeros((4, 3))
    a_true[0, 0], a_true[1, 1], a_true[2, 1], a_true[3, 2] = 1.0, 0.6, 0.3, 0.9
    x = rng.uniform(0, 1, (40, 3))
    y = np.clip(x @ a_true.T, 0, 1)
    cmap = match_by_examples(x, y, ["a", "b", "c"], ["p", "q", "r", "s"], ridge=1e-4, sparsity=1e-4)
    assert np.abs(cmap.matrix - a_true).max() < 0.02
    with pytest.raises(ValueError, match="same N"):
        match_by_examples(x, y[:5], ["a", "b", "c"], ["p", "q", "r", "s"])


def test_examples_toml(tmp_path):
    path = tmp_path / "poses.toml"
    path.write_text("[[pose]]\nsource = { jaw = 1.0 }\ntarget = { jawOpen = 0.9 }\n"
                    "[[pose]]\nsource = { smile = 1.0 }\ntarget = { mouthSmile = 1.0 }\n")
    x, y = load_examples(path, ["jaw", "smile"], ["jawOpen", "mouthSmile"])
    assert x.tolist() == [[1.0, 0.0], [0.0, 1.0]] and y.tolist() == [[0.9, 0.0], [0.0, 1.0]]
    path.write_text("[[pose]]\nsource = { jaw = 1.0 }\ntarget = { mouthWide = 0.9 }\n")
    with pytest.raises(ValueError, match="line 3: pose 1: unknown target shape 'mouthWide'"):
        load_examples(path, ["jaw"], ["jawOpen"])


# --- whole models, sessions and the CLI ----------------------------------------------------------


def _session(model: BlendshapeModel, frames: int = 12) -> Session:
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, (frames, model.n_shapes)).astype(np.float32)
    found = np.ones(frames, bool)
    found[4] = False
    w[4] = np.nan
    nan = np.full(frames, 0.1)
    return Session(model, np.arange(frames) / 30.0, found, w, np.tile(np.eye(4), (frames, 1, 1)), nan, nan, nan,
                   np.zeros((frames, 1)))


def test_transfer_model_and_retarget_session(source, dense):
    model, _ = transfer_model(source, *dense, np.arange(468), np.arange(468))
    assert model.names == source.names and model.n_vertices == len(dense[0])
    w = np.full(source.n_shapes, 0.5)
    assert np.abs(model.evaluate(w)[:468] - source.evaluate(w)).max() < SOLVE_CM
    session = _session(source)
    cmap = ConversionMap(source.names, model.names, np.eye(source.n_shapes))
    out = retarget_session(session, cmap, model)
    assert np.allclose(out.weights[~np.isnan(out.weights[:, 0])], session.weights[session.found])
    assert np.isnan(out.weights[4]).all() and out.model.n_vertices == len(dense[0])


def test_cli_transfer_match_retarget(tmp_path, source, dense, capsys):
    import igl

    model_path = source.save(tmp_path / "model.npz")
    session_path = _session(source).save(tmp_path / "session.npz")
    mesh = tmp_path / "target.obj"
    igl.write_triangle_mesh(str(mesh), dense[0] / 100.0, dense[1])  # in metres: detected and converted
    assert main(["transfer", str(model_path), "--target", str(mesh), "--auto", "-o", str(tmp_path / "t.npz"),
                 "--glb", str(tmp_path / "t.glb"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["target_units"] == "m" and summary["shapes"] == source.n_shapes
    assert summary["fading"] >= 0 and summary["free"] >= summary["fading"]
    for flags, message in ((["--falloff", "0.5"], "falloff: expected a finite number >= 1"),
                           (["--method", "gradient", "--falloff", "2"], "--falloff belong to the biharmonic")):
        assert main(["transfer", str(model_path), "--target", str(mesh), "--auto", "-o", str(tmp_path / "x.npz"),
                     *flags]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x.npz").exists()
    # the npz is written beside the GLB (a worker thread): when it fails, no GLB is left either
    (tmp_path / "folder.npz").mkdir()
    assert main(["transfer", str(model_path), "--target", str(mesh), "--auto", "-o", str(tmp_path / "folder.npz"),
                 "--glb", str(tmp_path / "x.glb")]) == 2
    err = capsys.readouterr().err
    assert "folder.npz" in err and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x.glb").exists() and sorted(p.name for p in (tmp_path / "folder.npz").iterdir()) == []
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
    rig = load_rig(tmp_path / "t.npz")
    assert rig.n_vertices == len(dense[0]) and np.ptp(rig.neutral[:, 1]) > 10  # now in cm
    assert main(["match", str(model_path), "--target-model", str(tmp_path / "t.npz"), "-o",
                 str(tmp_path / "map.toml")]) == 0
    m = load_map(tmp_path / "map.toml", source.names, rig.names)
    assert (np.diag(m.matrix) > 0.8).all()
    assert main(["retarget", str(session_path), "--target-model", str(tmp_path / "t.glb"), "--map",
                 str(tmp_path / "map.toml"), "-o", str(tmp_path / "out.npz")]) == 0
    out = Session.load(tmp_path / "out.npz")
    assert out.model.n_vertices == len(dense[0]) and out.weights.shape == (12, source.n_shapes)
    (tmp_path / "bad.toml").write_text("[map.nope]\nx = 1\n")
    capsys.readouterr()
    assert main(["retarget", str(session_path), "--target-model", str(tmp_path / "t.npz"), "--map",
                 str(tmp_path / "bad.toml"), "-o", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "line 1: unknown source shape 'nope'" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_more_validators(tmp_path, source, dense):
    from facemorph.blendshapes import AutoGenerator
    from facemorph.capture import capture_landmarks

    gen = AutoGenerator(source)
    with pytest.raises(ValueError, match="indices"):
        gen.remove_shapes([99])
    with pytest.raises(ValueError, match="i, j"):
        gen.merge_shapes(0, 0)
    with pytest.raises(ValueError, match="group"):
        gen.paint_groups(5, [1], 1.0)
    with pytest.raises(ValueError, match="value"):
        gen.paint_groups(0, [1], 2.0)
    with pytest.raises(ValueError, match="image_size"):
        capture_landmarks([], (0, 480))
    with pytest.raises(ValueError, match="no such file or folder"):
        load_rig(tmp_path / "nope.npz")
    (tmp_path / "rig.txt").write_text("x")
    with pytest.raises(ValueError, match="expected a model or session"):
        load_rig(tmp_path / "rig.txt")
    (tmp_path / "rigdir").mkdir()
    with pytest.raises(ValueError, match="neutral"):
        load_rig(tmp_path / "rigdir")
    with pytest.raises(ValueError, match="unsupported mesh format"):
        read_mesh(tmp_path / "rig.txt")
    with pytest.raises(ValueError, match="ridge, sparsity"):
        match_by_geometry(source.neutral, source.deltas, source.names, dense[0], np.zeros((1, len(dense[0]), 3)),
                          ["t"], np.arange(468), ridge=-1)
    with pytest.raises(ValueError, match="at least 3"):
        DeformationTransfer(*dense, np.array([0, 1]), source.neutral[:2])
