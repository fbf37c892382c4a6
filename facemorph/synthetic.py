"""Synthetic faces and performances with known ground truth, for tests, demos and benchmarks.

Expression fields are smooth displacement fields (cm) on the canonical face, driven by its regions:
``jaw_open``, ``smile_left``, ``smile_right``, ``brow_raise``, ``blink_left``, ``blink_right`` and
``pucker``. A performance is ``neutral + sum_j w_j(t) * field_j`` with sparse, smooth weight
trajectories in [0, 1] plus Gaussian landmark noise, and an optional head motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .canonical import NUM_VERTICES, load_canonical_face

#: The outer and inner mouth corners (landmark indices), shared by the upper and lower lip regions.
MOUTH_CORNERS = (61, 291, 78, 308)
FIELD_NAMES = ("jaw_open", "smile_left", "smile_right", "brow_raise", "blink_left", "blink_right", "pucker")


def _falloff(d: NDArray[np.float64], radius: float) -> NDArray[np.float64]:
    """Smooth bump: 1 at d = 0, 0 for d >= radius (C1)."""
    u = np.clip(d / radius, 0.0, 1.0)
    return (1 - u**2) ** 2


def expression_fields() -> dict[str, NDArray[np.float64]]:
    """The named displacement fields (468, 3), cm, on the canonical face."""
    face = load_canonical_face()
    v = face.vertices
    r = face.regions
    fields: dict[str, NDArray[np.float64]] = {}
    mouth_y = v[[61, 291], 1].mean()
    lower_lip = face.region_mask("lower_lip")
    below = np.clip((mouth_y - v[:, 1]) / 1.0, 0, 1) * _falloff(np.abs(v[:, 0]), 7.5)
    below[lower_lip] = 1.0
    # the mouth corners belong to both lips: they drop half way, as a real jaw opens
    below[list(MOUTH_CORNERS)] = 0.5
    jaw = np.zeros_like(v)
    jaw[:, 1] = -1.5 * below
    jaw[:, 2] = -0.3 * below
    fields["jaw_open"] = jaw
    for side, corner in (("left", 291), ("right", 61)):
        d = np.linalg.norm(v - v[corner], axis=1)
        w = _falloff(d, 2.5)
        f = np.zeros_like(v)
        f[:, 1] = 0.5 * w
        f[:, 0] = 0.35 * w * np.sign(v[corner, 0])
        f[:, 2] = -0.15 * w
        fields[f"smile_{side}"] = f
    brows = face.region_mask("left_eyebrow", "right_eyebrow")
    eye_top = v[np.concatenate([r["left_eye_contour"], r["right_eye_contour"]]), 1].max()
    up = np.clip((v[:, 1] - eye_top) / 1.0, 0, 1) * _falloff(np.maximum(v[:, 1] - v[brows, 1].mean(), 0), 5.0)
    brow = np.zeros_like(v)
    brow[:, 1] = 0.8 * up
    fields["brow_raise"] = brow
    for side in ("left", "right"):
        upper, lower = r[f"{side}_eye_upper_lid"], r[f"{side}_eye_lower_lid"]
        contour = r[f"{side}_eye_contour"]
        centre = v[contour].mean(axis=0)
        width = np.ptp(v[contour, 0])
        f = np.zeros_like(v)
        # lids meet at the lower lid's height: each upper-lid vertex drops to the lower lid below it
        target = np.interp(v[upper, 0], np.sort(v[lower, 0]), v[lower, 1][np.argsort(v[lower, 0])])
        drop = np.minimum(target - v[upper, 1], 0.0)
        near = _falloff(np.linalg.norm((v[:, :2] - centre[:2]) / [width, width * 0.6], axis=1), 1.0)
        # the skin above follows the upper lid part way; the lower lid and the corners stay, so the
        # lids meet where the lower one is
        f[:, 1] = near * drop.mean() * 0.6 * (v[:, 1] > centre[1])
        f[upper, 1] = drop
        f[lower, :] = 0.0
        f[contour[np.isin(contour, [33, 133, 263, 362])], :] = 0.0
        fields[f"blink_{side}"] = f
    lips = face.region_mask("upper_lip", "lower_lip", "lips_outer")
    mouth_c = v[[61, 291, 0, 17]].mean(axis=0)
    w = _falloff(np.linalg.norm(v - mouth_c, axis=1), 3.0)
    w[lips] = 1.0
    f = np.zeros_like(v)
    f[:, 2] = 0.6 * w
    f[:, 0] = -0.35 * w * np.tanh(v[:, 0] - mouth_c[0])
    fields["pucker"] = f
    return fields


@dataclass
class SyntheticPerformance:
    """A mesh sequence with its ground truth.

    ``frames`` (T, 468, 3) cm with noise; ``clean`` without; ``weights`` (T, k) in [0, 1];
    ``fields`` (k, 468, 3); ``names`` (k,); ``neutral`` (468, 3); ``faces`` (m, 3); ``fps``.
    """

    frames: NDArray[np.float64]
    clean: NDArray[np.float64]
    weights: NDArray[np.float64]
    fields: NDArray[np.float64]
    names: list[str]
    neutral: NDArray[np.float64]
    faces: NDArray[np.int64]
    fps: float

    def rig(self):
        """The true rig: a BlendshapeModel with ``fields`` as its shapes (one vertex group, all ones),
        so ``rig().evaluate(weights[t])`` is ``clean[t]``."""
        from .blendshapes.model import BlendshapeModel

        k = len(self.names)
        return BlendshapeModel(self.neutral, self.faces, np.ones((1, len(self.neutral))), ["face"], self.fields,
                               list(self.names), np.zeros(k, np.int64))


def sparse_trajectories(t: int, k: int, rng: np.random.Generator, fps: float = 30.0,
                        max_active: int = 4, hold_s: tuple[float, float] = (0.5, 2.0),
                        neutral_s: float = 1.0) -> NDArray[np.float64]:
    """(t, k) weights in [0, 1]: smooth bumps, at most ``max_active`` shapes active at once.

    The first ``neutral_s`` seconds are neutral (all zero), as a capture starts.
    """
    w = np.zeros((t, k))
    start = int(neutral_s * fps)
    i = start
    while i < t:
        n_active = rng.integers(1, max_active + 1)
        which = rng.choice(k, size=min(n_active, k), replace=False)
        dur = int(rng.uniform(*hold_s) * fps)
        ts = np.arange(dur)
        bump = np.sin(np.pi * ts / max(dur - 1, 1)) ** 2  # 0 -> 1 -> 0, smooth
        for j in which:
            amp = rng.uniform(0.4, 1.0)
            end = min(i + dur, t)
            w[i:end, j] = np.maximum(w[i:end, j], amp * bump[: end - i])
        i += int(dur * rng.uniform(0.6, 1.0))
    return np.clip(w, 0.0, 1.0)


def synthetic_performance(frames: int = 300, fps: float = 30.0, noise_mm: float = 0.5, seed: int = 0,
                          names: tuple[str, ...] = FIELD_NAMES, max_active: int = 3) -> SyntheticPerformance:
    """A random performance of the named expression fields on the canonical face."""
    rng = np.random.default_rng(seed)
    face = load_canonical_face()
    all_fields = expression_fields()
    fields = np.stack([all_fields[n] for n in names])
    w = sparse_trajectories(frames, len(names), rng, fps, max_active=max_active)
    clean = face.vertices + np.einsum("tk,knc->tnc", w, fields)
    noisy = clean + rng.normal(0.0, noise_mm / 10.0, clean.shape)
    return SyntheticPerformance(noisy, clean, w, fields, list(names), face.vertices.copy(), face.faces.copy(), fps)


def synthetic_eyes():
    """The canonical face's eyes (facemorph.gaze): each eyeball centre lies behind its lid contour's
    centre, so that the iris centre sits 1.5 mm in front of the lid plane (the cornea's bulge)."""
    from .gaze import EYES, IRIS_ROTATION_RADIUS_CM, EyeModel

    face = load_canonical_face()
    centres = []
    for side in EYES:
        c = face.vertices[face.regions[f"{side}_eye_contour"]].mean(axis=0)
        centres.append(c - [0.0, 0.0, IRIS_ROTATION_RADIUS_CM - 0.15])
    return EyeModel(np.array(centres))


def gaze_trajectory(t: int, rng: np.random.Generator, fps: float = 30.0, rest: int = 0,
                    max_yaw: float = 0.35, max_pitch: float = 0.25) -> NDArray[np.float64]:
    """(t, 2) conjugate gaze offsets (yaw, pitch) in radians: ``rest`` frames at zero, then fixations of
    0.3-1 s joined by 60 ms saccades (smooth steps), uniform within the limits."""
    out = np.zeros((t, 2))
    i, cur = rest, np.zeros(2)
    while i < t:
        nxt = rng.uniform([-max_yaw, -max_pitch], [max_yaw, max_pitch])
        n_sac = max(2, int(0.06 * fps))
        ramp = (1 - np.cos(np.linspace(0, np.pi, n_sac))) / 2
        end = min(i + n_sac, t)
        out[i:end] = cur + ramp[: end - i, None] * (nxt - cur)
        hold = int(rng.uniform(0.3, 1.0) * fps)
        out[end : min(end + hold, t)] = nxt
        i, cur = end + hold, nxt
    return out


@dataclass
class GazeTake:
    """Image landmarks of a face whose eyes turn by known rotations (head still or moving).

    ``timestamps`` (T,) s; ``landmarks`` (T, 478, 3) image px; ``gaze`` (T, 2, 2) the true gaze per eye
    (facemorph.gaze conventions); ``pose`` (T, 4, 4); ``image_size`` (w, h); ``eyes`` the EyeModel.
    The first ``rest_s`` seconds the eyes look at the camera (the capture calibrates on them).
    """

    timestamps: NDArray[np.float64]
    landmarks: NDArray[np.float32]
    gaze: NDArray[np.float64]
    pose: NDArray[np.float64]
    image_size: tuple[int, int]
    eyes: object


def gaze_take(seconds: float = 8.0, fps: float = 30.0, image_size: tuple[int, int] = (640, 480),
              noise_px: float = 0.0, head_motion_deg: float = 10.0, rest_s: float = 2.5, seed: int = 0) -> GazeTake:
    """A synthetic take for gaze: the canonical face 55 cm from a 63-degree camera, its head turning
    by up to ``head_motion_deg``, its eyes looking at the camera for ``rest_s`` seconds and then
    fixating random targets (:func:`gaze_trajectory`), projected exactly (plus ``noise_px``)."""
    from scipy.spatial.transform import Rotation

    from .gaze import direction_angles, iris_points_for_gaze, toward_camera
    from .geometry import FaceGeometry

    rng = np.random.default_rng(seed)
    face = load_canonical_face()
    eyes = synthetic_eyes()
    geom = FaceGeometry(*image_size)
    n = round(seconds * fps)
    t = np.arange(n) / fps
    angles = np.stack([head_motion_deg * np.sin(2 * np.pi * t / p) for p in (5.0, 7.0, 11.0)], axis=1)
    angles[t < rest_s] *= 0.2
    pose = np.tile(np.eye(4), (n, 1, 1))
    pose[:, :3, :3] = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    pose[:, :3, 3] = [0.0, 0.0, -55.0]
    at_camera = direction_angles(toward_camera(pose, np.broadcast_to(eyes.centres, (n, 2, 3))))
    gaze = at_camera + gaze_trajectory(n, rng, fps, rest=int(rest_s * fps))[:, None, :]
    iris = iris_points_for_gaze(eyes, gaze)
    lm = np.empty((n, 478, 3), np.float32)
    for i in range(n):
        px = geom.project(np.vstack([face.vertices, iris[i]]), pose[i])
        lm[i] = px + rng.normal(0.0, noise_px, px.shape) if noise_px else px
    return GazeTake(t, lm, gaze, pose, image_size, eyes)


def landmark_stream(seconds: float, fps: float = 30.0, image_size: tuple[int, int] = (640, 480),
                    noise_px: float = 0.4, gap_fraction: float = 0.01, seed: int = 0,
                    chunk_s: float = 60.0, names: tuple[str, ...] = FIELD_NAMES):
    """An endless-take stand-in for the landmark stage: ``(timestamp_s, image_landmarks (478, 3)
    float32)`` for ``seconds`` of a performance of the expression fields, with a slowly moving head
    (+-15 degrees, 50-70 cm from a 60-degree camera), eyes fixating random targets (looking at the
    camera for the first 2 s), pixel noise, and short no-face gaps (NaN rows) covering
    ``gap_fraction`` of the frames. Generated ``chunk_s`` at a time: memory stays bounded for any
    length."""
    from scipy.spatial.transform import Rotation

    from .gaze import direction_angles, iris_points_for_gaze, toward_camera
    from .geometry import FaceGeometry

    rng = np.random.default_rng(seed)
    face = load_canonical_face()
    all_fields = expression_fields()
    fields = np.stack([all_fields[n] for n in names])
    geom = FaceGeometry(*image_size)
    eyes = synthetic_eyes()
    total = round(seconds * fps)
    per_chunk = max(1, round(chunk_s * fps))
    nan = np.full((NUM_VERTICES + 10, 3), np.nan, np.float32)
    for start in range(0, total, per_chunk):
        n = min(per_chunk, total - start)
        w = sparse_trajectories(n, len(names), rng, fps, max_active=3, neutral_s=2.0 if start == 0 else 0.0)
        t = (start + np.arange(n)) / fps
        angles = np.stack([15 * np.sin(2 * np.pi * t / p) for p in (23.0, 31.0, 47.0)], axis=1)
        rot = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        dist = 60.0 + 10.0 * np.sin(2 * np.pi * t / 61.0)
        gaps = rng.random(n) < gap_fraction / 10.0  # a gap starts here, lasting ~10 frames
        lost = np.zeros(n, bool)
        for g in np.flatnonzero(gaps):
            lost[g : g + 10] = True
        if start == 0:
            lost[: int(2 * fps)] = False  # the neutral at the start is seen
        pose = np.tile(np.eye(4), (n, 1, 1))
        pose[:, :3, :3] = rot
        pose[:, 2, 3] = -dist
        look = gaze_trajectory(n, rng, fps, rest=int(2 * fps) if start == 0 else 0)
        gaze = direction_angles(toward_camera(pose, np.broadcast_to(eyes.centres, (n, 2, 3)))) + look[:, None]
        iris = iris_points_for_gaze(eyes, gaze)
        for i in range(n):
            if lost[i]:
                yield float(t[i]), nan
                continue
            metric = np.vstack([face.vertices + np.tensordot(w[i], fields, axes=1), iris[i]])
            px = geom.project(metric, pose[i]) + rng.normal(0.0, noise_px, metric.shape)
            yield float(t[i]), px.astype(np.float32)
