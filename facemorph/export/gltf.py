"""glTF 2.0 binary (GLB) export with pygltflib: morph targets, weight animation and head pose.

Layout: node 0 ``head`` (animated rotation and translation: the head pose, face frame -> camera
frame) with child node 1 ``face`` holding the mesh, and, when the session has gaze, children 2
``leftEye`` and 3 ``rightEye`` (the subject's sides) at the eyeball centres with animated rotations
(``R_y(yaw) R_x(pitch)``, facemorph.gaze: identity looks along +Z; parent an eyeball mesh to them).
The mesh has the neutral (POSITION, NORMAL, indices) and one morph target per blendshape (POSITION
deltas with accessor min/max), with names in ``mesh.extras.targetNames``, and a real material (a
non-metallic skin, optionally textured: facemorph.export.material), not glTF's default, which is
fully metallic and renders black without an environment map. One animation samples
every frame: weights (frame-major, LINEAR or STEP), the head's rotation and translation, and the
eyes' rotations. Units: metres (facemorph's cm / 100); axes +Y up, right-handed, +Z toward the
viewer (the face frame already is). Frames without a face hold the last pose, weights and gaze.
"""

from __future__ import annotations

import logging
import struct
import tempfile
from contextlib import ExitStack
from pathlib import Path
from typing import IO, TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..blendshapes.model import BlendshapeModel
from ..files import atomic_write
from ..render import VertexNormals
from ..validation import check_faces
from .animation import gaze_quaternions, pose_tracks, weight_track
from .material import Material, skin_material

if TYPE_CHECKING:
    import pygltflib

log = logging.getLogger(__name__)

CM_TO_M = 0.01
INTERPOLATIONS = ("LINEAR", "STEP")


#: GLB's lengths are 32-bit: a file holds at most this many bytes.
GLB_MAX_BYTES = 2**32 - 1
#: The GLB header (magic, version, length) and a chunk's header (length, type), bytes.
GLB_HEADER, CHUNK_HEADER = 12, 8
#: Room left for the JSON chunk before the binary one is written (bytes): this much, plus per shape
#: (two accessors with 24-character bounds, two buffer views, its target and weight: ~600 at 1.7 M
#: vertices) and 6 per character of its name (JSON's \uXXXX escapes). Unused room is JSON whitespace.
JSON_ROOM_BASE, JSON_ROOM_PER_SHAPE = 16384, 1536


def json_room(model: BlendshapeModel, material: Material) -> int:
    """Bytes to leave for a GLB's JSON chunk (a multiple of 4): more than :func:`write_glb` writes,
    so that the binary chunk can be written in place as it is made."""
    room = JSON_ROOM_BASE + JSON_ROOM_PER_SHAPE * model.n_shapes
    room += 6 * (sum(len(n) for n in model.names) + len(material.name))
    return room + -room % 4


class _Blob:
    """A glTF binary chunk, 4-byte aligned views, written as it grows to ``file`` from byte ``start``:
    a scan-size rig's chunk is gigabytes, and no copy of it is held in memory or on disk. For a GLB,
    ``file`` is the output and ``start`` leaves :func:`json_room` for the JSON chunk before it."""

    def __init__(self, file: IO[bytes], start: int = 0) -> None:
        self.file, self.start, self.size = file, start, 0
        file.seek(start)

    def add(self, array: NDArray) -> tuple[int, int]:
        pad = -self.size % 4
        if pad:
            self.file.write(b"\0" * pad)
            self.size += pad
        raw = np.ascontiguousarray(array)
        offset = self.size
        self.file.write(memoryview(raw.reshape(-1)).cast("B"))
        self.size += raw.nbytes
        return offset, raw.nbytes

    def read(self) -> bytes:
        self.file.seek(self.start)
        return self.file.read(self.size)

    def finish_glb(self, json_text: str) -> None:
        """The GLB container around the binary chunk in place: header, the JSON chunk (padded with
        spaces to the room left for it), the binary chunk's header and zero padding."""
        body = json_text.encode("utf-8")
        room = self.start - GLB_HEADER - 2 * CHUNK_HEADER
        if len(body) > room:  # more than json_room foresaw: move the binary chunk along (a copy)
            need = len(body) + -len(body) % 4
            log.warning("GLB: the JSON chunk needs %d bytes, %d were left: moving the %.0f MB binary chunk",
                        len(body), room, self.size / 1e6)
            self._move(need - room)
            room = need
        pad = -self.size % 4
        total = self.start + self.size + pad
        if total > GLB_MAX_BYTES:
            raise ValueError(f"model: a GLB holds at most 4 GiB (32-bit lengths); this one needs {total / 2**30:.1f} "
                             "GiB: fewer shapes or vertices, or USD")
        fh = self.file
        fh.seek(self.start + self.size)
        fh.write(b"\0" * pad)
        fh.seek(0)
        fh.write(struct.pack("<4sII", b"glTF", 2, total))
        fh.write(struct.pack("<I4s", room, b"JSON") + body + b" " * (room - len(body)))
        fh.write(struct.pack("<I4s", self.size + pad, b"BIN\0"))

    def _move(self, by: int, step: int = 16 * 2**20) -> None:
        """Move the binary chunk ``by`` bytes toward the end of the file, last part first."""
        end = self.size
        while end > 0:
            begin = max(0, end - step)
            self.file.seek(self.start + begin)
            part = self.file.read(end - begin)
            self.file.seek(self.start + by + begin)
            self.file.write(part)
            end = begin
        self.start += by


#: Eye node names, in facemorph.gaze's eye order (the subject's left, then right).
EYE_NODES = ("leftEye", "rightEye")


def write_glb(path: str | Path, model: BlendshapeModel, weights: NDArray[np.floating] | None = None,
              times: NDArray[np.floating] | None = None, pose: NDArray[np.floating] | None = None,
              interpolation: str = "LINEAR", gaze: NDArray[np.floating] | None = None,
              eye_centres: NDArray[np.floating] | None = None, material: Material | None = None,
              seam_split: tuple[NDArray[np.integer], NDArray[np.integer]] | None = None) -> Path:
    """Write a GLB: the model, and when ``weights`` (T, k) and ``times`` (T,) s are given, its animation.

    ``pose`` (T, 4, 4) face -> camera in cm animates the head node; ``gaze`` (T, 2, 2) radians with
    ``eye_centres`` (2, 3) cm (face frame) add the animated eye nodes. ``material``
    (facemorph.export.material; default the non-metallic skin) is the face's, with its texture
    embedded as PNG and TEXCOORD_0 when it has one.

    ``seam_split`` ``(source (n',), faces (m, 3))`` (:func:`facemorph.texture.split_at_seams`): the
    GLB's vertex ``i`` is the model's vertex ``source[i]``, on these faces (a vertex per (vertex, UV)
    pair, as glTF needs). Each shape is gathered as it is written (no split copy of the model's deltas:
    gigabytes at scan size), and normals are the model's own, so shading stays smooth across seams.
    """
    import pygltflib as g

    material = material or skin_material()
    source, out_faces = None, model.faces
    if seam_split is not None:
        source = np.asarray(seam_split[0])
        if source.ndim != 1 or not np.issubdtype(source.dtype, np.integer) or (
                len(source) and (source.min() < 0 or source.max() >= model.n_vertices)):
            raise ValueError(f"seam_split: expected source (n',) integer indices into the model's "
                             f"{model.n_vertices} vertices, got {source.dtype} {source.shape}")
        out_faces = check_faces("seam_split faces", seam_split[1], len(source))
    n_out = model.n_vertices if source is None else len(source)
    if material.texcoords is not None and len(material.texcoords) != n_out:
        raise ValueError(f"material.texcoords: expected ({n_out}, 2) for the GLB's vertices, "
                         f"got {np.shape(material.texcoords)}")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation: expected one of {INTERPOLATIONS}, got {interpolation!r}")
    path = Path(path)
    embedded = path.suffix.lower() == ".gltf"  # JSON with the buffer embedded as a data URI
    with ExitStack() as stack:
        if embedded:
            blob = _Blob(stack.enter_context(tempfile.TemporaryFile(dir=path.parent)))
        else:  # the binary chunk straight into the output, after room for the JSON (no copy)
            blob = _Blob(stack.enter_context(atomic_write(path, "w+b")), GLB_HEADER + 2 * CHUNK_HEADER
                         + json_room(model, material))  # read too, should the JSON need more room
        gltf = _document(blob, model, material, source, out_faces, weights, times, pose, interpolation, gaze,
                         eye_centres)
        if not embedded:
            blob.finish_glb(gltf.gltf_to_json(separators=(",", ":"), indent=None))
            return path
        gltf.set_binary_blob(blob.read())
    gltf.convert_buffers(g.BufferFormat.DATAURI)
    with atomic_write(path, "w") as fh:
        fh.write(gltf.gltf_to_json())
    return path


def _document(blob: _Blob, model: BlendshapeModel, material: Material, source: NDArray[np.integer] | None,
              out_faces: NDArray[np.integer], weights: NDArray[np.floating] | None,
              times: NDArray[np.floating] | None, pose: NDArray[np.floating] | None, interpolation: str,
              gaze: NDArray[np.floating] | None, eye_centres: NDArray[np.floating] | None
              ) -> pygltflib.GLTF2:
    """:func:`write_glb`'s glTF document, each array added to ``blob`` as it is
    made; ``source`` the model's vertex of each GLB vertex, or None (the same vertices)."""
    import pygltflib as g

    n_out = model.n_vertices if source is None else len(source)

    def take(a: NDArray) -> NDArray:
        return a if source is None else a[source]

    gltf = g.GLTF2(asset=g.Asset(generator="facemorph", version="2.0"), scene=0)
    ARRAY, ELEMENT = 34962, 34963

    def accessor(array: NDArray, kind: str, ctype: int, target: int | None = None, minmax: bool = False) -> int:
        offset, length = blob.add(array)
        gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=length, target=target))
        acc = g.Accessor(bufferView=len(gltf.bufferViews) - 1, componentType=ctype, count=len(array), type=kind)
        if minmax:
            flat = array.reshape(len(array), -1)
            # column by column: NumPy's axis-0 reduction of an (n, 3) array is 12x slower than three
            # strided columns' (7 s of a 1.7 M-vertex GLB's 30)
            acc.min = [float(flat[:, c].min()) for c in range(flat.shape[1])]
            acc.max = [float(flat[:, c].max()) for c in range(flat.shape[1])]
        gltf.accessors.append(acc)
        return len(gltf.accessors) - 1

    v = (take(model.neutral) * CM_TO_M).astype(np.float32)
    pos = accessor(v, g.VEC3, g.FLOAT, ARRAY, minmax=True)
    normals = VertexNormals(model.faces, model.n_vertices)
    base_normals = normals(model.neutral)
    nrm = accessor(take(base_normals).astype(np.float32), g.VEC3, g.FLOAT, ARRAY)
    idx = accessor(out_faces.astype(np.uint32).reshape(-1), g.SCALAR, g.UNSIGNED_INT, ELEMENT, minmax=True)
    targets = []
    # one effective shape at a time (a scan's k x n x 3 is gigabytes), in buffers made once: fresh
    # arrays for each shape cost 5-7 s of page faults at 1.7 M vertices
    delta, shape, shape_normals = (np.empty((model.n_vertices, 3)) for _ in range(3))
    delta_out, normals_out = (np.empty((n_out, 3), np.float32) for _ in range(2))
    gathered = None if source is None else np.empty((n_out, 3))
    for j in range(model.n_shapes):
        model.effective_delta(j, out=delta)
        # each shape's normals too (as NORMAL deltas): a viewer then shades the expression, not the neutral
        normals(np.add(model.neutral, delta, out=shape), out=shape_normals)
        np.subtract(shape_normals, base_normals, out=shape_normals)
        delta *= CM_TO_M
        if source is None:
            np.copyto(delta_out, delta)
            np.copyto(normals_out, shape_normals)
        else:  # the GLB's vertices, split at the seams
            np.copyto(delta_out, np.take(delta, source, axis=0, out=gathered))
            np.copyto(normals_out, np.take(shape_normals, source, axis=0, out=gathered))
        targets.append({"POSITION": accessor(delta_out, g.VEC3, g.FLOAT, ARRAY, minmax=True),
                        "NORMAL": accessor(normals_out, g.VEC3, g.FLOAT, ARRAY)})
    attributes = g.Attributes(POSITION=pos, NORMAL=nrm)
    pbr = g.PbrMetallicRoughness(baseColorFactor=[*map(float, material.base_colour), 1.0],
                                 metallicFactor=float(material.metallic), roughnessFactor=float(material.roughness))
    if material.texture is not None:
        import cv2

        attributes.TEXCOORD_0 = accessor(material.texcoords.astype(np.float32), g.VEC2, g.FLOAT, ARRAY)
        ok, png = cv2.imencode(".png", cv2.cvtColor(material.texture, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError("material.texture: OpenCV could not encode it as PNG")
        offset, length = blob.add(np.frombuffer(png.tobytes(), np.uint8))
        gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=length))
        gltf.images.append(g.Image(bufferView=len(gltf.bufferViews) - 1, mimeType="image/png"))
        gltf.samplers.append(g.Sampler(magFilter=9729, minFilter=9987, wrapS=33071, wrapT=33071))
        gltf.textures.append(g.Texture(source=0, sampler=0))
        pbr.baseColorTexture = g.TextureInfo(index=0)
    gltf.materials.append(g.Material(name=material.name, pbrMetallicRoughness=pbr, doubleSided=False))
    prim = g.Primitive(attributes=attributes, indices=idx, mode=4, material=0, targets=targets or None)
    mesh = g.Mesh(name="face", primitives=[prim], extras={"targetNames": list(model.names)})
    if model.n_shapes:
        mesh.weights = [0.0] * model.n_shapes
    gltf.meshes.append(mesh)
    eyes = (gaze is not None and eye_centres is not None and weights is not None
            and np.isfinite(np.asarray(gaze, np.float64)).any())
    gltf.nodes.extend([g.Node(name="head", children=[1, 2, 3] if eyes else [1]), g.Node(name="face", mesh=0)])
    if eyes:
        for name, centre in zip(EYE_NODES, np.asarray(eye_centres, np.float64), strict=True):
            gltf.nodes.append(g.Node(name=name, translation=[float(x) for x in centre * CM_TO_M]))
    gltf.scenes.append(g.Scene(nodes=[0]))
    if weights is not None and times is not None and len(times):
        t = np.asarray(times, np.float64)
        t = (t - t[0]).astype(np.float32)
        if np.any(np.diff(t) <= 0):
            raise ValueError("times: expected strictly increasing timestamps")
        inp = accessor(t, g.SCALAR, g.FLOAT, minmax=True)
        anim = g.Animation(name="performance", samplers=[], channels=[])
        if model.n_shapes:
            w = weight_track(weights).astype(np.float32).reshape(-1)  # frame-major: k values per frame
            out = accessor(w, g.SCALAR, g.FLOAT)
            anim.samplers.append(g.AnimationSampler(input=inp, output=out, interpolation=interpolation))
            anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                    target=g.AnimationChannelTarget(node=1, path="weights")))
        if pose is not None:
            quat, trans = pose_tracks(pose)
            for values, kind, path_name in ((quat, g.VEC4, "rotation"), (trans * CM_TO_M, g.VEC3, "translation")):
                out = accessor(values.astype(np.float32), kind, g.FLOAT)
                anim.samplers.append(g.AnimationSampler(input=inp, output=out, interpolation=interpolation))
                anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                        target=g.AnimationChannelTarget(node=0, path=path_name)))
        if eyes:
            for e, quat in enumerate(gaze_quaternions(gaze)):
                out = accessor(quat.astype(np.float32), g.VEC4, g.FLOAT)
                anim.samplers.append(g.AnimationSampler(input=inp, output=out, interpolation=interpolation))
                anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                        target=g.AnimationChannelTarget(node=2 + e, path="rotation")))
        if anim.channels:
            gltf.animations.append(anim)
    gltf.buffers.append(g.Buffer(byteLength=blob.size))
    return gltf


def write_session_glb(path: str | Path, session, interpolation: str = "LINEAR", shapes_only: bool = False,
                      material: Material | None = None) -> Path:
    """:func:`write_glb` of a :class:`~facemorph.session.Session`: its model, weights, head pose and
    gaze (``shapes_only``: the model alone)."""
    if shapes_only:
        return write_glb(path, session.model, material=material)
    return write_glb(path, session.model, session.weights, session.timestamps, session.pose, interpolation,
                     getattr(session, "gaze", None), getattr(session, "eye_centres", None), material)


def read_glb(path: str | Path) -> dict[str, NDArray]:
    """Arrays back from a GLB (or .gltf) written by :func:`write_glb` (cm): neutral, deltas, faces,
    names, normals (n, 3) unit, times, weights, rotation (x, y, z, w), translation, with eyes
    ``eye_rotation`` (2, T, 4) and ``eye_centres`` (2, 3), ``material`` (a dict) and, when textured,
    ``texcoords`` (n, 2) and ``texture`` (h, w, 3) RGB uint8."""
    import pygltflib as g

    gltf = g.GLTF2().load(str(path))
    if gltf.binary_blob() is None:
        gltf.convert_buffers(g.BufferFormat.BINARYBLOB)
    blob = gltf.binary_blob()
    dtypes = {g.FLOAT: np.float32, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_SHORT: np.uint16}
    sizes = {g.SCALAR: 1, g.VEC2: 2, g.VEC3: 3, g.VEC4: 4}

    def read(i: int) -> NDArray:
        acc = gltf.accessors[i]
        view = gltf.bufferViews[acc.bufferView]
        n = acc.count * sizes[acc.type]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        arr = np.frombuffer(blob, dtypes[acc.componentType], n, start)
        return arr.reshape(acc.count, -1) if sizes[acc.type] > 1 else arr

    prim = gltf.meshes[0].primitives[0]
    out: dict[str, NDArray] = {
        "neutral": read(prim.attributes.POSITION).astype(np.float64) / CM_TO_M,
        "faces": read(prim.indices).astype(np.int64).reshape(-1, 3),
        "names": np.array(gltf.meshes[0].extras.get("targetNames", []), np.str_),
    }
    if prim.attributes.NORMAL is not None:
        out["normals"] = read(prim.attributes.NORMAL).astype(np.float64)
    if prim.attributes.TEXCOORD_0 is not None:
        out["texcoords"] = read(prim.attributes.TEXCOORD_0).astype(np.float64)
    if prim.material is not None:
        pbr = gltf.materials[prim.material].pbrMetallicRoughness
        out["material"] = {"base_colour": list(pbr.baseColorFactor), "metallic": pbr.metallicFactor,
                           "roughness": pbr.roughnessFactor, "textured": pbr.baseColorTexture is not None}
        if pbr.baseColorTexture is not None:
            import cv2

            view = gltf.bufferViews[gltf.images[gltf.textures[pbr.baseColorTexture.index].source].bufferView]
            png = np.frombuffer(blob, np.uint8, view.byteLength, view.byteOffset or 0)
            out["texture"] = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    deltas = [read(tg["POSITION"]).astype(np.float64) / CM_TO_M for tg in (prim.targets or [])]
    out["deltas"] = np.stack(deltas) if deltas else np.zeros((0, len(out["neutral"]), 3))
    for anim in gltf.animations[:1]:
        for ch in anim.channels:
            sampler = anim.samplers[ch.sampler]
            out["times"] = read(sampler.input).astype(np.float64)
            values = read(sampler.output).astype(np.float64)
            if ch.target.path == "weights":
                out["weights"] = values.reshape(len(out["times"]), -1)
            elif ch.target.path == "rotation" and ch.target.node == 0:
                out["rotation"] = values
            elif ch.target.path == "rotation":
                out.setdefault("eye_rotation", []).append(values)
            elif ch.target.path == "translation":
                out["translation"] = values / CM_TO_M
    if "eye_rotation" in out:
        out["eye_rotation"] = np.stack(out["eye_rotation"])
        out["eye_centres"] = np.array([gltf.nodes[2 + e].translation for e in range(2)], np.float64) / CM_TO_M
    return out
