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

Error colours follow the paper's Figure 11: dark blue at 0 to bright red at ``ERROR_SCALE_CM``
(1 cm) or more, through the jet colour map, with a colour bar.
"""

from __future__ import annotations

import functools
import logging
import os

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

#: Error at which the colour scale saturates (cm): the paper's Figure 11.
ERROR_SCALE_CM = 1.0
BACKGROUND = (1.0, 1.0, 1.0, 1.0)
DEFAULT_SIZE = (480, 360)
POST_PROCESSING = True
#: Camera: vertical field of view (degrees) and distance (cm) framing a ~18 cm face.
CAMERA_FOV_DEG = 30.0
CAMERA_DISTANCE_CM = 45.0


def error_colours(error_cm: NDArray[np.floating], scale_cm: float = ERROR_SCALE_CM) -> NDArray[np.float64]:
    """(n, 3) RGB in [0, 1] for per-vertex errors (cm): jet from dark blue (0) to bright red (>= scale)."""
    from matplotlib import colormaps

    u = np.clip(np.nan_to_num(np.asarray(error_cm, np.float64), nan=0.0) / scale_cm, 0.0, 1.0)
    return colormaps["jet"](u)[:, :3]


def colour_bar(height: int, width: int = 70, scale_cm: float = ERROR_SCALE_CM) -> NDArray[np.uint8]:
    """A vertical colour bar image (height, width, 3) RGB uint8, labelled in mm, 0 at the bottom."""
    import cv2

    bar = np.full((height, width, 3), 255, np.uint8)
    top, bottom = 14, height - 14
    vals = np.linspace(1.0, 0.0, bottom - top)
    bar[top:bottom, 6:24] = (error_colours(vals * scale_cm, scale_cm) * 255).astype(np.uint8)[:, None, :]
    for frac in (0.0, 0.5, 1.0):
        y = int(bottom - frac * (bottom - top))
        label = f"{frac * scale_cm * 10:.0f}{'+' if frac == 1.0 else ''} mm"
        cv2.putText(bar, label, (27, min(max(y + 4, 10), height - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1,
                    cv2.LINE_AA)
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


def vertex_normals(v: NDArray[np.float64], f: NDArray[np.int64]) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals (n, 3)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def rasterize(vertices: NDArray[np.float64], faces: NDArray[np.int64], colours: NDArray[np.float64],
              size: tuple[int, int], eye: NDArray[np.float64], centre: NDArray[np.float64],
              fov_deg: float = CAMERA_FOV_DEG, background: tuple[float, ...] = BACKGROUND) -> NDArray[np.uint8]:
    """Z-buffered, Gouraud-shaded render (h, w, 3) RGB uint8 of a coloured mesh; back faces culled."""
    import cv2

    w, h = size[0] * SUPERSAMPLE, size[1] * SUPERSAMPLE
    rot = look_at(eye, centre, np.array([0.0, 1.0, 0.0]))
    cam = (vertices - eye) @ rot.T  # camera frame, looking down -z
    depth = -cam[:, 2]
    fpx = (h / 2) / np.tan(np.radians(fov_deg) / 2)
    px = np.stack([w / 2 + fpx * cam[:, 0] / depth, h / 2 - fpx * cam[:, 1] / depth], axis=1)
    normals = vertex_normals(vertices, faces) @ rot.T
    light = np.clip(normals[:, 2], 0.0, 1.0)  # headlight along the view direction
    shade = colours * (AMBIENT + DIFFUSE * light)[:, None]
    img = np.empty((h, w, 3))
    img[:] = background[:3]
    zbuf = np.full((h, w), np.inf)
    tri = px[faces]
    area = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - (tri[:, 2, 0] - tri[:, 0, 0]) * (
        tri[:, 1, 1] - tri[:, 0, 1])
    # image y points down, so a counter-clockwise (front-facing) triangle has negative area here
    for t in np.flatnonzero((area < -1e-9) & (depth[faces].min(axis=1) > 0)):
        p = tri[t]
        x0, x1 = int(max(np.floor(p[:, 0].min()), 0)), int(min(np.ceil(p[:, 0].max()), w - 1))
        y0, y1 = int(max(np.floor(p[:, 1].min()), 0)), int(min(np.ceil(p[:, 1].max()), h - 1))
        if x0 > x1 or y0 > y1:
            continue
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        qx, qy = xs + 0.5, ys + 0.5
        a = area[t]
        b0 = ((p[1, 0] - qx) * (p[2, 1] - qy) - (p[2, 0] - qx) * (p[1, 1] - qy)) / a
        b1 = ((p[2, 0] - qx) * (p[0, 1] - qy) - (p[0, 0] - qx) * (p[2, 1] - qy)) / a
        b2 = 1.0 - b0 - b1
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        if not inside.any():
            continue
        idx = faces[t]
        z = b0 * depth[idx[0]] + b1 * depth[idx[1]] + b2 * depth[idx[2]]
        sub = zbuf[y0 : y1 + 1, x0 : x1 + 1]
        win = inside & (z < sub)
        sub[win] = z[win]
        col = b0[..., None] * shade[idx[0]] + b1[..., None] * shade[idx[1]] + b2[..., None] * shade[idx[2]]
        img[y0 : y1 + 1, x0 : x1 + 1][win] = col[win]
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return cv2.resize(out, size, interpolation=cv2.INTER_AREA)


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
                error_cm: NDArray[np.floating], title: str = "") -> NDArray[np.uint8]:
    """The mesh coloured by per-vertex error, with the colour bar at the right and a title."""
    import cv2

    img = renderer.render(vertices, faces, error_colours(error_cm))
    out = np.hstack([img, colour_bar(img.shape[0])])
    if title:
        cv2.putText(out, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return out


def contact_sheet(renderer: MeshRenderer, neutral: NDArray[np.floating], faces: NDArray[np.integer],
                  shapes: NDArray[np.floating], names: list[str], columns: int = 6) -> NDArray[np.uint8]:
    """The neutral and every shape at weight 1 (``shapes`` (k, n, 3) full positions), labelled, in a grid."""
    import cv2

    centre = np.asarray(neutral).mean(axis=0)
    tiles = []
    for verts, name in [(neutral, "neutral"), *zip(shapes, names, strict=True)]:
        img = renderer.render(verts, faces, centre=centre)
        cv2.putText(img, name[:28], (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
        tiles.append(img)
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * h, min(columns, len(tiles)) * w, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = tile
    return sheet


def render_session(session, output, view: str = "error", frames: slice | None = None,
                   size: tuple[int, int] = DEFAULT_SIZE, backend: str | None = None, target=None) -> list:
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
        if not model.n_shapes:
            raise ValueError("the session's model has no blendshapes to show")
        shapes = model.neutral + model.effective_deltas()
        sheet = contact_sheet(renderer, model.neutral, model.faces, shapes, model.names)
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
            if name_map is not None:
                tv = target.evaluate(np.clip(name_map @ weights, 0.0, 1.0))
                # frame the target by its height (the default camera frames an 18 cm face)
                img = renderer.render(tv, target.faces, eye=(0.0, 0.0, CAMERA_DISTANCE_CM * np.ptp(tv[:, 1]) / 18.0))
            elif view == "error":
                err = np.linalg.norm(session.metric[i] - recon, axis=1)
                title = f"frame {i}: RMS {session.rms_mm[i]:.2f} mm"
                img = error_image(renderer, session.metric[i], model.faces, err, title)
            else:
                img = renderer.render(recon, model.faces)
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


def error_plot_image(times_s: NDArray[np.floating], rms_mm: NDArray[np.floating], added_s: NDArray[np.floating],
                     threshold_mm: float, size: tuple[int, int] = (320, 200)) -> NDArray[np.uint8]:
    """The error over time (the paper's Figure 10) as an RGB image (h, w, 3) uint8 of ``size`` (w, h):
    the RMS error (mm, blue), the threshold (dashed red) and a marker where each shape was added
    (orange). Drawn with OpenCV in about a millisecond (a matplotlib figure took ~250 ms, which capped
    the studio's display rate); any thread may call it."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 34, 6, 6, 20
    pw, ph = w - left - right, h - top - bottom
    t = np.asarray(times_s, np.float64)
    y = np.asarray(rms_mm, np.float64)
    t0, t1 = (t[0], max(t[-1], t[0] + 1.0)) if len(t) else (0.0, 1.0)
    finite = y[np.isfinite(y)]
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
        cv2.line(img, (xx, ty), (min(xx + 4, left + pw), ty), (192, 57, 43), 1)
    if len(t) > 1:
        ok = np.isfinite(y)
        xs, ys = px(t[ok], np.minimum(y[ok], ymax))
        pts = np.round(np.c_[xs, ys] * 16).astype(np.int32)
        cv2.polylines(img, [pts], False, (31, 78, 153), 1, cv2.LINE_AA, shift=4)
    added = np.asarray(added_s, np.float64)
    if len(added) and len(t):
        ya = np.interp(added, t, np.nan_to_num(y)) if len(t) > 1 else np.full(len(added), np.nan_to_num(y[0]))
        for xx, yy in zip(*px(added, np.minimum(ya, ymax)), strict=True):
            tri = np.array([[xx - 4, yy - 7], [xx + 4, yy - 7], [xx, yy]], np.int32)
            cv2.fillPoly(img, [tri], (230, 126, 34), cv2.LINE_AA)
    return img
