"""The face's material in every export: a non-metallic skin, optionally textured.

glTF's default material is fully metallic (``metallicFactor`` 1), so a viewer without an environment
map (three.js, model-viewer, Babylon, game engines by default) draws a face without a material pitch
black. Every GLB and USD file facemorph writes carries :func:`skin_material` instead: a dielectric
(metallic 0) with a skin-like base colour and a fairly rough surface.

A texture can come with it: a transferred target's own (a textured scan or GLB), or
:func:`neutral_frame_texture`, the source video's neutral frame projected onto the neutral mesh
through the capture's camera (the face as the camera saw it). Colours: ``base_colour`` is linear RGB
(glTF's and UsdPreviewSurface's convention); ``texture`` is sRGB, (h, w, 3) uint8; ``texcoords``
(n, 2) in [0, 1] with the origin at the image's top-left corner (glTF's convention; USD's ``st`` is
flipped in v when written).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

#: sRGB (205, 160, 135), a light skin tone, in linear RGB (what the files store).
SKIN_SRGB = (205, 160, 135)
SKIN_ROUGHNESS = 0.6
#: The neutral-frame texture's longest side (px): the face's crop is resized down to it.
TEXTURE_MAX_PX = 1024
#: Margin around the projected face in the texture crop, as a share of its size.
TEXTURE_MARGIN = 0.08


def srgb_to_linear(srgb: NDArray[np.floating]) -> NDArray[np.float64]:
    """sRGB in [0, 1] -> linear RGB (the IEC 61966-2-1 curve)."""
    c = np.asarray(srgb, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@dataclass(frozen=True)
class Material:
    """A metallic-roughness material (see the module doc for the colour conventions)."""

    name: str = "skin"
    base_colour: tuple[float, float, float] = tuple(srgb_to_linear(np.array(SKIN_SRGB) / 255.0).tolist())
    roughness: float = SKIN_ROUGHNESS
    metallic: float = 0.0
    texture: NDArray[np.uint8] | None = None
    texcoords: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if (self.texture is None) != (self.texcoords is None):
            raise ValueError("texture, texcoords: expected both or neither")
        if self.texture is not None:
            tex = np.asarray(self.texture)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
                raise ValueError(f"texture: expected (h, w, 3) uint8 RGB, got {tex.shape} {tex.dtype}")
            uv = np.asarray(self.texcoords)
            if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
                raise ValueError(f"texcoords: expected finite (n, 2), got {uv.shape}")
        for name in ("roughness", "metallic"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected in [0, 1], got {value}")


def skin_material() -> Material:
    """The default: non-metallic skin, no texture."""
    return Material()


def textured(texture: NDArray[np.uint8], texcoords: NDArray[np.floating], name: str = "skin") -> Material:
    """The skin material with a texture (its base colour white, so the texture shows as it is)."""
    return replace(Material(), name=name, base_colour=(1.0, 1.0, 1.0), texture=np.ascontiguousarray(texture),
                   texcoords=np.asarray(texcoords, np.float64))


def projected_texture(image: NDArray[np.uint8], vertices_px: NDArray[np.floating]) -> Material:
    """A texture for a mesh whose vertices land at ``vertices_px`` (n, 2) image pixels in ``image``:
    the crop around them (with :data:`TEXTURE_MARGIN`), at most :data:`TEXTURE_MAX_PX`, and the
    vertices' positions in it as texture coordinates."""
    import cv2

    px = np.asarray(vertices_px, np.float64)[:, :2]
    h, w = image.shape[:2]
    lo, hi = px.min(axis=0), px.max(axis=0)
    pad = TEXTURE_MARGIN * (hi - lo)
    x0, y0 = (max(int(np.floor(v)), 0) for v in lo - pad)
    x1, y1 = min(int(np.ceil(hi[0] + pad[0])), w), min(int(np.ceil(hi[1] + pad[1])), h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise ValueError(f"vertices_px: the face covers {x1 - x0}x{y1 - y0} px of the image, too little to texture")
    crop = image[y0:y1, x0:x1]
    scale = min(1.0, TEXTURE_MAX_PX / max(crop.shape[:2]))
    if scale < 1.0:
        crop = cv2.resize(crop, (round(crop.shape[1] * scale), round(crop.shape[0] * scale)),
                          interpolation=cv2.INTER_AREA)
    uv = (px - [x0, y0]) / [x1 - x0, y1 - y0]
    return textured(crop, np.clip(uv, 0.0, 1.0))


def neutral_frame_texture(session, session_path: str | Path | None = None) -> Material:
    """The source video's neutral frame (the first of ``session.neutral_frames``) projected onto the
    model's neutral through that frame's pose: a texture of the face as the camera saw it.
    ``ValueError`` when the video is not found or the session has no neutral frame."""
    from ..geometry import DEFAULT_VERTICAL_FOV_DEG, FaceGeometry
    from ..playback import SessionVideo, find_source

    source = find_source(session, session_path)
    if source is None:
        raise ValueError(f"texture: the session's video ({(session.provenance or {}).get('input', '?')}) is not "
                         "found, as recorded or beside the session")
    frames = [int(i) for i in session.neutral_frames if session.found[int(i)]]
    if not frames:
        raise ValueError("texture: the session has no neutral frame with a face")
    i = frames[0]
    image = SessionVideo(session, source).frame_at(float(session.timestamps[i]))
    if image is None:
        raise ValueError(f"texture: {source} ends before the neutral frame ({i})")
    w, h = (int(x) for x in session.image_size)
    fov = float((session.settings or {}).get("fov_deg", DEFAULT_VERTICAL_FOV_DEG))
    px = FaceGeometry(w, h, fov).project(session.model.neutral, session.pose[i])
    return projected_texture(image, px)
