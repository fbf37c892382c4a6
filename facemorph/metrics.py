"""Measures of meshes, fits, landmarks and motion: the numbers benchmarks and test suites assert on.

One function per quantity. Inputs are in the library's units: meshes and displacements in cm in the
face frame (+x the subject's left, +y up, +z toward the viewer), image landmarks in pixels; distances
come out in mm, ratios as plain fractions. Meshes are ``(n, 3)`` or sequences ``(T, n, 3)`` float;
a measure of one mesh is a float, of a sequence a ``(T,)`` array (NaN frames give NaN). Bad input
raises ``ValueError`` naming the argument.

Regions (:data:`REGIONS`) are unions of the canonical face's named regions (its README), for the
468-vertex topology: ``lips``, ``eyes``, ``brows``, ``rigid`` (the vertices whose rigid weight, learned
from real clips, is at least :data:`RIGID_MIN_WEIGHT`), or any one region's own name.

Distances between meshes of different topology (:func:`hausdorff_mm`,
:func:`mean_surface_distance_mm`) use libigl's exact point-to-triangle distance
(``igl.point_mesh_squared_distance``, an AABB tree) from a deterministic sampling of each surface
(the vertices and :data:`FACE_SAMPLES` barycentric points on every triangle, area-weighted for the
mean): exact distances from a fixed sample set, rather than pymeshlab's random Monte-Carlo sampling or
Open3D's point-to-point distances, so a test's number does not move between runs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .validation import as_array

#: Regions made of the canonical face's named regions (``rigid`` is by weight, see the module doc).
REGIONS: dict[str, tuple[str, ...]] = {
    "lips": ("upper_lip", "lower_lip", "lips_inner", "lips_outer"),
    "eyes": ("left_eye_region", "right_eye_region", "left_eye_contour", "right_eye_contour",
             "left_eye_upper_lid", "left_eye_lower_lid", "right_eye_upper_lid", "right_eye_lower_lid"),
    "brows": ("left_eyebrow", "right_eyebrow"),
}
#: ``rigid``: vertices whose rigid weight (facemorph.canonical) is at least this.
RIGID_MIN_WEIGHT = 0.5
#: Barycentric sample points per triangle for the surface distances (besides the vertices): the
#: centroid, the three edge midpoints and three points halfway to the centroid.
FACE_SAMPLES = 7


def _meshes(actual, expected) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = as_array("actual", actual, np.float64)
    b = as_array("expected", expected, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3) or a.shape[-1] != 3:
        raise ValueError(f"actual, expected: expected two (n, 3) or (T, n, 3) meshes of one shape, got "
                         f"{a.shape} and {b.shape}")
    return a, b


def per_vertex_error_mm(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64]:
    """Distance of each vertex of ``actual`` from the same vertex of ``expected`` (cm in), mm:
    (n,) for (n, 3) meshes, (T, n) for (T, n, 3)."""
    a, b = _meshes(actual, expected)
    return 10.0 * np.linalg.norm(a - b, axis=-1)


def rms_mm(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64] | float:
    """Root-mean-square vertex distance, mm, of ``actual`` against ``expected`` (cm): (T,) for
    (T, n, 3) meshes, a float for (n, 3)."""
    e = np.sqrt((per_vertex_error_mm(actual, expected) ** 2).mean(axis=-1))
    return float(e) if np.ndim(e) == 0 else e


def max_error_mm(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64] | float:
    """The largest vertex distance, mm: (T,) for sequences, a float for one mesh."""
    e = per_vertex_error_mm(actual, expected).max(axis=-1)
    return float(e) if np.ndim(e) == 0 else e


def region_vertices(region: str | NDArray[np.integer]) -> NDArray[np.int64]:
    """(r,) vertex indices of a region of the 468-vertex face: a name of :data:`REGIONS`, ``rigid``,
    one of the canonical face's own region names, or the indices themselves."""
    from .canonical import NUM_VERTICES, load_canonical_face

    if not isinstance(region, str):
        idx = as_array("region", region, np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= NUM_VERTICES:
            raise ValueError(f"region: expected vertex indices in [0, {NUM_VERTICES}), got {idx.size} "
                             f"from {idx.min() if idx.size else '-'} to {idx.max() if idx.size else '-'}")
        return idx
    face = load_canonical_face()
    if region == "rigid":
        return np.flatnonzero(face.rigid_weights >= RIGID_MIN_WEIGHT)
    names = REGIONS.get(region, (region,))
    if any(n not in face.regions for n in names):
        raise ValueError(f"region: expected one of {sorted([*REGIONS, 'rigid', *face.regions])}, got {region!r}")
    return np.flatnonzero(face.region_mask(*names))


def region_rms_mm(actual: NDArray[np.floating], expected: NDArray[np.floating],
                  region: str | NDArray[np.integer]) -> NDArray[np.float64] | float:
    """:func:`rms_mm` over a region's vertices only (:func:`region_vertices`); 468-vertex meshes."""
    a, b = _meshes(actual, expected)
    if a.shape[-2] != 468:
        raise ValueError(f"actual: expected the 468-vertex face for a region, got {a.shape[-2]} vertices")
    idx = region_vertices(region)
    return rms_mm(a[..., idx, :], b[..., idx, :])


def lip_gap_error_mm(actual: NDArray[np.floating], expected: NDArray[np.floating],
                     neutral: NDArray[np.floating], contact_cm: float | None = None) -> tuple[float, int]:
    """How far closed lips are from closed: the mean |gap(actual) - gap(expected)| (mm) over the
    facing inner-lip vertex pairs, on the frames whose ``expected`` lips are closed (every pair's gap
    at most ``neutral``'s plus ``contact_cm``, default the lip-contact constraint's 0.1 cm). Returns
    (error mm, number of closed frames); (NaN, 0) when no frame is closed. (T, 468, 3) cm in."""
    from .blendshapes.regularise import LIP_CONTACT_CM, closed_gap_limit, inner_lip_pairs

    a, b = _meshes(actual, expected)
    if a.ndim == 2:
        a, b = a[None], b[None]
    n = as_array("neutral", neutral, np.float64)
    if n.shape != a.shape[1:] or a.shape[1] != 468:
        raise ValueError(f"neutral: expected (468, 3) for 468-vertex meshes, got {n.shape} for {a.shape}")
    p = inner_lip_pairs()
    gap_b = np.linalg.norm(b[:, p[:, 0]] - b[:, p[:, 1]], axis=2)
    gap_a = np.linalg.norm(a[:, p[:, 0]] - a[:, p[:, 1]], axis=2)
    limit = closed_gap_limit(n, p, LIP_CONTACT_CM if contact_cm is None else contact_cm)
    closed = (gap_b <= limit).all(axis=1)
    if not closed.any():
        return float("nan"), 0
    return float(10.0 * np.abs(gap_a - gap_b)[closed].mean()), int(closed.sum())


def rigid_jitter_mm(frames: NDArray[np.floating], region: str | NDArray[np.integer] = "rigid") -> float:
    """Frame-to-frame motion of a region that should not move (the rigid part of the face in the
    face frame): the RMS over vertices and frame pairs of ``|x[t+1] - x[t]|``, mm per frame;
    (T, n, 3) cm, frames with NaN skipped."""
    x = as_array("frames", frames, np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 2:
        raise ValueError(f"frames: expected (T >= 2, n, 3) cm, got {x.shape}")
    idx = region_vertices(region) if x.shape[1] == 468 or not isinstance(region, str) else np.arange(x.shape[1])
    step = np.linalg.norm(np.diff(x[:, idx], axis=0), axis=2)
    ok = np.isfinite(step).all(axis=1)
    if not ok.any():
        return float("nan")
    return float(10.0 * np.sqrt((step[ok] ** 2).mean()))


def mean_acceleration_mm(frames: NDArray[np.floating]) -> float:
    """Temporal smoothness: the mean over vertices and frames of ``|x[t+1] - 2 x[t] + x[t-1]|``,
    mm per frame squared; (T >= 3, n, 3) cm, triples with NaN skipped."""
    x = as_array("frames", frames, np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 3:
        raise ValueError(f"frames: expected (T >= 3, n, 3) cm, got {x.shape}")
    acc = np.linalg.norm(x[2:] - 2.0 * x[1:-1] + x[:-2], axis=2)
    ok = np.isfinite(acc).all(axis=1)
    return float(10.0 * acc[ok].mean()) if ok.any() else float("nan")


def _pca_inputs(train, test, neutral) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    tr = as_array("train", train, np.float64)
    te = as_array("test", test, np.float64)
    n0 = as_array("neutral", neutral, np.float64)
    if tr.ndim != 3 or te.ndim != 3 or tr.shape[1:] != te.shape[1:] or n0.shape != tr.shape[1:]:
        raise ValueError(f"train, test, neutral: expected (T, n, 3), (T', n, 3), (n, 3), got {tr.shape}, "
                         f"{te.shape}, {n0.shape}")
    return tr, te, n0


def pca_reconstruction(train: NDArray[np.floating], test: NDArray[np.floating], neutral: NDArray[np.floating],
                       k: int) -> NDArray[np.float64]:
    """``test`` (T, n, 3) cm projected on the first ``k`` principal components of ``train``'s
    displacements from ``neutral`` (an unbounded linear model with ``k`` shapes, fitted offline to the
    same data: the bound a blendshape model with ``k`` shapes is compared with)."""
    tr, te, n0 = _pca_inputs(train, test, neutral)
    if not 1 <= k <= min(len(tr), tr.shape[1] * 3):
        raise ValueError(f"k: expected 1 to {min(len(tr), tr.shape[1] * 3)} components, got {k}")
    _, _, vt = np.linalg.svd((tr - n0).reshape(len(tr), -1), full_matrices=False)
    basis = vt[:k]
    coef = (te - n0).reshape(len(te), -1) @ basis.T
    return n0 + (coef @ basis).reshape(te.shape)


def group_pca_reconstruction(train: NDArray[np.floating], test: NDArray[np.floating],
                             neutral: NDArray[np.floating], labels: NDArray[np.integer],
                             k: int) -> NDArray[np.float64]:
    """:func:`pca_reconstruction` with the vertices split into groups that move apart: each group's
    own principal components (of its vertices' displacements from ``neutral``), the ``k`` strongest
    of all groups kept (the largest singular values over the groups' separate SVDs), each group's
    part of ``test`` projected on its own.

    The reference for a model whose shapes are confined to vertex groups (hard ones: ``labels`` (n,)
    int, one group per vertex, e.g. the argmax of soft group weights): with the same ``k`` it is
    what such a model could reach without bounds on its weights, as :func:`pca_reconstruction` is
    for a model whose shapes may each move the whole face. Returns (T', n, 3) cm, as ``test``.
    """
    tr, te, n0 = _pca_inputs(train, test, neutral)
    lab = np.asarray(labels)
    if lab.shape != (tr.shape[1],) or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels: expected ({tr.shape[1]},) integers (one group per vertex), got "
                         f"{lab.shape} {lab.dtype}")
    groups = [np.flatnonzero(lab == g) for g in np.unique(lab)]
    most = sum(min(len(tr), 3 * len(idx)) for idx in groups)
    if not 1 <= k <= most:
        raise ValueError(f"k: expected 1 to {most} components, got {k}")
    svds = [np.linalg.svd((tr[:, idx] - n0[idx]).reshape(len(tr), -1), full_matrices=False)[1:]
            for idx in groups]
    strength = np.concatenate([s for s, _ in svds])
    owner = np.concatenate([np.full(len(s), g) for g, (s, _) in enumerate(svds)])
    kept = np.bincount(owner[np.argsort(-strength, kind="stable")[:k]], minlength=len(groups))
    out = np.repeat(n0[None], len(te), axis=0)
    for idx, (_, vt), kg in zip(groups, svds, kept, strict=True):
        if kg:
            basis = vt[:kg]
            coef = (te[:, idx] - n0[idx]).reshape(len(te), -1) @ basis.T
            out[:, idx] += (coef @ basis).reshape(len(te), len(idx), 3)
    return out


def pca_bound_ratio(held_out_rms_mm: NDArray[np.floating] | float, train: NDArray[np.floating],
                    test_clean: NDArray[np.floating], test_noisy: NDArray[np.floating],
                    neutral: NDArray[np.floating], k: int) -> float:
    """The median held-out RMS of a model (its (T,) or median value, mm) over the PCA bound's with the
    same number of shapes ``k``: PCA of the (noisy) training frames, fitted to the noisy held-out
    frames, measured against the clean truth. 1.0 means as good as the bound."""
    bound = np.median(rms_mm(pca_reconstruction(train, test_noisy, neutral, k), test_clean))
    return float(np.nanmedian(np.asarray(held_out_rms_mm, np.float64)) / bound)


def _surface_samples(vertices: NDArray[np.float64], faces: NDArray[np.int64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The vertices and :data:`FACE_SAMPLES` barycentric points per triangle, and each sample's area
    weight (a triangle's area shared by its samples; vertices weigh 0 in the mean)."""
    bary = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5],
                     [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    tri = vertices[faces]  # (m, 3, 3)
    pts = np.einsum("sk,mkc->msc", bary, tri).reshape(-1, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    weights = np.repeat(area / len(bary), len(bary))
    return np.vstack([vertices, pts]), np.concatenate([np.zeros(len(vertices)), weights])


def _mesh(name: str, vertices, faces) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    from .validation import check_faces, check_vertices

    v = check_vertices(f"{name}_vertices", vertices)
    f = check_faces(f"{name}_faces", faces, len(v))
    if len(f) == 0:
        raise ValueError(f"{name}_faces: expected at least one triangle")
    return v, f


def surface_distances_mm(a_vertices, a_faces, b_vertices, b_faces) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distances (mm) from the samples of mesh A's surface (module doc) to mesh B's surface, and the
    samples' area weights: the building block of the Hausdorff and mean distances."""
    import igl

    av, af = _mesh("a", a_vertices, a_faces)
    bv, bf = _mesh("b", b_vertices, b_faces)
    pts, weights = _surface_samples(av, af)
    d2, _, _ = igl.point_mesh_squared_distance(pts, bv, bf)
    return 10.0 * np.sqrt(np.maximum(np.asarray(d2, np.float64), 0.0)), weights


def hausdorff_mm(a_vertices, a_faces, b_vertices, b_faces, symmetric: bool = True) -> float:
    """Hausdorff distance (mm) between two triangle meshes (cm) of any topology: the largest distance
    from a point of A's surface to B's surface (``symmetric=False``), or the larger of that and B's to
    A's (default). Exact distances from the sampled points (module doc)."""
    one = float(surface_distances_mm(a_vertices, a_faces, b_vertices, b_faces)[0].max())
    if not symmetric:
        return one
    return max(one, float(surface_distances_mm(b_vertices, b_faces, a_vertices, a_faces)[0].max()))


def mean_surface_distance_mm(a_vertices, a_faces, b_vertices, b_faces, symmetric: bool = True) -> float:
    """Area-weighted mean distance (mm) from A's surface to B's (``symmetric``: the mean of both ways)."""
    d, w = surface_distances_mm(a_vertices, a_faces, b_vertices, b_faces)
    one = float((d * w).sum() / w.sum())
    if not symmetric:
        return one
    d2, w2 = surface_distances_mm(b_vertices, b_faces, a_vertices, a_faces)
    return 0.5 * (one + float((d2 * w2).sum() / w2.sum()))


def _image_landmarks(name: str, landmarks, min_points: int = 468) -> NDArray[np.float64]:
    lm = as_array(name, landmarks, np.float64)
    if lm.ndim == 2:
        lm = lm[None]
    if lm.ndim != 3 or lm.shape[2] not in (2, 3) or lm.shape[1] < min_points:
        raise ValueError(f"{name}: expected (T, >= {min_points}, 2 or 3) landmarks, got {lm.shape}")
    return lm


def eye_aperture(landmarks: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T, 2) eye aperture of the subject's left and right eye: the lid gap (landmarks 386-374, 159-145)
    over the eye width (263-362, 33-133), from (T, >= 468, 2 or 3) image landmarks (x, y used); NaN
    where there is no face. About 0.25-0.35 open, under 0.1 closed."""
    from .landmarks.arkit import indices

    lm = _image_landmarks("landmarks", landmarks)[..., :2]
    ap = indices().aperture
    out = []
    for side in ("left", "right"):
        lids, corners = ap[side]["lids"], ap[side]["corners"]
        gap = np.linalg.norm(lm[:, lids[0]] - lm[:, lids[1]], axis=1)
        width = np.linalg.norm(lm[:, corners[0]] - lm[:, corners[1]], axis=1)
        out.append(gap / np.where(width > 0, width, np.nan))
    return np.stack(out, axis=1)


def eye_aperture_error(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T, 2) |aperture(actual) - aperture(expected)| per eye (:func:`eye_aperture`, a fraction of the
    eye's width) of two landmark sequences of the same frames."""
    a, b = eye_aperture(actual), eye_aperture(expected)
    if a.shape != b.shape:
        raise ValueError(f"actual, expected: expected the same number of frames, got {len(a)} and {len(b)}")
    return np.abs(a - b)


def blink_depth(aperture: NDArray[np.floating]) -> NDArray[np.float64]:
    """Per eye, the smallest aperture over the median one, from (T, 2) :func:`eye_aperture`: near 0
    when the lids close, near 1 when they never move (NaN frames ignored)."""
    a = as_array("aperture", aperture, np.float64)
    if a.ndim != 2:
        raise ValueError(f"aperture: expected (T, eyes), got {a.shape}")
    return np.nanmin(a, axis=0) / np.nanmedian(a, axis=0)


def inter_ocular_px(landmarks: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T,) distance between the outer eye corners 33 and 263 (image pixels)."""
    lm = _image_landmarks("landmarks", landmarks)
    return np.linalg.norm(lm[:, 33, :2] - lm[:, 263, :2], axis=1)


def landmark_nme(actual: NDArray[np.floating], expected: NDArray[np.floating],
                 points: slice | NDArray[np.int64] = slice(0, 468)) -> NDArray[np.float64]:
    """(T,) normalised mean error of ``actual`` image landmarks against ``expected``: the mean 2D
    distance over ``points`` divided by the inter-ocular distance of ``expected`` (NaN where either
    has no face)."""
    a = _image_landmarks("actual", actual)
    b = _image_landmarks("expected", expected)
    if len(a) != len(b):
        raise ValueError(f"actual, expected: expected the same number of frames, got {len(a)} and {len(b)}")
    return np.linalg.norm(a[:, points, :2] - b[:, points, :2], axis=2).mean(axis=1) / inter_ocular_px(b)


def iris_centre_error(actual: NDArray[np.floating], expected: NDArray[np.floating]) -> NDArray[np.float64]:
    """(T,) mean distance of the two iris centres (landmarks 468 and 473) from ``expected``'s, over
    its inter-ocular distance (a fraction; 0.03 = 3%)."""
    a = _image_landmarks("actual", actual, 478)
    b = _image_landmarks("expected", expected, 478)
    if len(a) != len(b):
        raise ValueError(f"actual, expected: expected the same number of frames, got {len(a)} and {len(b)}")
    centres = [468, 473]
    d = np.linalg.norm(a[:, centres, :2] - b[:, centres, :2], axis=2).mean(axis=1)
    return d / inter_ocular_px(b)


def pearson_r(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Pearson correlation of two (T,) series over the frames where both are finite; NaN when either
    is constant there."""
    x, y = as_array("a", a, np.float64).ravel(), as_array("b", b, np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"a, b: expected the same length, got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(x[ok], y[ok])[0, 1])
