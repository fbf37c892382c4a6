"""Metric face geometry: exact recovery under the perspective model, robustness to expression."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facemorph.canonical import load_canonical_face
from facemorph.geometry import FaceGeometry, focal_from_fov, metric_landmarks
from facemorph.metrics import rms_mm
from facemorph.procrustes import apply_similarity, weighted_similarity

#: The issue's bounds.
RECOVERY_RMS_MM = 0.1
RECOVERY_POSE_DEG = 0.1
EXPRESSION_POSE_DEG = 1.0
EXPRESSION_RIGID_RMS_MM = 0.3


def _random_pose(rng, geom):
    rot = Rotation.from_euler("xyz", rng.uniform(-40, 40, 3), degrees=True).as_matrix()
    d = rng.uniform(30, 120)
    # anywhere in the image: a lateral offset within the field of view at that depth
    half_h = d * geom.height / 2 / geom.focal
    half_w = d * geom.width / 2 / geom.focal
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [rng.uniform(-0.6, 0.6) * half_w, rng.uniform(-0.6, 0.6) * half_h, -d]
    return pose


def _angle_deg(r1, r2):
    return float(Rotation.from_matrix(r1 @ r2.T).magnitude() * 180 / np.pi)


def test_projected_canonical_face_is_recovered():
    face = load_canonical_face()
    geom = FaceGeometry(640, 480)
    rng = np.random.default_rng(0)
    poses = [_random_pose(rng, geom) for _ in range(100)]
    lm = np.stack([geom.project(face.vertices, p) for p in poses])
    res = geom.solve_sequence(lm)  # vectorised over all 100 frames
    assert rms_mm(res.metric, np.broadcast_to(face.vertices, res.metric.shape)).max() < RECOVERY_RMS_MM
    assert max(_angle_deg(r, p[:3, :3]) for r, p in zip(res.rotation, poses, strict=True)) < RECOVERY_POSE_DEG
    assert np.allclose(res.translation, [p[:3, 3] for p in poses], atol=0.01)  # cm
    # the metric face has the same size at any distance
    assert np.allclose(res.scale, geom.focal / -np.array([p[2, 3] for p in poses]), rtol=1e-6)


def _expression(face):
    v = face.vertices
    mouth_y = v[[61, 291], 1].mean()
    eye_y = v[face.regions["left_eye_contour"], 1].mean()
    jaw = np.clip((mouth_y - v[:, 1]) / 1.0, 0, 1)  # 2 cm jaw opening, full below the mouth
    brow = np.clip((v[:, 1] - eye_y - 0.5) / 1.5, 0, 1) * (v[:, 1] < v[:, 1].max() - 1.5)  # 1 cm brow raise
    e = v.copy()
    e[:, 1] += -2.0 * jaw + 1.0 * brow
    return e, (jaw == 0) & (brow == 0)


def test_expression_does_not_tilt_the_head():
    face = load_canonical_face()
    expr, still = _expression(face)
    geom = FaceGeometry(1280, 720)
    rng = np.random.default_rng(1)
    rigid = still & (face.rigid_weights > 0.5)
    assert rigid.sum() > 50
    for _ in range(30):
        pose = _random_pose(rng, geom)
        res = geom.solve_sequence(geom.project(expr, pose)[None])
        assert _angle_deg(res.rotation[0], pose[:3, :3]) < EXPRESSION_POSE_DEG
        err = res.metric[0][rigid] - expr[rigid]
        assert 10 * np.sqrt((err**2).sum(axis=1).mean()) < EXPRESSION_RIGID_RMS_MM


def test_robust_fit_beats_plain_fit_under_expression():
    face = load_canonical_face()
    expr, _ = _expression(face)
    geom = FaceGeometry(640, 480)
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -60]
    lm = geom.project(expr, pose)[None]
    robust = _angle_deg(geom.solve_sequence(lm).rotation[0], np.eye(3))
    plain = _angle_deg(geom.solve_sequence(lm, robust=False).rotation[0], np.eye(3))
    assert robust < plain


def test_no_face_gives_nan_and_flag():
    face = load_canonical_face()
    geom = FaceGeometry(640, 480)
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -50]
    lm = np.stack([geom.project(face.vertices, pose), np.full((468, 3), np.nan)])
    res = geom.solve_sequence(lm)
    assert res.found.tolist() == [True, False]
    assert np.isnan(res.metric[1]).all() and np.isnan(res.pose[1]).all() and np.isnan(res.scale[1])
    assert np.isfinite(res.metric[0]).all()


def test_refine_against_own_neutral():
    face = load_canonical_face()
    rng = np.random.default_rng(3)
    own = face.vertices * 1.0 + rng.normal(0, 0.2, face.vertices.shape)  # a different person
    geom = FaceGeometry(640, 480, reference=own)
    pose = np.eye(4)
    pose[:3, 3] = [2, 1, -45]
    res = geom.solve_sequence(geom.project(own, pose))
    assert rms_mm(res.metric[0], own) < RECOVERY_RMS_MM


def test_weighted_similarity_recovers_known_transform():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(50, 3))
    rot = Rotation.random(random_state=5).as_matrix()
    dst = 2.5 * src @ rot.T + [1, -2, 3]
    s, r, t = weighted_similarity(src, dst, rng.uniform(0.1, 1, 50))
    assert s == pytest.approx(2.5) and np.allclose(r, rot) and np.allclose(t, [1, -2, 3])
    assert np.allclose(apply_similarity(src, s, r, t), dst)
    # a reflection is never returned: det(R) = +1
    s, r, t = weighted_similarity(src, src * [-1, 1, 1], np.ones(50))
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_validation():
    with pytest.raises(ValueError, match="width"):
        FaceGeometry(0, 480)
    with pytest.raises(ValueError, match="vertical_fov_deg"):
        FaceGeometry(640, 480, vertical_fov_deg=200)
    with pytest.raises(ValueError, match="landmarks: expected"):
        FaceGeometry(640, 480).solve_sequence(np.zeros((5, 100, 3)))
    with pytest.raises(ValueError, match="reference"):
        FaceGeometry(640, 480, reference=np.zeros((10, 3)))
    with pytest.raises(ValueError, match="rigid_weights"):
        FaceGeometry(640, 480, rigid_weights=np.zeros(468))
    assert focal_from_fov(480, 90.0) == pytest.approx(240.0)
    assert metric_landmarks(np.full((1, 468, 3), np.nan), 640, 480).found.tolist() == [False]


#: Median per-landmark std of the rigid region after pose removal (mm).
RIGID_STD_MM = 1.1


def test_rigid_region_is_stable_on_real_clips(shared_data, tracker):
    """After pose removal the rigid landmarks stay put: median per-landmark std <= 1.1 mm on every clip.

    The rigid region is the data-learned one (rigid weight > 0.5: the landmarks that move least
    relative to the skull). The named forehead/nose-bridge/temple regions measure 1.6 mm (the forehead
    follows raised brows, the temples slide along the silhouette): see the README. Measured with
    FaceLandmarker's network: 1.05, 0.74 and 0.34 mm (liveportrait_d3 with its head turns, d9, MEAD);
    the replaced 468-point network gave 0.75, 0.52 and 0.28 mm, its rigid set holding the upper lids
    that it never moved (the bound was 1 mm then).
    """
    from facemorph.landmarks import track_landmarks
    from facemorph.sources import open_source

    face = load_canonical_face()
    rigid = face.rigid_weights > 0.5
    for clip in sorted((shared_data / "videos").glob("*.mp4")):
        tracker.reset()
        track = track_landmarks(open_source(clip), tracker)
        res = FaceGeometry(track.width, track.height).solve_sequence(track.landmarks)
        m = res.metric[res.found][:, rigid]
        std_mm = 10 * np.sqrt(((m - m.mean(axis=0)) ** 2).sum(axis=2).mean(axis=0))
        assert float(np.median(std_mm)) <= RIGID_STD_MM, clip.name


def test_vertex_normals_are_the_area_weighted_sum_of_their_triangles():
    from facemorph.render import VertexNormals, vertex_normals

    # analytic: a counter-clockwise triangle in the xy-plane faces +z; a vertex on no triangle gets 0
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    assert np.allclose(vertex_normals(tri, np.array([[0, 1, 2]])), [[0, 0, 1]] * 3 + [[0, 0, 0]])
    # the obvious oracle on a real mesh, and a second shape through the same precomputed incidence
    face = load_canonical_face()
    v, f = face.vertices, face.faces

    def oracle(x):
        fn = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
        n = np.zeros_like(x)
        for t, tri_ in enumerate(f):
            n[tri_] += fn[t]
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    normals = VertexNormals(f, len(v))
    moved = v + 0.3 * np.sin(v[:, [1, 2, 0]])
    for shape in (v, moved):
        assert np.allclose(normals(shape), oracle(shape), atol=1e-12)
    # into a buffer made once (the GLB writer's loop over shapes): the same normals, in that buffer
    buffer = np.empty_like(v)
    assert normals(moved, out=buffer) is buffer and np.allclose(buffer, oracle(moved), atol=1e-12)
    with pytest.raises(ValueError, match="vertices"):
        normals(v[:-1])
    for bad in (np.empty((len(v) - 1, 3)), np.empty((len(v), 3), np.float32), np.empty((3, len(v))).T):
        with pytest.raises(ValueError, match="out: expected a C-contiguous"):
            normals(v, out=bad)
    with pytest.raises(ValueError, match="faces"):
        VertexNormals(f, 10)
