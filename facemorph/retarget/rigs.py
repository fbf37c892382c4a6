"""Whole models and sessions across rigs: load a target rig, transfer a model onto a mesh, retarget a
session through a conversion map, and solve the map between two rigs.

A target *rig* is a :class:`~facemorph.blendshapes.BlendshapeModel` in the target's own topology. It
loads from a facemorph model ``.npz``, a session (its model), a GLB/glTF with morph targets (names
from ``mesh.extras.targetNames``), or a folder holding one neutral mesh (a file whose name contains
``neutral``) with one mesh per shape beside it or in ``expressions/`` (the ICT-FaceKit layout). Rigs
in metres or millimetres are converted to cm (facemorph's unit) with a warning.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..blendshapes.model import BlendshapeModel
from ..files import load_npz
from ..meshio import UNIT_TO_CM, guess_units, read_mesh
from ..names import name_key
from ..session import Session
from ..validation import check_faces
from .correspondence import (
    ibug68_indices,
    load_landmarks68,
    load_pairs_csv,
    register_face,
)
from .mapping import ConversionMap
from .matching import match_by_geometry
from .transfer import DeformationTransfer

if TYPE_CHECKING:
    from ..texture import SurfaceTexture

log = logging.getLogger(__name__)

TONGUE_KEY = name_key("tongueOut")
MESH_SUFFIXES = (".obj", ".obj.gz", ".ply", ".off", ".stl", ".glb", ".gltf")


def _strip(name: str) -> str:
    for suffix in sorted(MESH_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def to_cm(vertices: NDArray[np.float64], units: str, what: str) -> tuple[float, str]:
    """The factor that brings ``vertices`` to cm, and the units used (``units="auto"`` guesses and warns)."""
    if units == "auto":
        diag, units = guess_units(vertices)
        if units == "unknown":
            log.warning("%s: size %.4g does not look like a face in m, cm or mm; taken as cm", what, diag)
            units = "cm"
        elif units != "cm":
            log.warning("%s: size %.4g looks like %s; converting to cm (say --units to override)", what, diag, units)
    if units not in UNIT_TO_CM:
        raise ValueError(f"units: expected one of auto, {', '.join(UNIT_TO_CM)}, got {units!r}")
    return UNIT_TO_CM[units], units


def load_mesh_cm(path: str | Path, units: str = "auto", texture: bool = False
                 ) -> tuple[NDArray[np.float64], NDArray[np.int64], str, SurfaceTexture | None]:
    """(V cm, F, units of the file, texture) of a target mesh (``ValueError`` without faces); vertex order
    kept. The texture (UVs and image: :func:`facemorph.texture.read_textured_mesh`, the same read of the
    file) only when ``texture`` is asked for and the file has one; else None."""
    from ..texture import read_textured_mesh

    v, f, tex = read_textured_mesh(path) if texture else (*read_mesh(path), None)
    if not len(f):
        raise ValueError(f"{path}: no faces ({len(v)} vertices): a target is a triangle mesh, not a point cloud")
    factor, units = to_cm(v, units, str(path))
    return v * factor, f, units, tex


def load_rig(path: str | Path, units: str = "auto") -> BlendshapeModel:
    """A target rig from a model/session ``.npz``, a GLB/glTF with morph targets, or a mesh folder."""
    path = Path(path)
    if path.is_dir():
        return _load_rig_folder(path, units)
    if not path.is_file():
        raise ValueError(f"{path}: no such file or folder")
    if path.suffix.lower() == ".npz":
        data = load_npz(path)
        if "session_format" in data:
            return Session.load(path).model
        return BlendshapeModel.load(path)
    if path.suffix.lower() in (".glb", ".gltf"):
        from ..export.gltf import read_glb

        try:
            d = read_glb(path)
        except Exception as exc:
            raise ValueError(f"{path}: not a readable glTF rig ({type(exc).__name__}: {exc})") from None
        return _rig(d["neutral"], d["faces"], list(d["names"]), d["deltas"], "cm")
    raise ValueError(f"{path}: expected a model or session .npz, a .glb/.gltf rig or a folder of meshes")


def _rig(neutral, faces, names, deltas, units: str, what: str = "rig") -> BlendshapeModel:
    factor, _ = to_cm(np.asarray(neutral), units, what)
    names = list(names) or [f"shape_{j:02d}" for j in range(len(deltas))]
    n = len(neutral)
    return BlendshapeModel(np.asarray(neutral) * factor, np.asarray(faces, np.int64), np.ones((1, n)), ["all"],
                           np.asarray(deltas).reshape(-1, n, 3) * factor, names, np.zeros(len(deltas), np.int64))


def _load_rig_folder(folder: Path, units: str) -> BlendshapeModel:
    meshes = sorted(p for p in folder.iterdir() if p.name.lower().endswith(MESH_SUFFIXES))
    neutral = [p for p in meshes if "neutral" in p.name.lower()]
    if len(neutral) != 1:
        raise ValueError(f"{folder}: expected exactly one mesh named '*neutral*' in the folder, found "
                         f"{[p.name for p in neutral]}")
    shapes_dir = folder / "expressions"
    shapes = sorted(p for p in (shapes_dir.iterdir() if shapes_dir.is_dir() else meshes)
                    if p.name.lower().endswith(MESH_SUFFIXES) and p != neutral[0])
    if not shapes:
        raise ValueError(f"{folder}: no shape meshes beside the neutral or in expressions/")
    v0, f0 = read_mesh(neutral[0])
    deltas = np.empty((len(shapes), len(v0), 3))
    for j, p in enumerate(shapes):
        v, _ = read_mesh(p)
        if v.shape != v0.shape:
            raise ValueError(f"{p}: {len(v)} vertices, but the neutral {neutral[0].name} has {len(v0)}")
        deltas[j] = v - v0
    log.info("rig %s: %d vertices, %d shapes", folder, len(v0), len(shapes))
    return _rig(v0, f0, [_strip(p.name) for p in shapes], deltas, units, str(folder))


def correspondences(source: BlendshapeModel, target_vertices: NDArray[np.float64], target_faces: NDArray[np.int64],
                    pairs: str | Path | None = None, landmarks68: str | Path | None = None,
                    ) -> tuple[NDArray[np.int64], NDArray[np.int64], dict[str, Any]]:
    """(source_index, target_index, info) from a pairs CSV, a landmarks-68 JSON, or automatic registration.
    The target is in cm (as :func:`load_rig` and :func:`load_mesh_cm` give it): distances are cm.

    ``landmarks68`` needs a source in the 468-vertex face topology; it guides a registration that
    gives all 468 pairs. With neither, the registration runs unguided (the target facing +z, +y up).
    """
    if pairs is not None:
        s, t = load_pairs_csv(pairs, source.n_vertices, target_vertices)
        return s, t, {"method": "pairs", "pairs": len(s)}
    guide = None
    if landmarks68 is not None:
        if source.n_vertices != 468:
            raise ValueError(f"--landmarks68: the source has {source.n_vertices} vertices; the 68-landmark "
                             "map is for the 468-vertex face topology (give --correspondences instead)")
        guide = (ibug68_indices(), load_landmarks68(landmarks68, len(target_vertices)))
    reg = register_face(source.neutral, source.faces, target_vertices, target_faces, guide)
    info = {"method": "landmarks68" if guide else "auto", "pairs": source.n_vertices,
            "median_distance_cm": round(float(np.median(reg.distance)), 4),
            "p95_distance_cm": round(float(np.quantile(reg.distance, 0.95)), 4)}
    log.info("registration (%s): the source face lies %.2f cm from the target's surface at the median vertex, "
             "%.2f cm at the 95th percentile", info["method"], info["median_distance_cm"], info["p95_distance_cm"])
    return np.arange(source.n_vertices), reg.target_index, info


#: How the motion is carried: the biharmonic field through the correspondences (:mod:`.transfer`,
#: with a proxy at scan size: :mod:`.scan`), or the source triangles' deformation gradients
#: (:mod:`.gradient`; measured worse on ICT: benchmarks/scan_transfer.py).
TRANSFER_METHODS = ("biharmonic", "gradient")


def transfer_model(source: BlendshapeModel, target_vertices: NDArray[np.float64], target_faces: NDArray[np.int64],
                   source_index: NDArray[np.int64], target_index: NDArray[np.int64], method: str = "biharmonic",
                   **kwargs: Any) -> tuple[BlendshapeModel, DeformationTransfer]:
    """The source's shapes carried onto the target mesh by ``method`` (:data:`TRANSFER_METHODS`; kwargs go
    to :func:`.scan.make_transfer`: ``proxy`` and those of :class:`DeformationTransfer`, a scan-size
    target solved on a proxy; or to :class:`.gradient.GradientTransfer`: ``far_distance``).

    The result has the target as its neutral and the transferred *effective* shapes (group weights
    applied) as deltas; names, group names and each shape's group are the source's, and every group
    weight is 1 on the target so evaluating the result reproduces the transfer exactly. Any session's
    weights for the source drive it unchanged.
    """
    from .scan import make_transfer

    if method not in TRANSFER_METHODS:
        raise ValueError(f"method: expected one of {TRANSFER_METHODS}, got {method!r}")
    check_faces("target_faces", target_faces, len(target_vertices), at_least=1)  # the solves are on a surface
    if method == "gradient":
        from .gradient import GradientTransfer

        if len(source.faces) == 0:
            raise ValueError("method: 'gradient' needs a source mesh with triangles; this source has none")
        if set(kwargs) - {"far_distance"}:
            raise ValueError(f"method: 'gradient' takes far_distance only, got {', '.join(sorted(kwargs))} (the "
                             "biharmonic solve's)")
        dt = GradientTransfer(target_vertices, target_faces, target_index, source.neutral, source.faces,
                              source_index, **kwargs)
        src = source.effective_deltas()
    else:
        dt = make_transfer(target_vertices, target_faces, target_index, source.neutral[source_index], **kwargs)
        src = source.effective_deltas()[:, source_index]
    deltas = dt.transfer(src) if source.n_shapes else np.zeros((0, len(target_vertices), 3))
    g = len(source.group_names)
    model = BlendshapeModel(target_vertices, target_faces, np.ones((g, len(target_vertices))), list(source.group_names),
                            deltas, list(source.names), source.shape_group.copy())
    return model, dt


def match_rigs(source: BlendshapeModel, target: BlendshapeModel, source_index: NDArray[np.int64],
               target_index: NDArray[np.int64], **kwargs: Any) -> ConversionMap:
    """The conversion matrix from ``source``'s shapes to ``target``'s by geometry at the correspondences.

    A joined shape (one motion the take showed across vertex groups) is matched part by part, as the
    local motions it is made of (:func:`facemorph.blendshapes.generation.split_joined`), and drives the
    sum of its parts' matches: a target of local shapes (a mouth, a brow) expresses its parts, not
    the whole. Its fit error is its worst part's.
    """
    from ..blendshapes.generation import split_joined

    parts, owner, part_names = split_joined(source)
    cmap = match_by_geometry(source.neutral[source_index], parts[:, source_index], part_names,
                             target.neutral, target.effective_deltas(), target.names, target_index, **kwargs)
    if len(owner) == source.n_shapes:
        return cmap
    gather = np.zeros((len(owner), source.n_shapes))
    gather[np.arange(len(owner)), owner] = 1.0
    error = None
    if cmap.fit_error is not None:
        error = np.zeros(source.n_shapes)
        np.maximum.at(error, owner, cmap.fit_error)
    return ConversionMap(list(source.names), cmap.target_names, cmap.matrix @ gather, error,
                         comment=f"{cmap.comment}; joined shapes matched by their parts")


def retarget_session(session: Session, cmap: ConversionMap, target: BlendshapeModel,
                     provenance: dict[str, Any] | None = None) -> Session:
    """A session that drives ``target``'s shapes: ``clip(A @ a, 0, 1)`` per frame, NaN where no face.

    Timing, pose, found flags and the capture's fit errors are kept (they describe the capture); the
    per-group errors are NaN (they were measured on the source's groups). ``cmap`` is aligned by name
    to the session's source shapes and to the target's shapes (:meth:`ConversionMap.aligned_to`).
    """
    missing = [n for n in target.names if n not in cmap.target_names]
    if missing:
        log.info("retarget: %d target shapes are not in the map and stay at 0", len(missing))
    cmap = cmap.aligned_to(session.model.names, list(target.names))
    weights = cmap.apply(session.weights)
    # a target tongue shape that no source shape drives takes the landmark network's tongue score
    tongue = [i for i, n in enumerate(target.names) if name_key(n) == TONGUE_KEY and not cmap.matrix[i].any()]
    if tongue and session.tongue_out is not None:
        weights[:, tongue] = np.clip(np.nan_to_num(session.tongue_out), 0.0, 1.0)[:, None]
    weights[~session.found] = np.nan
    prov = {**session.provenance, "retarget": provenance or {}}
    # what describes the capture stays (timing, pose, fit errors, gaze, the network's scores); the
    # per-group errors and the eyeball centres belong to the source's face and are dropped
    return Session(target, session.timestamps, session.found, weights, session.pose, session.rms_mm,
                   session.max_mm, session.sse_cm2, np.full((session.n_frames, len(target.group_names)), np.nan),
                   session.added_at, session.neutral_frames, session.settings, prov, session.image_size,
                   signal_mm=session.signal_mm, arkit=session.arkit, tongue_out=session.tongue_out,
                   gaze=session.gaze, gaze_rest=session.gaze_rest, arkit_rest=session.arkit_rest)
