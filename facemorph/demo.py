"""The embedded default: a synthetic expressive clip made from a real photo, then the full capture.

The clip: scikit-image's astronaut photo (public domain, in the wheel) with its face warped by known
expression fields (mouth opening, smile, brow raise, blinks) applied to its own metric landmarks,
plus a small head motion. Each frame's target landmarks are projected with the photo's camera; the
image is warped by a thin-plate spline from the target landmarks back to the photo's, and an opened
mouth is filled with a dark interior. The known per-frame field weights are the ground truth.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .canonical import load_canonical_face
from .geometry import FaceGeometry
from .synthetic import expression_fields

log = logging.getLogger(__name__)

DEMO_FPS = 30.0
#: Expression fields of the demo, and the gain on each synthetic field (the astronaut already smiles,
#: so her smile needs a stronger push to read).
DEMO_FIELDS = {"jaw_open": 1.0, "smile": 1.5, "brow_raise": 1.0, "blink": 1.0}
#: Side of the demo clip (pixels): the photo is framed on the face, so expressions read clearly.
DEMO_SIZE_PX = 480
#: Warp grid step (pixels): the spline is evaluated on this grid and upsampled.
WARP_STEP_PX = 8


#: The demo's gaze segments (radians, facemorph.gaze conventions: yaw > 0 toward the subject's left,
#: pitch > 0 down), relative to looking at the camera: left, right, up, down.
DEMO_LOOKS = ((0.35, 0.0), (-0.35, 0.0), (0.0, -0.25), (0.0, 0.25))


@dataclass
class DemoClip:
    """``frames`` (T, h, w, 3) RGB uint8; ``weights`` (T, 4) ground-truth field weights in [0, 1];
    ``names`` the fields; ``gaze`` (T, 2, 2) the true gaze per eye (the subject's left, right) as
    (yaw, pitch) radians in the face frame (facemorph.gaze); ``fps``."""

    frames: NDArray[np.uint8]
    weights: NDArray[np.float64]
    names: list[str]
    fps: float
    gaze: NDArray[np.float64] | None = None


def demo_schedule(fps: float = DEMO_FPS) -> tuple[NDArray[np.float64], list[str]]:
    """(T, 4) weights: 2 s neutral, each field alone twice (rise, hold, fall), then two combinations,
    then 4 s of neutral face while the eyes look around (:func:`demo_looks`)."""
    names = list(DEMO_FIELDS)

    def bump(n: int) -> NDArray[np.float64]:
        return np.sin(np.linspace(0, np.pi, n)) ** 2

    segs = [np.zeros((int(2.0 * fps), 4))]
    for rep in range(2):
        for j in range(4):
            n = int((0.8 if names[j] == "blink" else 1.2) * fps)
            seg = np.zeros((n, 4))
            seg[:, j] = bump(n) * (1.0 if rep == 0 else 0.7)
            segs += [seg, np.zeros((int(0.3 * fps), 4))]
    for combo in ((0, 2), (1, 3)):
        n = int(1.2 * fps)
        seg = np.zeros((n, 4))
        for j in combo:
            seg[:, j] = bump(n)
        segs += [seg, np.zeros((int(0.3 * fps), 4))]
    segs.append(np.zeros((len(DEMO_LOOKS) * int(1.0 * fps), 4)))
    return np.concatenate(segs), names


def demo_looks(t: int, fps: float = DEMO_FPS) -> NDArray[np.float64]:
    """(t, 2) gaze offsets (yaw, pitch) in radians from looking at the camera: zero, then the last
    ``len(DEMO_LOOKS)`` seconds look left, right, up and down in turn (smooth 1 s bumps)."""
    out = np.zeros((t, 2))
    n = int(1.0 * fps)
    start = t - len(DEMO_LOOKS) * n
    bump = np.sin(np.linspace(0, np.pi, n)) ** 2
    for j, look in enumerate(DEMO_LOOKS):
        out[start + j * n : start + (j + 1) * n] = bump[:, None] * np.asarray(look)
    return out


def _field_stack() -> NDArray[np.float64]:
    f = expression_fields()
    gain = np.array(list(DEMO_FIELDS.values()))[:, None, None]
    return gain * np.stack([f["jaw_open"], f["smile_left"] + f["smile_right"], f["brow_raise"],
                            f["blink_left"] + f["blink_right"]])


def demo_photo(size: int = DEMO_SIZE_PX) -> NDArray[np.uint8]:
    """The astronaut photo framed on her face (2x the face box), resized to ``size`` square."""
    import cv2

    from .landmarks import FaceTracker
    from .sources import sample_image

    image = sample_image("astronaut")
    det = FaceTracker().detect(image)[0]
    half = 1.0 * float(det.size.max())
    cx, cy = det.center
    x0, y0 = int(max(cx - half, 0)), int(max(cy - half * 0.9, 0))
    x1, y1 = int(min(x0 + 2 * half, image.shape[1])), int(min(y0 + 2 * half, image.shape[0]))
    return cv2.resize(np.ascontiguousarray(image[y0:y1, x0:x1]), (size, size), interpolation=cv2.INTER_CUBIC)


class ThinPlateWarp:
    """A thin-plate spline with fixed centres, factorised once: per frame one solve and one product.

    ``field(values)`` takes (c, 2) values at the centres and returns the (gh, gw, 2) interpolant on
    the grid given at construction.
    """

    def __init__(self, centres: NDArray[np.float64], grid: NDArray[np.float64], smoothing: float = 1.0) -> None:
        from scipy.linalg import lu_factor, lu_solve

        def kernel(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
            r2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(r2 > 0, 0.5 * r2 * np.log(r2), 0.0)

        c = len(centres)
        p = np.hstack([np.ones((c, 1)), centres])
        system = np.zeros((c + 3, c + 3))
        system[:c, :c] = kernel(centres, centres) + smoothing * np.eye(c)
        system[:c, c:] = p
        system[c:, :c] = p.T
        # the right-hand side is zero in its last three rows: fold the solve into one (grid, c) operator
        inv = lu_solve(lu_factor(system), np.eye(c + 3)[:, :c])
        self._op = np.hstack([kernel(grid, centres), np.ones((len(grid), 1)), grid]) @ inv

    def field(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        return self._op @ values


def make_demo_clip(image: NDArray[np.uint8] | None = None, fps: float = DEMO_FPS, seed: int = 0) -> DemoClip:
    """Synthesise the demo clip (see the module doc)."""
    import cv2

    from .gaze import EYES, IRIS_ROWS, calibrate_eyes, gaze_angles, gaze_rotation
    from .landmarks import FaceTracker

    image = demo_photo() if image is None else image
    h, w = image.shape[:2]
    lm0 = FaceTracker()(image).landmarks.astype(np.float64)
    if not np.isfinite(lm0).all():
        raise ValueError("image: no face found to animate")
    geom = FaceGeometry(w, h)
    g0 = geom.solve_sequence(lm0)
    m0, pose0 = g0.metric[0], g0.pose[0]
    weights, names = demo_schedule(fps)
    fields = _field_stack()
    t = len(weights)
    # the eyes: the photo looks at the camera; the schedule turns both eyes about their centres from
    # there, carrying the photo's own iris points (so the iris keeps its size in the image)
    eyes = calibrate_eyes(g0.iris, g0.pose)
    rest = gaze_angles(g0.iris[0], eyes)
    gaze = rest[None] + demo_looks(t, fps)[:, None, :]
    turn = gaze_rotation(gaze[..., 0], gaze[..., 1]) @ np.swapaxes(gaze_rotation(rest[:, 0], rest[:, 1]), -1, -2)
    iris_t = np.empty((t, 10, 3))
    for e, side in enumerate(EYES):
        rel = g0.iris[0, IRIS_ROWS[side]] - eyes.centres[e]
        iris_t[:, IRIS_ROWS[side]] = np.einsum("tij,kj->tki", turn[:, e], rel) + eyes.centres[e]
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    inner = load_canonical_face().regions["lips_inner"]
    # border anchors keep the background still
    ex, ey = np.linspace(0, w, 9), np.linspace(0, h, 9)
    border = np.array([(x, y) for x in ex for y in (0, h)] + [(x, y) for y in ey[1:-1] for x in (0, w)], np.float64)
    # coarse grid at the centres of WARP_STEP_PX cells (continuous coordinates, pixel centres at +0.5),
    # which is where cv2.resize puts a coarse sample when it upsamples by WARP_STEP_PX
    step = WARP_STEP_PX
    gh, gw = -(-h // step), -(-w // step)
    gy, gx = np.mgrid[0:gh, 0:gw].astype(np.float64) * step + step / 2.0
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    mesh = slice(0, len(m0))
    centres = np.vstack([lm0[mesh, :2], border])
    warp = ThinPlateWarp(centres, grid, smoothing=0.1)
    regions = load_canonical_face().regions
    contours = [regions[f"{side}_eye_contour"] for side in EYES]
    # lid skin colour: a patch of the photo halfway between each upper lid and its brow
    lids = []
    for side in ("left", "right"):
        lid_c = lm0[regions[f"{side}_eye_upper_lid"], :2].mean(axis=0)
        mid = (lid_c + lm0[regions[f"{side}_eyebrow"], :2].mean(axis=0)) / 2
        x, y = int(mid[0]), int(mid[1])
        lids.append(np.median(image[y - 2 : y + 3, x - 3 : x + 4].reshape(-1, 3), axis=0).astype(np.float32))
    gxf, gyf = gx.astype(np.float32), gy.astype(np.float32)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    frames = np.empty((t, h, w, 3), np.uint8)
    for i in range(t):
        ts = i / fps
        m = m0 + np.tensordot(weights[i], fields, axes=1)
        rot = Rotation.from_euler("yxz", [6 * np.sin(0.7 * ts + phase[0]), 3 * np.sin(0.9 * ts + phase[1]),
                                          2 * np.sin(0.5 * ts + phase[2])], degrees=True).as_matrix()
        pose = pose0.copy()
        pose[:3, :3] = pose0[:3, :3] @ rot
        pose[:3, 3] += [0.6 * np.sin(0.4 * ts), 0.3 * np.sin(0.6 * ts), 0.0]
        target = geom.project(m, pose)[:, :2]
        opened = geom.project(m - weights[i, 3] * fields[3], pose)[:, :2] if weights[i, 3] > 0.05 else target
        # forward motion of the photo's points, interpolated over the image; the backward map
        # (output pixel -> photo pixel) is its fixed-point inverse, src = x - d(src)
        motion = np.vstack([target - lm0[mesh, :2], np.zeros_like(border)])
        d = warp.field(motion).reshape(gh, gw, 2).astype(np.float32)
        # backward map by fixed point on the coarse grid: src = g - d(src); lookups in grid units
        bx, by = d[..., 0].copy(), d[..., 1].copy()
        for _ in range(3):
            ux, uy = (gxf - bx - step / 2.0) / step, (gyf - by - step / 2.0) / step
            bx = cv2.remap(d[..., 0], ux, uy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            by = cv2.remap(d[..., 1], ux, uy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # upsample the backward displacement; cv2 maps want source pixel indices (centres at integers)
        fx = xs - cv2.resize(bx, (gw * step, gh * step), interpolation=cv2.INTER_LINEAR)[:h, :w]
        fy = ys - cv2.resize(by, (gw * step, gh * step), interpolation=cv2.INTER_LINEAR)[:h, :w]
        out = cv2.remap(image, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out = _turn_eyes(out, geom.project(iris_t[i], pose)[:, :2], geom.project(g0.iris[0], pose)[:, :2],
                         [target[c] for c in contours])
        if weights[i, 0] > 0.05:  # an open mouth shows its dark interior
            out = _cover(out, target[inner], np.array([40, 18, 20], np.float32), min(1.0, 3 * weights[i, 0]))
        if weights[i, 3] > 0.05:  # closing lids: the lid's own skin slides down over the eye
            alpha = float(np.clip(1.6 * weights[i, 3], 0, 1))
            for side, eye, lid in zip(EYES, contours, lids, strict=True):
                ring = opened[eye]
                lower = opened[regions[f"{side}_eye_lower_lid"]]
                upper = opened[regions[f"{side}_eye_upper_lid"]]
                height = float(np.median(lower[:, 1]) - np.median(upper[:, 1]))
                skin = _shifted(out, ring, 1.15 * height)
                out = _cover(out, ring, skin, alpha)
                out = _cover(out, ring, lid, 0.25 * alpha)  # evens the copied skin's shading a little
        if weights[i, 3] > 0.3:  # the lashes where the lids meet
            lash = tuple(float(c) for c in np.array([30, 20, 18]) * min(1.0, 1.6 * weights[i, 3]))
            for side in EYES:
                lid_line = np.round((target[regions[f"{side}_eye_upper_lid"]] + [0.0, 1.0] - 0.5) * 4).astype(np.int32)
                cv2.polylines(out, [lid_line], False, lash, 3, cv2.LINE_AA, shift=2)
        frames[i] = out
    return DemoClip(frames, weights, names, fps, gaze)


def _cover(image: NDArray[np.uint8], ring: NDArray[np.float64], fill, alpha: float) -> NDArray[np.uint8]:
    """Blend ``fill`` (an RGB colour, or an image of the same size) over the polygon ``ring`` (c, 2) px,
    with a soft edge a pixel wider than the ring (so no rim of the open eye or mouth shows)."""
    import cv2

    h, w = image.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round((ring - 0.5) * 4).astype(np.int32)], 255, cv2.LINE_AA, shift=2)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    a = cv2.GaussianBlur(mask, (5, 5), 0)[..., None].astype(np.float32) / 255.0 * alpha
    return (image * (1 - a) + np.asarray(fill, np.float32) * a).astype(np.uint8)


def _shifted(image: NDArray[np.uint8], ring: NDArray[np.float64], up_px: float) -> NDArray[np.uint8]:
    """The image moved down by ``up_px`` around the polygon ``ring``: what lies above it, brought over it
    (the lid skin above an eye, for a closed lid)."""
    import cv2

    m = np.float32([[1, 0, 0], [0, 1, up_px]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]), borderMode=cv2.BORDER_REFLECT)


def _turn_eyes(image: NDArray[np.uint8], iris_px: NDArray[np.float64], rest_px: NDArray[np.float64],
               openings: list[NDArray[np.float64]]) -> NDArray[np.uint8]:
    """Move each iris inside its eye opening: pixels within the opening (target lid contour, (c, 2)
    px) are taken from ``iris - rest`` back, fully over the iris and fading to nothing 1.8 iris radii
    out, so the iris slides over the white and under the lids. ``iris_px``/``rest_px`` are the (10, 2)
    iris points (network order) where the gaze puts them and where the rest gaze would."""
    import cv2

    from .gaze import EYES, IRIS_ROWS

    out = image.copy()
    h, w = image.shape[:2]
    for side, opening in zip(EYES, openings, strict=True):
        rows = IRIS_ROWS[side]
        c, c0 = iris_px[rows][0], rest_px[rows][0]
        d = c - c0
        r_iris = float(np.linalg.norm(iris_px[rows][1:] - c, axis=1).mean())
        if np.hypot(*d) < 0.05 or r_iris < 1.0:
            continue
        x0, y0 = np.floor(opening.min(axis=0) - 2).astype(int).clip(0)
        x1, y1 = np.minimum(np.ceil(opening.max(axis=0) + 2).astype(int), [w, h])
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        u = np.clip((np.hypot(xs - c[0], ys - c[1]) - r_iris) / (0.8 * r_iris), 0.0, 1.0)
        fall = (1.0 - u**2) ** 2
        mapx, mapy = xs - d[0] * fall - 0.5, ys - d[1] * fall - 0.5
        moved = cv2.remap(image, mapx.astype(np.float32), mapy.astype(np.float32), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)
        mask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [np.round((opening - 0.5) * 4).astype(np.int32)], 255, cv2.LINE_AA, shift=2)
        a = cv2.GaussianBlur(mask, (3, 3), 0)[y0:y1, x0:x1, None].astype(np.float32) / 255.0
        out[y0:y1, x0:x1] = (out[y0:y1, x0:x1] * (1 - a) + moved * a).astype(np.uint8)
    return out


def write_clip(path: Path, clip: DemoClip) -> Path:
    from .preview import VideoWriter

    h, w = clip.frames.shape[1:3]
    with VideoWriter(path, clip.fps, (w, h)) as writer:
        for f in clip.frames:
            writer.write(f)
    return path


def plot_error(session, path: Path, threshold_mm: float) -> Path:
    """The paper's Figure 10: RMS error per frame, the threshold, and where shapes were added."""
    from .figures import figure, save_png
    from .render import PLOT_ADDED_RGB, PLOT_RMS_RGB, PLOT_SIGNAL_RGB, PLOT_THRESHOLD_RGB

    def rgb(c: tuple[int, int, int]) -> tuple[float, ...]:
        return tuple(x / 255.0 for x in c)

    t = session.timestamps - session.timestamps[0]
    fig, ax = figure((9, 3.2))
    signal = session.signal_mm if session.signal_mm is not None else session.rms_mm
    ax.plot(t, signal, lw=1.0, color=rgb(PLOT_SIGNAL_RGB), label="missed expression at capture (mm)")
    ax.plot(t, session.rms_mm, lw=1.2, color=rgb(PLOT_RMS_RGB), label="fit RMS, final model (mm)")
    ax.axhline(threshold_mm, color=rgb(PLOT_THRESHOLD_RGB), ls="--", lw=1, label=f"threshold {threshold_mm:g} mm")
    added = np.asarray(session.added_at, int)
    added = added[(added >= 0) & (added < len(t))]
    if len(added):
        ax.plot(t[added], signal[added], "v", color=rgb(PLOT_ADDED_RGB), ms=5, label="shape added")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS error (mm)")
    ax.set_title(session.shapes_line())
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def run_demo(out: Path, on_progress=None) -> dict:
    """The README's main job: make the clip, capture it, and write the results into ``out``.

    Writes ``clip.mp4``, ``session.npz``, ``demo.glb`` (glTF 2.0: shapes and animation),
    ``error.png`` (error over time), ``renders/*.png``
    (error-coloured frames at each expression's peak) and ``shapes.png`` (every blendshape), and
    returns a summary naming them.
    """
    import cv2

    from .capture import CaptureSettings, capture
    from .render import MeshRenderer, frame_error_image, shapes_sheet

    out = Path(out)
    (out / "renders").mkdir(parents=True, exist_ok=True)
    clip = make_demo_clip()
    clip_path = write_clip(out / "clip.mp4", clip)
    settings = CaptureSettings(keep_landmarks=True)
    session = capture(clip_path, out / "session.npz", settings, on_frame=on_progress)
    from .export import write_session_glb

    wrote = [clip_path, out / "session.npz", plot_error(session, out / "error.png", settings.threshold_mm),
             write_session_glb(out / "demo.glb", session)]
    renderer = MeshRenderer()
    model = session.model
    frames = {"neutral": int(session.neutral_frames[0]) if len(session.neutral_frames) else 0}
    for j, name in enumerate(clip.names):
        frames[name] = int(np.argmax(clip.weights[:, j]))
    for name, i in frames.items():
        if not session.found[i]:
            continue
        img = frame_error_image(session, i, renderer, title=f"frame {i} ({name}): RMS {session.rms_mm[i]:.2f} mm")
        path = out / "renders" / f"error_{i:04d}_{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        wrote.append(path)
    if model.n_shapes:
        sheet = shapes_sheet(session, renderer)
        cv2.imwrite(str(out / "shapes.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        wrote.append(out / "shapes.png")
    summary = session.summary()
    summary["wrote"] = [str(p) for p in wrote]
    summary["fps"] = session.provenance.get("stats", {}).get("fps")
    return summary
