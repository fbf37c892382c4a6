"""A target mesh's surface texture: its UVs and image, read from an OBJ (with MTL) or a GLB/glTF, and
carried onto a GLB export.

UVs are per face corner (an OBJ's ``vt``; a GLB's per-vertex TEXCOORD_0 taken at each corner), in
glTF's convention: origin at the image's top-left, v down (an OBJ's v, up from the bottom, is
flipped). glTF has one UV per vertex, so a mesh with UV seams (one position, two UVs) is written with
those vertices split (:func:`split_at_seams`): the GLB then has more vertices than the model, which
keeps its own count and order; the log says so.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .meshio import ObjTextureParts, _read_mesh, _read_obj

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SurfaceTexture:
    """``corner_uv`` (m, 3, 2) float64, the UV of every triangle corner (glTF convention), in the
    mesh's triangle order; ``image`` (h, w, 3) uint8 RGB."""

    corner_uv: NDArray[np.float64]
    image: NDArray[np.uint8]


def _rgb(img: NDArray[np.uint8] | None) -> NDArray[np.uint8] | None:
    """OpenCV's BGR image as RGB (None stays None: the image could not be read)."""
    import cv2

    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_image(path: Path) -> NDArray[np.uint8] | None:
    import cv2

    return _rgb(cv2.imread(str(path), cv2.IMREAD_COLOR))


def _obj_texture(path: Path, parts: ObjTextureParts, n_faces: int) -> SurfaceTexture | None:
    """The texture an OBJ's :class:`~facemorph.meshio.ObjTextureParts` describe (its MTL's map_Kd)."""
    if not parts.uv_lines or len(parts.corner_vt) == 0:
        return None
    c = parts.corner_vt  # each corner's vt, fanned as the faces are
    if len(c) != n_faces:
        return None
    if (c == 0).any():
        log.warning("%s: some faces have no texture coordinates; the texture is not carried", path)
        return None
    try:
        uv_arr = np.loadtxt(parts.uv_lines, dtype=np.float64, usecols=(0, 1), ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: bad texture coordinate line ({exc})") from None
    c = np.where(c < 0, c + len(uv_arr), c - 1)
    if c.min() < 0 or c.max() >= len(uv_arr):
        raise ValueError(f"{path}: texture coordinate indices out of range for {len(uv_arr)} vt lines")
    image = None
    mtllib = parts.mtllib
    if mtllib is not None and (path.parent / mtllib).is_file():
        for line in (path.parent / mtllib).read_text(errors="replace").splitlines():
            if line.strip().startswith("map_Kd"):
                image = _read_image(path.parent / line.split(maxsplit=1)[1].strip().split()[-1])
                break
    if image is None:
        log.warning("%s: no readable texture image (mtllib %s, map_Kd); the texture is not carried", path, mtllib)
        return None
    corner_uv = uv_arr[c]
    corner_uv[..., 1] = 1.0 - corner_uv[..., 1]  # OBJ's v goes up from the bottom; glTF's down from the top
    return SurfaceTexture(corner_uv, image)


def _gltf_texture(path: Path, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> SurfaceTexture | None:
    import cv2
    import pygltflib as g

    gltf = g.GLTF2().load(str(path))
    prims = [p for m in gltf.meshes for p in m.primitives]
    if len(prims) != 1 or prims[0].attributes.TEXCOORD_0 is None or prims[0].material is None:
        if len(prims) > 1:
            log.warning("%s: %d primitives; a texture is carried from single-primitive files only", path, len(prims))
        return None
    prim = prims[0]
    pbr = gltf.materials[prim.material].pbrMetallicRoughness
    if pbr is None or pbr.baseColorTexture is None:
        return None
    if gltf.binary_blob() is None:
        gltf.convert_buffers(g.BufferFormat.BINARYBLOB)
    blob = gltf.binary_blob()

    def accessor(i: int, width: int) -> NDArray[np.float64]:
        acc = gltf.accessors[i]
        view = gltf.bufferViews[acc.bufferView]
        if acc.componentType != g.FLOAT:
            raise ValueError(f"{path}: texture coordinates stored as component type {acc.componentType}; "
                             "expected float")
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        stride = view.byteStride or 4 * width
        raw = np.frombuffer(blob, np.uint8, stride * (acc.count - 1) + 4 * width, start)
        rows = np.lib.stride_tricks.as_strided(raw, (acc.count, 4 * width), (stride, 1))
        return np.ascontiguousarray(rows).view(np.float32).reshape(acc.count, width).astype(np.float64)

    uv = accessor(prim.attributes.TEXCOORD_0, 2)
    pos = accessor(prim.attributes.POSITION, 3)
    if len(uv) != len(vertices) or not np.allclose(pos, vertices, atol=1e-5 * (1 + np.abs(vertices).max())):
        log.warning("%s: the mesh read does not match the file's vertex order; the texture is not carried", path)
        return None
    image_ref = gltf.images[gltf.textures[pbr.baseColorTexture.index].source]
    if image_ref.bufferView is not None:
        view = gltf.bufferViews[image_ref.bufferView]
        data = np.frombuffer(blob, np.uint8, view.byteLength, view.byteOffset or 0)
        image = _rgb(cv2.imdecode(data, cv2.IMREAD_COLOR))
    else:
        image = _read_image(path.parent / image_ref.uri) if image_ref.uri else None
    if image is None:
        log.warning("%s: the base colour texture could not be decoded; the texture is not carried", path)
        return None
    return SurfaceTexture(uv[faces], image)


def read_texture(path: str | Path, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> SurfaceTexture | None:
    """The texture of the mesh file ``path`` (whose ``vertices`` and ``faces`` :func:`.meshio.read_mesh`
    gave), or None when it has none (or not one facemorph can carry: said in the log). With the mesh
    still to read, :func:`read_textured_mesh` reads an OBJ once for both."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".obj", ".obj.gz")):
        return _obj_texture(path, _read_obj(path, texture=True)[2], len(faces))
    if name.endswith((".glb", ".gltf")):
        return _gltf_texture(path, vertices, faces)
    return None


def read_textured_mesh(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64], SurfaceTexture | None]:
    """(V, F, texture or None): :func:`.meshio.read_mesh` and :func:`read_texture` in one read of the file."""
    path = Path(path)
    v, f, parts = _read_mesh(path, texture=True)
    if parts is not None:
        return v, f, _obj_texture(path, parts, len(f))
    return v, f, read_texture(path, v, f)


def split_at_seams(faces: NDArray[np.int64], corner_uv: NDArray[np.float64],
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """One vertex per (vertex, UV) pair: ``source`` (n', ) the original vertex of each new one,
    the new faces (m, 3) and the new per-vertex UVs (n', 2), ordered by vertex then UV (as
    ``np.unique`` of the (vertex, u, v) rows orders them). A mesh without seams keeps its vertices
    (``source`` is then ``arange(n)`` over the referenced ones, in order).

    Linear in the corners: each vertex takes the UV of one of its corners, and only the corners with
    another UV (the seams') are sorted; ``np.unique`` over all 10 M corners of a 1.7 M-vertex scan
    took 11 s."""
    cv = np.asarray(faces, np.int64).reshape(-1)
    cu = np.asarray(corner_uv, np.float64).reshape(-1, 2)
    n = int(cv.max()) + 1 if len(cv) else 0
    ref = np.zeros((n, 2))
    ref[cv] = cu  # one of each vertex's corner UVs
    other = np.flatnonzero((cu != ref[cv]).any(axis=1))
    used = np.flatnonzero(np.bincount(cv, minlength=n))
    extra, extra_of = np.unique(np.c_[cv[other], cu[other]], axis=0, return_inverse=True)
    pairs = np.concatenate([np.c_[used, ref[used]], extra])  # distinct: the extras differ from ref
    order = np.lexsort((pairs[:, 2], pairs[:, 1], pairs[:, 0]))  # by vertex, then u, then v
    rank = np.empty(len(pairs), np.int64)
    rank[order] = np.arange(len(pairs))
    new_id = np.full(n, -1, np.int64)
    new_id[used] = rank[: len(used)]
    inverse = new_id[cv]
    inverse[other] = rank[len(used) + extra_of.reshape(-1)]
    pairs = pairs[order]
    return pairs[:, 0].astype(np.int64), inverse.reshape(-1, 3), pairs[:, 1:]
