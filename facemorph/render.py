"""Offscreen renders: error heat maps, model views, blendshape contact sheets; no display needed.

Two back ends draw the same picture (perspective camera, headlight Lambert shading, per-vertex colour):

``open3d``
    Open3D's ``OffscreenRenderer`` (Filament). Filament allows one per process, so one is kept and
    reused (``scene.clear_geometry()`` between images). On this project's CI machines (no GPU, Mesa
    llvmpipe through Vulkan) its frames measured 0.1 s when steady but stalled for 30-115 s at random
    (a wait that times out, once to three times a frame), so it is opt-in.
``raster`` (default)
    facemorph's own z-buffer rasteriser in numpy, 2x supersampled: ~0.1 s a frame for the 468-vertex
    face, deterministic, and steady.

Choose with ``MeshRenderer(backend=...)`` or ``FACEMORPH_RENDERER=open3d``. Open3D types
(Vector3dVector, int32 faces) appear only in this module.

Error colours: per-vertex error on a scale from 0 to ``scale_mm``, by default twice the take's
generation threshold (:func:`error_scale_mm`: 2 mm for the default 1 mm), so the errors a real fit
leaves (0.2-0.5 mm) are seen; the paper's Figure 11 ran 0-10 mm, where every vertex is dark blue.
The colour map is matplotlib's: ``turbo`` by default (a perceptually ordered rainbow), ``viridis``,
or the paper's ``jet``. The colour bar is labelled in mm and marks the threshold.
"""

from __future__ import annotations

import functools
import logging
import os

import numpy as np
from numpy.typing import NDArray

from .validation import check_faces, check_vertices

log = logging.getLogger(__name__)

#: The error scale's top, as a multiple of the generation threshold: a miss at the threshold is mid-scale.
ERROR_SCALE_THRESHOLDS = 2.0
#: The scale when no threshold is known (mm): twice the default 1 mm threshold.
DEFAULT_ERROR_SCALE_MM = 2.0
#: matplotlib colour maps offered for errors, the default first.
COLOUR_MAPS = ("turbo", "viridis", "jet")
BACKGROUND = (1.0, 1.0, 1.0, 1.0)
DEFAULT_SIZE = (480, 360)
POST_PROCESSING = True
#: Camera: vertical field of view (degrees) and distance (cm) framing a ~18 cm face.
CAMERA_FOV_DEG = 30.0
CAMERA_DISTANCE_CM = 45.0


def error_scale_mm(threshold_mm: float | None) -> float:
    """The default top of the error scale (mm): :data:`ERROR_SCALE_THRESHOLDS` times the threshold."""
    if threshold_mm is None or not np.isfinite(threshold_mm) or threshold_mm <= 0:
        return DEFAULT_ERROR_SCALE_MM
    return ERROR_SCALE_THRESHOLDS * float(threshold_mm)


def _check_scale(scale_mm: float, colour_map: str) -> None:
    if not (np.isfinite(scale_mm) and scale_mm > 0):
        raise ValueError(f"scale_mm: expected > 0 mm, got {scale_mm}")
    if colour_map not in COLOUR_MAPS:
        raise ValueError(f"colour_map: expected one of {COLOUR_MAPS}, got {colour_map!r}")


def error_colours(error_cm: NDArray[np.floating], scale_mm: float = DEFAULT_ERROR_SCALE_MM,
                  colour_map: str = COLOUR_MAPS[0]) -> NDArray[np.float64]:
    """(n, 3) RGB in [0, 1] for per-vertex errors ``error_cm`` (n,) in cm: the colour map from 0 to
    ``scale_mm`` (mm; larger errors take the top colour). NaN counts as 0."""
    from matplotlib import colormaps

    _check_scale(scale_mm, colour_map)
    u = np.clip(np.nan_to_num(np.asarray(error_cm, np.float64), nan=0.0) * 10.0 / scale_mm, 0.0, 1.0)
    return colormaps[colour_map](u)[..., :3]


def colour_bar(height: int, width: int = 70, scale_mm: float = DEFAULT_ERROR_SCALE_MM,
               threshold_mm: float | None = None, colour_map: str = COLOUR_MAPS[0]) -> NDArray[np.uint8]:
    """A vertical colour bar image (height, width, 3) RGB uint8, 0 at the bottom, labelled in mm, with
    the threshold marked (a black tick and "thr") when it is on the scale."""
    import cv2

    bar = np.full((height, width, 3), 255, np.uint8)
    top, bottom = 14, height - 14
    vals = np.linspace(1.0, 0.0, bottom - top)
    bar[top:bottom, 6:24] = (error_colours(vals * scale_mm / 10.0, scale_mm, colour_map) * 255
                             ).astype(np.uint8)[:, None, :]
    font = cv2.FONT_HERSHEY_SIMPLEX
    marked = threshold_mm is not None and 0 < threshold_mm <= scale_mm
    y_thr = round(bottom - threshold_mm / scale_mm * (bottom - top)) if marked else -100
    for frac in (0.0, 0.5, 1.0):
        y = int(bottom - frac * (bottom - top))
        if abs(y - y_thr) < 12 and frac < 1.0:
            continue  # the threshold's own label takes its place
        label = f"{frac * scale_mm:.3g}{'+' if frac == 1.0 else ''} mm"
        cv2.putText(bar, label, (27, min(max(y + 4, 10), height - 4)), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    if marked:
        cv2.line(bar, (2, y_thr), (27, y_thr), (0, 0, 0), 2)
        cv2.putText(bar, f"{threshold_mm:.3g} thr", (27, min(max(y_thr + 4, 10), height - 4)), font, 0.33, (0, 0, 0),
                    1, cv2.LINE_AA)
    return bar


@functools.lru_cache(maxsize=1)
def _renderer(width: int, height: int):
    # Mesa's llvmpipe with rasterizer threads intermittently stalls ~30 s in a render here (a wait that
    # times out); rasterising on the calling thread is steady (~0.1 s a frame). Set before Mesa loads.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import open3d as o3d

    return o3d.visualization.rendering.OffscreenRenderer(width, height)


BACKENDS = ("raster", "open3d")
#: Headlight shading: ambient share and diffuse share of the vertex colour.
AMBIENT, DIFFUSE = 0.35, 0.65
SUPERSAMPLE = 2


def look_at(eye: NDArray[np.float64], centre: NDArray[np.float64], up: NDArray[np.float64]) -> NDArray[np.float64]:
    """World -> camera rotation (3, 3), camera looking down its -z (OpenGL convention)."""
    f = centre - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return np.stack([r, u, -f])


class VertexNormals:
    """Area-weighted unit vertex normals of any number of shapes of one triangle mesh: the vertex ->
    triangle incidence and a face-normal buffer are made once, each call is two compiled passes, the
    faces' cross products then each vertex's sum (both cores; 73 ms at 1.7 M vertices, where one pass
    over the vertices, each recomputing its triangles' products, took 135 ms and the one-call NumPy
    sum 1 s). A vertex on no triangle gets (0, 0, 0). The buffer makes an instance one thread's.

    Parameters
    ----------
    faces : (m, 3) int64 triangles; ``n_vertices`` the vertex count of the shapes to come.
    """

    def __init__(self, faces: NDArray[np.integer], n_vertices: int) -> None:
        f = check_faces("faces", faces, n_vertices)
        corners = f.reshape(-1)
        self.faces = np.ascontiguousarray(f)
        self.n_vertices = int(n_vertices)
        self.incident = (np.argsort(corners, kind="stable") // 3).astype(np.int64)
        self.start = np.concatenate([[0], np.cumsum(np.bincount(corners, minlength=n_vertices))]).astype(np.int64)
        self._face_normals = np.empty((len(f), 3))

    def __call__(self, vertices: NDArray[np.floating], out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """(n, 3) the normals of the shape ``vertices`` (n, 3) (any units); into ``out`` (n, 3)
        float64 C-contiguous when given (a loop over shapes reuses it: no fresh pages per shape)."""
        v = np.ascontiguousarray(check_vertices("vertices", vertices, self.n_vertices, allow_nan=True))
        if out is None:
            out = np.empty_like(v)
        elif out.shape != v.shape or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out: expected a C-contiguous {v.shape} float64 array, got {out.dtype} {out.shape}")
        _compiled_normals()(v, self.faces, self.start, self.incident, self._face_normals, out)
        return out


def vertex_normals(v: NDArray[np.float64], f: NDArray[np.int64]) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals (n, 3) of vertices ``v`` (n, 3) on triangles ``f`` (m, 3)."""
    return VertexNormals(f, len(v))(v)


@functools.cache
def _compiled_normals():
    """Each face's cross product, then per vertex their sum, normalised (numba, disk-cached)."""
    from .kernels import parallel_numba

    numba = parallel_numba()

    @numba.njit(parallel=True, cache=True)
    def normals(v, faces, start, incident, face_normals, out):  # pragma: no cover - compiled
        for t in numba.prange(len(faces)):
            a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
            ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
            wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
            face_normals[t, 0] = uy * wz - uz * wy
            face_normals[t, 1] = uz * wx - ux * wz
            face_normals[t, 2] = ux * wy - uy * wx
        for i in numba.prange(len(start) - 1):
            sx = sy = sz = 0.0
            for p in range(start[i], start[i + 1]):
                t = incident[p]
                sx += face_normals[t, 0]
                sy += face_normals[t, 1]
                sz += face_normals[t, 2]
            norm = max(np.sqrt(sx * sx + sy * sy + sz * sz), 1e-12)
            out[i, 0], out[i, 1], out[i, 2] = sx / norm, sy / norm, sz / norm

    return normals


def project_points(points: NDArray[np.floating], size: tuple[int, int], eye: NDArray[np.floating],
                   centre: NDArray[np.floating], fov_deg: float = CAMERA_FOV_DEG
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Image positions (p, 2) px (x right, y down, origin at the top-left corner) and depths (p,) cm of
    points (p, 3) cm seen by the renders' pinhole camera at ``eye`` looking at ``centre`` (+y up), an
    image ``size`` (w, h) px with a vertical field of view ``fov_deg``."""
    w, h = size
    rot = look_at(np.asarray(eye, np.float64), np.asarray(centre, np.float64), np.array([0.0, 1.0, 0.0]))
    cam = (np.asarray(points, np.float64) - eye) @ rot.T  # camera frame, looking down -z
    depth = -cam[:, 2]
    fpx = (h / 2) / np.tan(np.radians(fov_deg) / 2)
    return np.stack([w / 2 + fpx * cam[:, 0] / depth, h / 2 - fpx * cam[:, 1] / depth], axis=1), depth


def rasterize(vertices: NDArray[np.float64], faces: NDArray[np.int64], colours: NDArray[np.float64],
              size: tuple[int, int], eye: NDArray[np.float64], centre: NDArray[np.float64],
              fov_deg: float = CAMERA_FOV_DEG, background: tuple[float, ...] = BACKGROUND) -> NDArray[np.uint8]:
    """Z-buffered, Gouraud-shaded render (h, w, 3) RGB uint8 of a coloured mesh; back faces culled.
    The triangle loop is compiled (:func:`_fill_triangles`)."""
    import cv2

    w, h = size[0] * SUPERSAMPLE, size[1] * SUPERSAMPLE
    rot = look_at(eye, centre, np.array([0.0, 1.0, 0.0]))
    px, depth = project_points(vertices, (w, h), eye, centre, fov_deg)
    normals = vertex_normals(vertices, faces) @ rot.T
    light = np.clip(normals[:, 2], 0.0, 1.0)  # headlight along the view direction
    shade = np.ascontiguousarray(colours * (AMBIENT + DIFFUSE * light)[:, None], np.float64)
    img = np.empty((h, w, 3))
    img[:] = background[:3]
    zbuf = np.full((h, w), np.inf)
    _fill_triangles(np.ascontiguousarray(px), np.ascontiguousarray(depth), np.ascontiguousarray(faces, np.int64),
                    shade, img, zbuf)
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return cv2.resize(out, size, interpolation=cv2.INTER_AREA)


@functools.cache
def _compiled_fill():
    """The triangle loop, compiled once per process (numba's disk cache across processes)."""
    import numba

    @numba.njit(cache=True, nogil=True)
    def fill(px, depth, faces, shade, img, zbuf):  # pragma: no cover - compiled
        h, w = zbuf.shape
        for t in range(faces.shape[0]):
            i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
            if depth[i0] <= 0 or depth[i1] <= 0 or depth[i2] <= 0:
                continue
            x0, y0, x1, y1, x2, y2 = px[i0, 0], px[i0, 1], px[i1, 0], px[i1, 1], px[i2, 0], px[i2, 1]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            # image y points down, so a counter-clockwise (front-facing) triangle has negative area here
            if area >= -1e-9:
                continue
            lo_x = max(int(np.floor(min(x0, x1, x2))), 0)
            hi_x = min(int(np.ceil(max(x0, x1, x2))), w - 1)
            lo_y = max(int(np.floor(min(y0, y1, y2))), 0)
            hi_y = min(int(np.ceil(max(y0, y1, y2))), h - 1)
            for y in range(lo_y, hi_y + 1):
                qy = y + 0.5
                for x in range(lo_x, hi_x + 1):
                    qx = x + 0.5
                    b0 = ((x1 - qx) * (y2 - qy) - (x2 - qx) * (y1 - qy)) / area
                    b1 = ((x2 - qx) * (y0 - qy) - (x0 - qx) * (y2 - qy)) / area
                    b2 = 1.0 - b0 - b1
                    if b0 < 0 or b1 < 0 or b2 < 0:
                        continue
                    z = b0 * depth[i0] + b1 * depth[i1] + b2 * depth[i2]
                    if z < zbuf[y, x]:
                        zbuf[y, x] = z
                        for c in range(3):
                            img[y, x, c] = b0 * shade[i0, c] + b1 * shade[i1, c] + b2 * shade[i2, c]

    return fill


def _fill_triangles(px, depth, faces, shade, img, zbuf) -> None:
    """Fill the front-facing triangles into ``img``/``zbuf`` in place (compiled; numba's disk cache)."""
    _compiled_fill()(px, depth, faces, shade, img, zbuf)


class MeshRenderer:
    """Renders triangle meshes to RGB images (see the module doc for the back ends)."""

    def __init__(self, size: tuple[int, int] = DEFAULT_SIZE, backend: str | None = None) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.backend = backend or os.environ.get("FACEMORPH_RENDERER", "raster")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        if self.backend == "raster":
            return
        import open3d as o3d

        self._r = _renderer(*self.size)
        self._r.scene.view.set_post_processing(POST_PROCESSING)
        self._o3d = o3d
        self._mat = o3d.visualization.rendering.MaterialRecord()
        self._mat.shader = "defaultLit"

    def render(self, vertices: NDArray[np.floating], faces: NDArray[np.integer],
               colours: NDArray[np.floating] | None = None,
               eye: tuple[float, float, float] = (0.0, 0.0, CAMERA_DISTANCE_CM),
               centre: NDArray[np.floating] | None = None) -> NDArray[np.uint8]:
        """One image (h, w, 3) RGB uint8 of a mesh in cm, seen from ``eye`` (face frame, +z toward it)."""
        v = np.array(vertices, np.float64, order="C")  # a writable copy: Open3D refuses read-only arrays
        if self.backend == "raster":
            c = np.full((len(v), 3), 0.75) if colours is None else np.asarray(colours, np.float64)
            ctr = v.mean(axis=0) if centre is None else np.asarray(centre, np.float64)
            return rasterize(v, np.asarray(faces, np.int64), c, self.size, ctr + np.asarray(eye), ctr)
        o3d = self._o3d
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                         o3d.utility.Vector3iVector(np.array(faces, np.int32, order="C")))
        mesh.compute_vertex_normals()
        c = np.full((len(v), 3), 0.75) if colours is None else np.array(colours, np.float64, order="C")
        mesh.vertex_colors = o3d.utility.Vector3dVector(c)
        scene = self._r.scene
        scene.clear_geometry()
        scene.set_background(list(BACKGROUND))
        scene.add_geometry("mesh", mesh, self._mat)
        ctr = v.mean(axis=0) if centre is None else np.asarray(centre, np.float64)
        self._r.setup_camera(CAMERA_FOV_DEG, ctr, ctr + np.asarray(eye), [0.0, 1.0, 0.0])
        return np.asarray(self._r.render_to_image())[..., :3].copy()


def error_image(renderer: MeshRenderer, vertices: NDArray[np.floating], faces: NDArray[np.integer],
                error_cm: NDArray[np.floating], title: str = "", scale_mm: float = DEFAULT_ERROR_SCALE_MM,
                threshold_mm: float | None = None, colour_map: str = COLOUR_MAPS[0]) -> NDArray[np.uint8]:
    """The mesh coloured by per-vertex error (cm) on a 0-``scale_mm`` scale, with the colour bar (the
    threshold marked) at the right and a title."""
    import cv2

    img = renderer.render(vertices, faces, error_colours(error_cm, scale_mm, colour_map))
    out = np.hstack([img, colour_bar(img.shape[0], scale_mm=scale_mm, threshold_mm=threshold_mm,
                                     colour_map=colour_map)])
    if title:
        cv2.putText(out, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return out


#: The shapes sheet: arrows drawn at the vertices that move more than this share of the sheet's scale,
#: at most SHEET_ARROWS per tile, each SHEET_ARROW_GAIN times the motion (its true length is the colour).
SHEET_ARROW_SHARE = 0.3
SHEET_ARROWS = 40
SHEET_ARROW_GAIN = 2.0


def shape_scale_mm(deltas: NDArray[np.floating]) -> float:
    """The shapes sheet's one displacement scale (mm): the median over shapes of each one's largest
    vertex motion, so that most shapes reach the scale's upper half and the largest (jawOpen's ~4 cm)
    saturate rather than darken the rest."""
    peak = np.linalg.norm(np.asarray(deltas, np.float64), axis=2).max(axis=1) * 10.0
    peak = peak[peak > 0]
    return nice_ceiling(float(np.median(peak))) if len(peak) else 1.0


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= ``x`` > 0 (a scale's label)."""
    exp = 10.0 ** np.floor(np.log10(x))
    return float(next(m * exp for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * exp >= x * (1 - 1e-9)))


def contact_sheet(renderer: MeshRenderer, neutral: NDArray[np.floating], faces: NDArray[np.integer],
                  deltas: NDArray[np.floating], names: list[str], captions: list[str] | None = None,
                  scale_mm: float | None = None, colour_map: str = COLOUR_MAPS[0],
                  columns: int = 6) -> NDArray[np.uint8]:
    """Every shape drawn on the neutral (n, 3) cm, coloured by its displacement magnitude on one
    shared scale (``scale_mm``, default :func:`shape_scale_mm`), with arrows where it moves most
    (exaggerated :data:`SHEET_ARROW_GAIN` times), labelled with its name and a caption (group, peak
    weight); ``deltas`` (k, n, 3) cm (effective: group weights applied). A colour bar ends the sheet."""
    import cv2

    d = np.asarray(deltas, np.float64)
    scale = shape_scale_mm(d) if scale_mm is None else float(scale_mm)
    _check_scale(scale, colour_map)
    v0 = np.asarray(neutral, np.float64)
    centre = v0.mean(axis=0)
    eye = centre + np.array([0.0, 0.0, CAMERA_DISTANCE_CM])
    base, _ = project_points(v0, renderer.size, eye, centre)
    font = cv2.FONT_HERSHEY_SIMPLEX
    tiles = []
    for j, name in enumerate(names):
        mag = np.linalg.norm(d[j], axis=1)  # cm
        img = renderer.render(v0, faces, error_colours(mag, scale, colour_map), centre=centre)
        moving = np.flatnonzero(mag * 10.0 > SHEET_ARROW_SHARE * scale)
        moving = moving[np.argsort(-mag[moving])][:SHEET_ARROWS]
        tip, _ = project_points(v0[moving] + SHEET_ARROW_GAIN * d[j, moving], renderer.size, eye, centre)
        for a, b in zip(base[moving], tip, strict=True):
            cv2.arrowedLine(img, tuple(round(x) for x in a), tuple(round(x) for x in b), (20, 20, 20), 1,
                            cv2.LINE_AA, tipLength=0.25)
        cv2.putText(img, name[:30], (6, 16), font, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        line = f"peak {mag.max() * 10:.1f} mm" + (f"  {captions[j]}" if captions else "")
        cv2.putText(img, line[:48], (6, 32), font, 0.36, (70, 70, 70), 1, cv2.LINE_AA)
        tiles.append(img)
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    cols = min(columns, len(tiles))
    bar = colour_bar(h, 70, scale, None, colour_map)
    cv2.putText(bar, "motion", (2, h - 2), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.full((rows * h, cols * w + bar.shape[1], 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = tile
    sheet[:h, cols * w :] = bar
    return sheet


def shapes_sheet(session, renderer: MeshRenderer | None = None, scale_mm: float | None = None,
                 colour_map: str = COLOUR_MAPS[0]) -> NDArray[np.uint8]:
    """The contact sheet of a session's (or a model's) shapes, each captioned with its vertex group
    and, for a session, its peak weight in the take."""
    model = getattr(session, "model", session)
    if not model.n_shapes:
        raise ValueError("the model has no blendshapes to show")
    groups = [model.group_names[g] for g in model.shape_group]
    weights = getattr(session, "weights", None)
    peaks = None
    if weights is not None and np.isfinite(weights).any():
        peaks = np.nanmax(np.where(np.isfinite(weights), weights, 0.0), axis=0)
    captions = [f"{g}" + ("" if peaks is None else f", take peak {p:.2f}") for g, p in
                zip(groups, peaks if peaks is not None else [None] * len(groups), strict=True)]
    return contact_sheet(renderer or MeshRenderer(), model.neutral, model.faces, model.effective_deltas(),
                         model.names, captions, scale_mm, colour_map)


def frame_error_image(session, i: int, renderer: MeshRenderer, scale_mm: float | None = None,
                      colour_map: str = COLOUR_MAPS[0], title: str | None = None) -> NDArray[np.uint8]:
    """Frame ``i`` of a session with its metric landmarks (``--keep-landmarks``): the captured mesh
    coloured by the fit's per-vertex error, on a 0-``scale_mm`` scale (default twice the take's
    threshold) with the threshold marked."""
    if session.metric is None:
        raise ValueError("the error view needs the captured landmarks: capture with --keep-landmarks")
    threshold = (session.settings or {}).get("threshold_mm")
    scale = error_scale_mm(threshold) if scale_mm is None else float(scale_mm)
    recon = session.model.evaluate(np.nan_to_num(session.weights[i].astype(np.float64)))
    err = np.linalg.norm(session.metric[i] - recon, axis=1)
    title = f"frame {i}: RMS {session.rms_mm[i]:.2f} mm" if title is None else title
    return error_image(renderer, session.metric[i], session.model.faces, err, title, scale, threshold, colour_map)


def _label(img: NDArray[np.uint8], text: str) -> None:
    """A frame's label (its index and time) in the top-left corner, in place."""
    import cv2

    cv2.putText(img, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)


def render_session(session, output, view: str = "error", frames: slice | None = None,
                   size: tuple[int, int] = DEFAULT_SIZE, backend: str | None = None, target=None,
                   scale_mm: float | None = None, colour_map: str = COLOUR_MAPS[0]) -> list:
    """``facemorph render``: error-coloured frames, model reconstructions or the shapes contact sheet.

    ``output`` ending in ``.mp4`` gets a video; anything else is a folder of PNGs. ``view="error"``
    needs the session's metric landmarks (``--keep-landmarks``). ``view="retarget"`` animates
    ``target`` (a BlendshapeModel, e.g. from ``facemorph transfer``) with the session's weights, matched
    by shape name (facemorph.names: ``eyeBlinkLeft`` drives ``EyeBlinkLeft`` and ``eyeBlink_L``).
    """
    from pathlib import Path

    import cv2

    from .preview import VideoWriter

    if view not in VIEWS:
        raise ValueError(f"view: expected one of {VIEWS}, got {view!r}")
    model = session.model
    renderer = MeshRenderer(size, backend)
    out = Path(output)
    if view == "shapes":
        sheet = shapes_sheet(session, renderer, scale_mm, colour_map)
        path = out if out.suffix == ".png" else out / "shapes.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        return [path]
    name_map = None
    if view == "retarget":
        if target is None:
            raise ValueError("view retarget needs a target rig (--target-model)")
        from .names import name_matrix

        name_map = name_matrix(model.names, target.names)  # (t, k): ARKit names in any spelling
        if not name_map.any():
            raise ValueError("the target rig shares no shape name with the session's model")
    if view == "error" and session.metric is None:
        raise ValueError("view error needs the captured landmarks: capture with --keep-landmarks")
    idx = np.arange(session.n_frames)[frames] if frames is not None else np.arange(session.n_frames)
    idx = idx[session.found[idx]]
    if not len(idx):
        raise ValueError("no frame with a face in the requested range")
    video = out.suffix == ".mp4"
    writer = None
    written = []
    if not video:
        out.mkdir(parents=True, exist_ok=True)
    try:
        for i in idx:
            weights = np.nan_to_num(session.weights[i].astype(np.float64))
            recon = model.evaluate(weights)
            t = float(session.timestamps[i] - session.timestamps[0])
            if name_map is not None:
                tv = target.evaluate(np.clip(name_map @ weights, 0.0, 1.0))
                # frame the target by its height (the default camera frames an 18 cm face)
                img = renderer.render(tv, target.faces, eye=(0.0, 0.0, CAMERA_DISTANCE_CM * np.ptp(tv[:, 1]) / 18.0))
                _label(img, f"frame {i}  {t:.2f} s")
            elif view == "error":
                img = frame_error_image(session, int(i), renderer, scale_mm, colour_map,
                                        title=f"frame {i}  {t:.2f} s: RMS {session.rms_mm[i]:.2f} mm")
            else:
                img = renderer.render(recon, model.faces)
                _label(img, f"frame {i}  {t:.2f} s")
            if video:
                if writer is None:
                    fps = 1.0 / np.median(np.diff(session.timestamps)) if session.n_frames > 1 else 30.0
                    writer = VideoWriter(out, fps, (img.shape[1], img.shape[0]))
                writer.write(img)
            else:
                path = out / f"{view}_{i:05d}.png"
                cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                written.append(path)
    finally:
        if writer is not None:
            writer.close()
    return [out] if video else written


VIEWS = ("error", "model", "shapes", "retarget")


def _nice_step(span: float, ticks: int = 5) -> float:
    raw = span / max(ticks, 1)
    mag = 10.0 ** np.floor(np.log10(raw)) if raw > 0 else 1.0
    return float(min((m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0)), key=lambda v: abs(v - raw)))


#: The error plot's colours (RGB): the fit's RMS, the growth signal, the threshold, a shape added
#: (those of the demo's matplotlib figure).
PLOT_RMS_RGB, PLOT_SIGNAL_RGB = (31, 78, 153), (127, 140, 141)
PLOT_THRESHOLD_RGB, PLOT_ADDED_RGB = (192, 57, 43), (230, 126, 34)


def error_plot_image(times_s: NDArray[np.floating], rms_mm: NDArray[np.floating], added_s: NDArray[np.floating],
                     threshold_mm: float, size: tuple[int, int] = (320, 200),
                     signal_mm: NDArray[np.floating] | None = None) -> NDArray[np.uint8]:
    """The error over time (the paper's Figure 10) as an RGB image (h, w, 3) uint8 of ``size`` (w, h):
    the RMS error (mm, blue), the threshold (dashed red) and a marker where each shape was added
    (orange). ``signal_mm`` (same length as ``times_s``, NaN where none): what the growth compared
    with the threshold (the expression the model missed, mm, grey); the markers then sit on it, where
    it crossed. Drawn with OpenCV in about a millisecond (a matplotlib figure took ~250 ms, which capped
    the studio's display rate); any thread may call it."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 34, 6, 6, 20
    pw, ph = w - left - right, h - top - bottom
    t = np.asarray(times_s, np.float64)
    y = np.asarray(rms_mm, np.float64)
    sig = None if signal_mm is None else np.asarray(signal_mm, np.float64)
    if sig is not None and sig.shape != t.shape:
        raise ValueError(f"signal_mm: expected {t.shape} like times_s, got {sig.shape}")
    t0, t1 = (t[0], max(t[-1], t[0] + 1.0)) if len(t) else (0.0, 1.0)
    finite = np.concatenate([y, sig if sig is not None else y[:0]])
    finite = finite[np.isfinite(finite)]
    ymax = max(2.0 * threshold_mm, float(finite.max()) * 1.1 if len(finite) else 0.0, 1e-3)

    def px(tt, yy):
        return (left + (np.asarray(tt) - t0) / (t1 - t0) * pw, top + ph - np.asarray(yy) / ymax * ph)

    font, grey, ink = cv2.FONT_HERSHEY_SIMPLEX, (225, 225, 225), (60, 60, 60)
    step = _nice_step(ymax)
    for v in np.arange(0.0, ymax + 1e-9, step):
        yy = int(np.rint(px(t0, v)[1]))
        cv2.line(img, (left, yy), (left + pw, yy), grey, 1)
        cv2.putText(img, f"{v:g}", (2, yy + 4), font, 0.32, ink, 1, cv2.LINE_AA)
    tstep = _nice_step(t1 - t0)
    for v in np.arange(np.ceil(t0 / tstep) * tstep, t1 + 1e-9, tstep):
        xx = int(np.rint(px(v, 0)[0]))
        cv2.line(img, (xx, top), (xx, top + ph), grey, 1)
        cv2.putText(img, f"{v:g}", (xx - 6, h - 7), font, 0.32, ink, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (150, 150, 150), 1)
    ty = int(np.rint(px(t0, threshold_mm)[1]))
    for xx in range(left, left + pw, 8):  # dashed
        cv2.line(img, (xx, ty), (min(xx + 4, left + pw), ty), PLOT_THRESHOLD_RGB, 1)
    curves = [(y, PLOT_RMS_RGB)] if sig is None else [(sig, PLOT_SIGNAL_RGB), (y, PLOT_RMS_RGB)]
    for values, colour in curves:  # the RMS drawn last, on top
        ok = np.isfinite(values)
        if ok.sum() > 1:
            xs, ys = px(t[ok], np.minimum(values[ok], ymax))
            pts = np.round(np.c_[xs, ys] * 16).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA, shift=4)
    added = np.asarray(added_s, np.float64)
    # the markers sit on the signal that crossed the threshold, when there is one
    on = sig if sig is not None and np.isfinite(sig).any() else y
    if len(added) and len(t):
        ya = np.interp(added, t, np.nan_to_num(on)) if len(t) > 1 else np.full(len(added), np.nan_to_num(on[0]))
        for xx, yy in zip(*px(added, np.minimum(ya, ymax)), strict=True):
            tri = np.array([[xx - 4, yy - 7], [xx + 4, yy - 7], [xx, yy]], np.int32)
            cv2.fillPoly(img, [tri], PLOT_ADDED_RGB, cv2.LINE_AA)
    return img
