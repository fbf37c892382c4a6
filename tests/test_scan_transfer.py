"""Scan-scale transfer: pymeshlab's preparation report, the decimated proxy, the carry-back."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from facemorph.canonical import load_canonical_face
from facemorph.meshio import write_obj
from facemorph.retarget.scan import ProxyMap, ProxyTransfer, cluster_vertices, make_transfer, prepare_target
from facemorph.retarget.transfer import DeformationTransfer
from facemorph.synthetic import expression_fields

#: The proxy's answer against the full solve on a subdivided face: mean error relative to the mean
#: displacement (the benchmark's measure; 0.3 points at 110 k vertices there).
PROXY_REL = 0.05


@pytest.fixture(scope="module")
def dense_face():
    """The canonical face subdivided twice (midpoints: 7.3 k vertices; the originals keep indices)."""
    import igl

    face = load_canonical_face()
    v, f = face.vertices, face.faces
    for _ in range(2):
        v, f = igl.upsample(v, f)[:2]
    return face, np.asarray(v, np.float64), np.asarray(f, np.int64)


def messy_mesh():
    """The canonical face with one of each defect, and the counts a report must give."""
    face = load_canonical_face()
    v, f = face.vertices.copy(), face.faces.copy()
    n = len(v)
    extra_v, extra_f = [], []
    # 1. a seam: vertex 0 duplicated, one of its faces re-pointed at the copy
    extra_v.append(v[0])
    uses0 = np.flatnonzero((f == 0).any(axis=1))[0]
    f[uses0][f[uses0] == 0] = n
    # ... and vertex 1 as a near-twin (1e-7 of the size apart: float printing), in one face of its own
    diagonal = np.linalg.norm(np.ptp(v, axis=0))
    extra_v.append(v[1] + 1e-7 * diagonal / np.sqrt(3))
    uses1 = np.flatnonzero((f == 1).any(axis=1))[0]
    f[uses1][f[uses1] == 1] = n + 1
    # 2. a duplicate face, 3. a zero-area face (a repeated index)
    extra_f += [f[10].copy(), [f[20][0], f[20][0], f[20][1]]]
    # 4. an unreferenced vertex
    extra_v.append(v.mean(axis=0) + np.array([0, 0, 50.0]))
    # 5. a small floating piece: one triangle far away
    base = len(v) + len(extra_v)
    extra_v += [[100.0, 0, 0], [101.0, 0, 0], [100.0, 1.0, 0]]
    extra_f.append([base, base + 1, base + 2])
    # 6. a non-manifold edge: a third triangle on the edge of face 30
    extra_v.append(v[f[30]].mean(axis=0) + np.array([0, 0, 1.0]))
    extra_f.append([f[30][0], f[30][1], base + 3])
    v = np.vstack([v, np.asarray(extra_v, np.float64)])
    f = np.vstack([f, np.asarray(extra_f, np.int64)])
    return v, f


def test_preparation_counts_every_defect_and_keeps_the_file_as_it_is():
    v, f = messy_mesh()
    v0, f0 = v.copy(), f.copy()
    vs, fs, report = prepare_target(v, f)
    assert report.vertices == len(v) and report.faces == len(f)
    assert report.merged_vertices == 2  # the exact copy and the near-twin
    assert report.duplicate_faces == 1
    assert report.zero_area_faces == 1
    assert report.unreferenced_vertices == 1
    assert report.non_manifold_edges == 1
    assert report.small_pieces == 1 and report.small_piece_vertices == 3  # reported, not removed
    assert report.holes >= 4  # the face's border, two eyes, the mouth (and the loose triangle's border)
    assert report.solve_vertices == len(vs) and len(vs) < len(v) and len(fs) < len(f)
    assert any("merged 2 close vertices" in line for line in report.lines())
    # the caller's arrays are untouched: the cleaning serves the solve only
    assert np.array_equal(v, v0) and np.array_equal(f, f0)


def test_the_close_vertex_merge_is_pymeshlabs():
    """Snapping on a KD-tree then removing duplicates merges what meshing_merge_close_vertices does."""
    import pymeshlab as ml

    from facemorph.retarget.scan import MERGE_REL

    face = load_canonical_face()
    v, f = face.vertices.copy(), face.faces.copy()
    diagonal = np.linalg.norm(np.ptp(v, axis=0))
    # copies of vertices 0..5 in one face each: exact, 0.1 and 0.5 of the radius away (merged), and
    # 2 and 10 times it (kept apart)
    offsets = np.array([0.0, 0.1, 0.5, 0.5, 2.0, 10.0]) * MERGE_REL * diagonal / np.sqrt(3)
    twins = []
    for i, off in enumerate(offsets):
        user = np.flatnonzero((f == i).any(axis=1))[0]
        f[user][f[user] == i] = len(v) + i
        twins.append(v[i] + off)
    v = np.vstack([v, twins])
    vs, _fs, report = prepare_target(v, f)
    assert report.merged_vertices == 4
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    # pymeshlab's percentage is of 1/100 of the bounding-box diagonal (PyMeshLab issue 377)
    ms.meshing_merge_close_vertices(threshold=ml.PercentageValue(MERGE_REL * 1e4))
    theirs = ms.current_mesh().vertex_matrix()
    assert len(theirs) == len(vs) == len(v) - 4
    assert np.array_equal(np.unique(theirs, axis=0), np.unique(vs, axis=0))


def test_a_clean_mesh_reports_nothing_to_fix():
    face = load_canonical_face()
    _, _, report = prepare_target(face.vertices, face.faces)
    assert (report.merged_vertices, report.duplicate_faces, report.zero_area_faces, report.unreferenced_vertices,
            report.non_manifold_edges, report.non_manifold_vertices, report.small_pieces) == (0,) * 7
    assert report.pieces == 1 and report.holes == 4 and report.solve_vertices == 468


def test_transfer_onto_a_messy_target_keeps_its_vertex_count_and_order():
    v, f = messy_mesh()
    face = load_canonical_face()
    idx = np.arange(468)
    jaw = expression_fields()["jaw_open"]
    dt = ProxyTransfer(v, f, idx, face.vertices, proxy_size=1000)  # no decimation: the cleaned mesh solves
    # the floating triangle has no correspondence: it is not solved, and stays still
    assert dt.proxy_vertices == dt.cleaning.solve_vertices - 3
    out = dt.transfer(jaw[None])
    assert out.shape == (1, len(v), 3)
    # at the correspondences, the source's motion, in the file's vertex order
    assert np.allclose(out[0, :468], jaw, atol=1e-6)
    # the duplicated seam vertex moves with its twin
    assert np.allclose(out[0, 468], out[0, 0], atol=1e-6)
    assert np.array_equal(out[0, 470:473], np.zeros((3, 3)))
    # ... or moves rigidly with the correspondences when asked
    rigid = ProxyTransfer(v, f, idx, face.vertices, proxy_size=1000, far="rigid").transfer(jaw[None])
    assert np.abs(rigid[0, 470:473]).max() > 0


@pytest.mark.parametrize(("levels", "size", "first_pass"), [(2, 1900, False), (3, 3000, True)],
                         ids=["collapse", "clustered-then-collapse"])
def test_the_proxy_agrees_with_the_full_solve_on_a_subdivided_face(dense_face, monkeypatch, levels, size, first_pass):
    import igl

    from facemorph.retarget import scan

    face, v, f = dense_face
    if levels == 3:  # 27.6 k vertices, 18 times the proxy's triangles: the clustering first pass runs
        v, f = (np.asarray(a) for a in igl.upsample(v, f)[:2])
        # rounded as a file's "%.6f" gives: clusters land next to the line between two others, not on
        # it, and the near-flat triangles made the factorisation fail
        v = np.round(v, 6)
    clustered = []
    monkeypatch.setattr(scan, "cluster_vertices", lambda *a: clustered.append(1) or cluster_vertices(*a))
    idx = np.arange(0, 468, 2)  # a sparse set of correspondences: the solve must interpolate
    fields = expression_fields()
    deltas = np.stack([fields[n] for n in ("jaw_open", "smile_left", "brow_raise")])
    full = DeformationTransfer(v, f, idx, face.vertices[idx]).transfer(deltas[:, idx])
    proxy = ProxyTransfer(v, f, idx, face.vertices[idx], proxy_size=size)
    assert proxy.proxy_vertices < 0.3 * len(v)
    got = proxy.transfer(deltas[:, idx])
    assert got.shape == full.shape
    for j in range(len(deltas)):
        err = np.linalg.norm(got[j] - full[j], axis=1).mean() / np.linalg.norm(full[j], axis=1).mean()
        assert err < PROXY_REL, f"shape {j}: proxy off the full solve by {err:.1%}"
    # the correspondences are proxy vertices: exact there
    assert np.allclose(got[:, idx], deltas[:, idx], atol=1e-6)
    assert bool(clustered) == first_pass
    # the collapse alone keeps their vertices; after the first pass some slide, and the nearest proxy
    # vertex is moved onto each: by less than half the proxy's mean edge
    if first_pass:
        assert 0 < proxy.snap_distance.max() < 0.5 * igl.avg_edge_length(*proxy.proxy_mesh)
    else:
        assert np.all(proxy.snap_distance < 1e-9)


def grid_sheet(n: int, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid of unit spacing in the plane z, its triangles facing +z."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), np.full(n * n, z)])
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + n, i.ravel() + n + 1, i.ravel() + 1
    return v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]).astype(np.int64)


def test_clustering_a_grid_keeps_the_fixed_vertices_and_gives_clean_triangles():
    v, f = grid_sheet(33)
    row, col = np.divmod(np.arange(len(v)), 33)
    border = (row == 0) | (row == 32) | (col == 0) | (col == 32)
    cv, cf, label = cluster_vertices(v, f, 4.0, border)
    # the interior's 31 x 31 vertices in cells of 4 x 4 (the cells start at the grid's corner): 8 x 8
    # clusters; the 128 border vertices alone
    assert len(cv) == 64 + 128 and label.shape == (len(v),) and label.max() == len(cv) - 1
    assert np.array_equal(cv[label[border]], v[border])
    assert np.array_equal(np.bincount(label)[label[border]], np.ones(128, int))
    for c in range(len(cv)):  # on a plane, the point nearest the triangles' planes is the mean
        np.testing.assert_allclose(cv[c], v[label == c].mean(axis=0), atol=1e-12)
    # no triangle lost a corner or is there twice, and the plane still faces +z
    assert np.all((cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 2] != cf[:, 0]))
    assert len(np.unique(np.sort(cf, axis=1), axis=0)) == len(cf)
    normal = np.cross(cv[cf[:, 1]] - cv[cf[:, 0]], cv[cf[:, 2]] - cv[cf[:, 0]])
    assert np.all(normal[:, 2] > 0) and len(cf) < 0.2 * len(f)


def test_clustering_never_joins_two_close_sheets_nor_the_sides_of_a_fold():
    # two separate sheets a tenth of a cell apart (a lip over the other): no cluster holds both
    a, fa = grid_sheet(12)
    b, fb = grid_sheet(12, z=0.4)
    v, f = np.vstack([a, b]), np.vstack([fa, fb + len(a)])
    sheet = np.repeat([0, 1], len(a))
    label = cluster_vertices(v, f, 4.0)[2]
    assert len(np.unique(label)) < 0.2 * len(v)
    assert all(len(np.unique(sheet[label == c])) == 1 for c in np.unique(label))
    # one sheet folded back over itself, joined along its edge (a lip's margin): the two sides face
    # apart, and stay apart though edges join them inside a cell
    top = b.copy()
    top[:, 0] = 11.0 - top[:, 0]  # mirrored in x, so its triangles face -z and the two meet at x = 11
    fold_v = np.vstack([a, top])
    fold_f = np.vstack([fa, fb + len(a)])
    edge = 11 * 12 + np.arange(12)  # the row x = 11
    fold_f = np.vstack([fold_f, np.column_stack([edge[:-1], edge[1:], edge[:-1] + len(a)]),
                        np.column_stack([edge[1:], edge[1:] + len(a), edge[:-1] + len(a)])])
    label = cluster_vertices(fold_v, fold_f, 4.0)[2]
    assert all(len(np.unique(sheet[label == c])) == 1 for c in np.unique(label))


def test_a_flat_triangle_and_the_vertex_only_it_used_are_left_out_of_the_proxy():
    from facemorph.retarget import scan

    v, f = grid_sheet(5)
    # a vertex at the middle of the border edge 0-1, and one beside the edge 1-2 (a ten-thousandth of
    # the edge off it: rounding), each in one flat triangle of its own
    off = np.cross(v[2] - v[1], [0.0, 0.0, 1.0]) * 1e-4
    v = np.vstack([v, 0.5 * (v[0] + v[1]), 0.5 * (v[1] + v[2]) + off])
    f = np.vstack([f, [[0, 25, 1], [1, 26, 2]]])
    pv, pf = scan._without_flat(v, f)
    assert len(pv) == 25 and len(pf) == len(f) - 2
    assert np.array_equal(pv, v[:25]) and np.array_equal(pf, f[:-2])
    grid_v, grid_f = v[:25], f[:-2]
    same = scan._without_flat(grid_v, grid_f)  # nothing flat: the arrays as they were
    assert same[0] is grid_v and same[1] is grid_f


def test_two_centres_in_one_cell_each_keep_a_cluster_at_their_own_position():
    v, f = grid_sheet(9)
    centres = np.zeros(len(v), bool)
    a, b = 3 * 9 + 3, 3 * 9 + 5  # two vertices of the interior, two apart: one 8-wide cell holds both
    centres[[a, b]] = True
    cv, _cf, label = cluster_vertices(v, f, 8.0, centres=centres)
    assert label[a] != label[b]
    assert np.array_equal(cv[label[a]], v[a]) and np.array_equal(cv[label[b]], v[b])
    # each vertex near them went with the nearer one
    near = np.flatnonzero(np.isin(label, label[[a, b]]))
    d = np.linalg.norm(v[near][:, None] - v[[a, b]][None], axis=2)
    assert np.all(label[near] == label[[a, b]][np.argmin(d, axis=1)])


def test_a_cluster_across_a_crease_sits_on_it_not_inside_the_bend():
    # a sheet bent 40 degrees along the x axis (a lip's margin, gently): both halves' normals lean
    # to +z, so one cell takes both; their mean lies off the surface, the planes' point on the crease
    v, f = grid_sheet(9)
    v[:, 1] -= 4.0
    tilt = np.radians(40.0)
    bent = v[:, 1] > 0
    v[bent] = np.column_stack([v[bent, 0], v[bent, 1] * np.cos(tilt), v[bent, 1] * np.sin(tilt)])
    cv = cluster_vertices(v, f, 100.0)[0]
    assert len(cv) == 1
    planes = [np.array([0.0, 0.0, 1.0]), np.array([0.0, -np.sin(tilt), np.cos(tilt)])]  # both through the x axis
    mean = v.mean(axis=0)
    off_mean = max(abs(n @ mean) for n in planes)
    off_point = max(abs(n @ cv[0]) for n in planes)
    assert off_mean > 0.5 and off_point < 0.1 * off_mean


def test_clustering_validates():
    v, f = grid_sheet(4)
    for bad, match in [({"cell": 0.0}, "cell"), ({"cell": np.nan}, "cell"), ({"fixed": np.zeros(3, bool)}, "fixed"),
                       ({"centres": np.zeros(3, bool)}, "centres")]:
        kwargs = {"cell": 1.0, "fixed": None, "centres": None} | bad
        with pytest.raises(ValueError, match=match):
            cluster_vertices(v, f, kwargs["cell"], kwargs["fixed"], kwargs["centres"])
    with pytest.raises(ValueError, match="faces"):
        cluster_vertices(v, f + 100, 1.0)


def test_carry_back_is_exact_for_a_linear_field_and_stays_on_its_piece():
    face = load_canonical_face()
    v, f = face.vertices, face.faces
    # two copies of the face, 1 mm apart: each point must read its own copy
    v2 = np.vstack([v, v + np.array([0, 0, 0.1])])
    f2 = np.vstack([f, f + len(v)])
    piece = np.repeat([0, 1], len(v))
    m = ProxyMap(v2 + 1e-4, piece, v2, f2, piece)
    field = np.stack([np.vstack([v * 0.1, v * 0.1 + 5.0])])  # linear, and the copies differ by 5 cm
    out = m.apply(field)
    assert np.allclose(out, field + 1e-5, atol=1e-3)  # linear: barycentric interpolation is exact


def test_make_transfer_picks_the_solve_and_validates():
    face = load_canonical_face()
    idx = np.arange(468)
    assert isinstance(make_transfer(face.vertices, face.faces, idx, face.vertices), DeformationTransfer)
    assert isinstance(make_transfer(face.vertices, face.faces, idx, face.vertices, proxy=200), ProxyTransfer)
    with pytest.raises(ValueError, match="proxy: expected 'auto', 'off' or a proxy size"):
        make_transfer(face.vertices, face.faces, idx, face.vertices, proxy="tiny")
    with pytest.raises(ValueError, match="target_index: expected at least 3"):
        ProxyTransfer(face.vertices, face.faces, [0, 1], face.vertices[:2])


def test_gradient_transfer_onto_the_source_itself_gives_the_source_deltas():
    from facemorph.retarget.gradient import GradientTransfer

    face = load_canonical_face()
    fields = expression_fields()
    deltas = np.stack([fields[n] for n in ("jaw_open", "smile_left")])
    idx = np.arange(0, 468, 4)  # few constraints: the gradients carry the rest
    gt = GradientTransfer(face.vertices, face.faces, idx, face.vertices, face.faces, idx, far_distance=np.inf)
    assert np.allclose(gt.transfer(deltas), deltas, atol=1e-8)


def test_gradient_transfer_follows_a_rigid_motion_of_the_target():
    from scipy.spatial.transform import Rotation

    from facemorph.retarget.gradient import GradientTransfer

    face = load_canonical_face()
    jaw = expression_fields()["jaw_open"]
    r = Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix()
    target = face.vertices @ r.T + [3.0, -2.0, 7.0]
    idx = np.arange(0, 468, 4)
    gt = GradientTransfer(target, face.faces, idx, face.vertices, face.faces, idx, far_distance=np.inf)
    assert np.allclose(gt.transfer(jaw[None])[0], jaw @ r.T, atol=1e-8)


def test_gradient_transfer_validates():
    from facemorph.retarget.gradient import GradientTransfer

    face = load_canonical_face()
    with pytest.raises(ValueError, match="expected as many"):
        GradientTransfer(face.vertices, face.faces, [0, 1, 2], face.vertices, face.faces, [0, 1])
    gt = GradientTransfer(face.vertices, face.faces, np.arange(10), face.vertices, face.faces, np.arange(10))
    with pytest.raises(ValueError, match="on every source vertex"):
        gt.transfer(np.zeros((1, 10, 3)))


def _source_model(tmp_path):
    from facemorph.blendshapes import BlendshapeModel

    face = load_canonical_face()
    fields = expression_fields()
    names = ["jaw_open", "smile_left"]
    deltas = np.stack([fields[n] for n in names])
    model = BlendshapeModel(face.vertices, face.faces, np.ones((1, 468)), ["face"], deltas, names,
                            np.zeros(2, np.int64))
    path = model.save(tmp_path / "source.npz")
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("".join(f"{i},{i}\n" for i in range(0, 468, 3)))
    return model, path, pairs


def _texture_image() -> np.ndarray:
    yy, xx = np.mgrid[0:64, 0:96]
    return np.stack([xx * 2, yy * 4, np.full_like(xx, 128)], axis=2).astype(np.uint8)


@pytest.mark.parametrize("kind", ["obj", "glb"])
def test_a_textured_target_keeps_its_uvs_and_image_in_the_glb(tmp_path, kind):
    textured_rig(tmp_path, kind)


def _textured_target(tmp_path, kind: str):
    """A textured face in ``tmp_path``: an OBJ with a UV seam and an MTL (``obj``, or gzipped:
    ``obj.gz``) or a textured GLB (``glb``); (its path, the corner UVs it holds, its image)."""
    import cv2

    from facemorph.export import write_glb
    from facemorph.export.material import textured

    face = load_canonical_face()
    v, f = face.vertices, face.faces
    uv = (v[:, :2] - v[:, :2].min(axis=0)) / np.ptp(v[:, :2], axis=0)
    image = _texture_image()
    if kind.startswith("obj"):
        # an OBJ whose left half has its own UV island: a seam down the middle (two UVs per vertex there)
        corner = uv[f].copy()
        left = v[f][:, :, 0].mean(axis=1) < 0
        corner[left] = corner[left] * 0.5
        uvs, inverse = np.unique(corner.reshape(-1, 2), axis=0, return_inverse=True)
        cv2.imwrite(str(tmp_path / "skin.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        (tmp_path / "head.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
        lines = ["mtllib head.mtl", *(f"v {a} {b} {c}" for a, b, c in v),
                 *(f"vt {a} {1 - b}" for a, b in uvs), "usemtl skin"]
        corners = inverse.reshape(-1, 3) + 1
        lines += [f"f {a + 1}/{ta} {b + 1}/{tb} {c + 1}/{tc}"
                  for (a, b, c), (ta, tb, tc) in zip(f, corners, strict=True)]
        target = tmp_path / f"head.{kind}"
        with (gzip.open if kind.endswith(".gz") else open)(target, "wt") as fh:
            fh.write("\n".join(lines) + "\n")
        return target, corner, image
    from facemorph.blendshapes import BlendshapeModel

    plain = BlendshapeModel(v, f, np.ones((1, 468)), ["face"])
    return write_glb(tmp_path / "head.glb", plain, material=textured(image, uv)), uv[f], image


@pytest.mark.parametrize("kind", ["obj", "obj.gz", "glb"])
def test_one_read_gives_the_mesh_and_its_texture(tmp_path, kind):
    from facemorph.meshio import read_mesh
    from facemorph.texture import read_texture, read_textured_mesh

    target, want_uv, image = _textured_target(tmp_path, kind)
    v, f, tex = read_textured_mesh(target)
    rv, rf = read_mesh(target)
    assert np.array_equal(v, rv) and np.array_equal(f, rf)
    assert np.allclose(tex.corner_uv, want_uv, atol=1e-6) and np.array_equal(tex.image, image)
    apart = read_texture(target, rv, rf)  # the texture on its own: the same
    assert np.array_equal(apart.corner_uv, tex.corner_uv) and np.array_equal(apart.image, tex.image)
    plain = tmp_path / "plain.obj"  # no vt lines: no texture, the same mesh
    write_obj(plain, rv, rf)
    pv, pf, none = read_textured_mesh(plain)
    assert none is None and np.array_equal(pf, rf) and np.allclose(pv, rv, atol=1e-6)


def textured_rig(tmp_path, kind: str):
    """Transfer onto a textured target (an OBJ with a UV seam and an MTL, or a textured GLB) through
    the command line; check the GLB it writes; return its path."""
    from facemorph.cli import main
    from facemorph.export import read_glb
    from tests.test_export import validate

    _, source_path, pairs = _source_model(tmp_path)
    f = load_canonical_face().faces
    target, want_uv, image = _textured_target(tmp_path, kind)
    out = tmp_path / "rig.glb"
    assert main(["transfer", str(source_path), "--target", str(target), "--correspondences", str(pairs),
                 "--units", "cm" if kind == "obj" else "m", "-o", str(tmp_path / "rig.npz"), "--glb", str(out)]) == 0
    back = read_glb(out)
    assert np.array_equal(back["texture"], image)
    # every triangle corner keeps its UV (the GLB has a vertex per (vertex, UV) pair)
    assert np.allclose(back["texcoords"][back["faces"]], want_uv, atol=1e-6)
    assert len(back["neutral"]) == (len(np.unique(np.c_[f.reshape(-1), want_uv.reshape(-1, 2)], axis=0))
                                    if kind == "obj" else 468)
    assert back["deltas"].shape[0] == 2 and np.abs(back["deltas"][0]).max() > 0.1  # the jaw moved
    report = validate(out)
    assert report["numErrors"] == 0, report["messages"]
    return out


@pytest.mark.parametrize("seams", [0, 1, 40])
def test_the_seam_split_is_what_numpy_unique_of_the_vertex_uv_rows_gives(seams):
    from facemorph.texture import split_at_seams

    rng = np.random.default_rng(seams)
    faces = rng.integers(0, 300, size=(500, 3))
    faces[faces == 7] = 8  # vertex 7 unreferenced
    uv = rng.uniform(0, 1, (300, 2))
    corner = uv[faces]
    for vertex in rng.choice(np.unique(faces), size=seams, replace=False):  # a second or third UV at some
        at = np.argwhere(faces == vertex)
        pick = at[rng.random(len(at)) < 0.5]
        corner[pick[:, 0], pick[:, 1]] = rng.choice([[0.0, 0.0], [-0.0, 1.0], [0.25, 0.5]])
    # the oracle: np.unique over every corner's (vertex, u, v) row
    keys = np.concatenate([faces.reshape(-1, 1).astype(np.float64), corner.reshape(-1, 2)], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    source, new_faces, new_uv = split_at_seams(faces, corner)
    assert np.array_equal(source, uniq[:, 0].astype(np.int64))
    assert np.array_equal(new_faces, inverse.reshape(-1, 3))
    assert np.array_equal(new_uv, uniq[:, 1:])
    assert np.array_equal(new_uv[new_faces], corner)  # every corner keeps its UV
    if not seams:
        assert np.array_equal(source, np.unique(faces))


@pytest.mark.parametrize("style", ["v/vt", "v/vt/vn", "v//vn", "mixed sizes", "negative"])
def test_obj_texture_indices_read_as_the_line_by_line_reading_gives(style):
    from facemorph.meshio import obj_triangles

    rng = np.random.default_rng(2)
    sizes = [3, 4, 5] if style == "mixed sizes" else [4]
    polygons = [(rng.choice(50, size=rng.choice(sizes), replace=False) + 1,
                 rng.choice(90, size=5, replace=False) + 1) for _ in range(100)]
    lines = []
    for v, t in polygons:
        t = t[: len(v)] - (91 if style == "negative" else 0)
        corner = {"v//vn": "{a}//{a}", "v/vt/vn": "{a}/{b}/{a}"}.get(style, "{a}/{b}")
        lines.append(" ".join(corner.format(a=a, b=b) for a, b in zip(v, t, strict=True)) + "\n")
    # the oracle: each polygon fanned from its first corner, the vt (0 where there is none)
    expected = []
    for v, t in polygons:
        t = np.zeros(len(v), np.int64) if style == "v//vn" else t[: len(v)] - (91 if style == "negative" else 0)
        expected += [[t[0], t[i], t[i + 1]] for i in range(1, len(v) - 1)]
    assert np.array_equal(obj_triangles(lines, field=1), np.asarray(expected))
    vertices = [[v[0], v[i], v[i + 1]] for v, _ in polygons for i in range(1, len(v) - 1)]
    assert np.array_equal(obj_triangles(lines), np.asarray(vertices))


def test_first_of_equal_rows_is_what_numpy_unique_gives():
    from facemorph.meshio import first_of_equal_rows

    key = np.random.default_rng(3).integers(0, 4, size=(500, 3))  # 64 possible rows: many repeats
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    assert np.array_equal(first_of_equal_rows(key), first[inverse.reshape(-1)])
    assert np.array_equal(first_of_equal_rows(np.arange(12).reshape(4, 3)), np.arange(4))


def test_snapping_close_vertices_joins_chains_onto_their_first_and_leaves_the_rest():
    from facemorph.meshio import snap_close_vertices

    v = np.array([[0, 0, 0], [5, 0, 0], [5e-7, 0, 0], [5, 8e-7, 0], [9e-7, 0, 0], [0, 3e-6, 0]], float)
    out, moved = snap_close_vertices(v, 1e-6)
    # 0-2-4 chain within 1e-6 steps onto vertex 0; 3 onto 1; 5 is 3e-6 away from all: stays
    assert moved == 3
    assert np.array_equal(out[[2, 4]], v[[0, 0]]) and np.array_equal(out[3], v[1])
    assert np.array_equal(out[[0, 1, 5]], v[[0, 1, 5]])
    assert np.array_equal(v[2], [5e-7, 0, 0])  # the input is not changed
    same, none = snap_close_vertices(v, 1e-9)
    assert none == 0 and np.array_equal(same, v)
    twins = np.array([[1.0, 2, 3], [1.0, 2, 3]])
    assert snap_close_vertices(twins, 1e-3)[1] == 0  # equal already: nothing moves
    with pytest.raises(ValueError, match="radius"):
        snap_close_vertices(v, -1.0)


def test_ordinary_pages_restores_numpy_setting():
    from facemorph import memory

    setter = memory._setter()
    if setter is None:
        pytest.skip("this NumPy has no huge-page setting")
    before = setter(True)
    try:
        with memory.ordinary_pages():
            assert setter(False) is False  # off inside the block
        assert setter(True) is True  # on again after it
    finally:
        setter(before)


def test_the_halves_decimated_at_once_join_into_one_surface(dense_face, monkeypatch):
    from scipy.spatial import cKDTree

    from facemorph.retarget import scan

    _face, v, f = dense_face
    idx = np.arange(0, 468, 2)
    monkeypatch.setattr(scan, "PARALLEL_VERTICES", 1000)  # the two-process path on a small mesh
    # each half under CLUSTER_ABOVE times its target: the collapse alone, which keeps the correspondences
    pv, pf = scan.decimate_proxy(v, f, v[idx], 1900)
    assert 0.7 * 1900 < len(pv) < 1.3 * 1900
    # joined at the cut: one connected surface, no vertex twice, every correspondence kept exactly
    assert scan.pieces_of(len(pv), pf).max() == 0
    assert len(np.unique(pv, axis=0)) == len(pv)
    assert np.unique(pf).size == len(pv)
    assert np.all(cKDTree(pv).query(v[idx])[0] < 1e-9)


def test_a_programs_earlier_pymeshlab_call_does_not_change_the_proxy(dense_face):
    import pymeshlab as ml

    from facemorph.retarget import scan

    _face, v, f = dense_face
    idx = np.arange(0, 468, 2)
    before = scan.decimate_proxy(v, f, v[idx], 1500, workers=1)
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    odd = {"qualitythr": 0.0, "planarquadric": True, "optimalplacement": False, "boundaryweight": 3.0,
           "preservetopology": True}
    try:
        # the program's own collapse: pymeshlab keeps some of these values for calls that leave them out
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=len(f) // 2, **odd)
        after = scan.decimate_proxy(v, f, v[idx], 1500, workers=1)
    finally:  # this test's own trace gone: the documented values again, for the rest of the session
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=len(f) // 4, **scan.QUADRIC_DEFAULTS)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
