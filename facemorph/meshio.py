"""Mesh files, with vertex count and order kept exactly.

OBJ (optionally gzipped) is parsed here directly: polygons are fan-triangulated, texture and normal
indices are dropped, and vertices are never merged or reordered. Other formats (PLY, OFF, glTF, STL)
go through pymeshlab in :func:`read_mesh`, which keeps the file's vertex order too (checked in the tests).
:func:`inspect_mesh` reports what a solver must know about a mesh from the wild (duplicate and
unreferenced vertices, degenerate faces, components, units) without changing it.
"""

from __future__ import annotations

import gzip
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .tolerances import DUPLICATE_REL, LENGTH_EPS_CM, SLIVER_AREA_REL

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

#: Extensions read by pymeshlab (OBJ and OBJ.gz are parsed here).
MESHLAB_FORMATS = (".ply", ".off", ".stl", ".glb", ".gltf", ".3ds", ".wrl", ".dae", ".fbx")

#: Bounding-box diagonal of a head or face in each unit: a face is ~20 cm across, a whole head ~35 cm.
#: Anything 0.08-0.8 is metres, 8-80 centimetres, 80-800 millimetres.
UNIT_RANGES = {"m": (0.08, 0.8), "cm": (8.0, 80.0), "mm": (80.0, 800.0)}
UNIT_TO_CM = {"m": 100.0, "cm": 1.0, "mm": 0.1}


def read_obj(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V (n, 3) float64, F (m, 3) int64 0-based) from an OBJ or OBJ.gz; ``ValueError`` on bad content."""
    return _read_obj(path)[:2]


@dataclass(frozen=True)
class ObjTextureParts:
    """What an OBJ says about its texture, as read with its mesh (:mod:`facemorph.texture` makes it
    a texture): the bodies of its ``vt`` lines, each triangle corner's ``vt`` index as written (m, 3)
    (1-based or negative; 0 where a corner has none), and its first ``mtllib``."""

    uv_lines: list[str]
    corner_vt: NDArray[np.int64]
    mtllib: str | None


def _read_obj(path: str | Path, texture: bool = False
              ) -> tuple[NDArray[np.float64], NDArray[np.int64], ObjTextureParts | None]:
    """:func:`read_obj`, and with ``texture`` the file's :class:`ObjTextureParts` from the same pass
    (the face lines parsed once for both: 3.4 M triangles read twice cost 5 s more)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    opener = gzip.open if path.suffix == ".gz" else open
    verts: list[str] = []
    polygons: list[str] = []
    uv_lines: list[str] = []
    mtllib = None
    try:
        with opener(path, "rt") as fh:
            for line in fh:
                if line.startswith("v "):
                    verts.append(line[2:])
                elif line.startswith("f "):
                    polygons.append(line[2:])
                elif texture and line.startswith("vt "):
                    uv_lines.append(line[3:])
                elif texture and mtllib is None and line.startswith("mtllib "):
                    named = line.split(maxsplit=1)
                    mtllib = named[1].strip() if len(named) > 1 else None
        f, corner_vt = obj_triangle_fields(polygons, (0, 1)) if texture else (obj_triangles(polygons), None)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable OBJ ({exc})") from None
    del polygons
    if not verts:
        raise ValueError(f"{path}: no vertices")
    try:
        v = np.loadtxt(verts, dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: bad vertex line ({exc})") from None
    if f.size:
        f = np.where(f < 0, f + len(v), f - 1)  # OBJ: 1-based, negative = relative
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{path}: face indices out of range for {len(v)} vertices")
    return v, f, None if corner_vt is None else ObjTextureParts(uv_lines, corner_vt, mtllib)


def _corner_fields(polygons: list[str]) -> NDArray[np.int64] | None:
    """(p, c, k) the k slash-separated indices of every corner of face lines' bodies (``v``,
    ``v/vt``, ``v/vt/vn`` or ``v//vn``, a missing index as 0), parsed in C (17x faster than line by
    line at 3 M faces), when every line has one polygon size and one corner format; else None."""
    text = "".join(polygons).replace("//", "/0/")
    tokens = polygons[0].replace("//", "/0/").split()
    if not tokens:
        return None
    k = tokens[0].count("/") + 1
    try:
        rows = np.loadtxt((text.replace("/", " ") if k > 1 else text).splitlines(), dtype=np.int64, ndmin=2)
    except ValueError:  # polygon sizes or corner formats differ
        return None
    corners = rows.shape[1] // k
    # one format throughout: as many slashes as the (p, c, k) reading has separators
    if rows.shape[1] % k or corners < 3 or corners != len(tokens) or text.count("/") != len(rows) * corners * (k - 1):
        return None
    return rows.reshape(len(rows), corners, k)


def obj_triangles(polygons: list[str], field: int = 0) -> NDArray[np.int64]:
    """(m, 3) one index of each triangle corner from OBJ face lines' bodies (``field`` 0: the vertex,
    1: the texture coordinate, 2: the normal; as written: 1-based or negative, 0 where the line has
    none), each polygon fanned from its first corner, in file order."""
    return obj_triangle_fields(polygons, (field,))[0]


def obj_triangle_fields(polygons: list[str], fields: tuple[int, ...]) -> tuple[NDArray[np.int64], ...]:
    """:func:`obj_triangles` for each of ``fields``, from one parse of the lines."""
    if not polygons:
        return tuple(np.zeros((0, 3), np.int64) for _ in fields)
    parsed = _corner_fields(polygons)
    if parsed is not None:
        out = []
        for field in fields:
            rows = parsed[:, :, field] if field < parsed.shape[2] else np.zeros(parsed.shape[:2], np.int64)
            c = rows.shape[1]
            out.append(np.stack([np.stack([rows[:, 0], rows[:, i], rows[:, i + 1]], axis=1)
                                 for i in range(1, c - 1)], axis=1).reshape(-1, 3))
        return tuple(out)
    faces: list[list[list[int]]] = [[] for _ in fields]
    for line in polygons:  # mixed sizes or formats
        parts = [tok.split("/") for tok in line.split()]
        for j, field in enumerate(fields):
            idx = [int(t[field]) if len(t) > field and t[field] else 0 for t in parts]
            faces[j].extend([idx[0], idx[i], idx[i + 1]] for i in range(1, len(idx) - 1))
    return tuple(np.asarray(fc, np.int64).reshape(-1, 3) for fc in faces)


def write_obj(path: str | Path, vertices: NDArray[np.floating], faces: NDArray[np.integer],
              header: str = "") -> Path:
    """Write an OBJ (1-based faces); vertex order is kept."""
    from .files import atomic_write

    path = Path(path)
    with atomic_write(path, "w") as fh:
        for line in header.splitlines():
            fh.write(f"# {line}\n")
        np.savetxt(fh, np.asarray(vertices, np.float64), fmt="v %.6f %.6f %.6f")
        np.savetxt(fh, np.asarray(faces, np.int64) + 1, fmt="f %d %d %d")
    return path


def read_mesh(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V (n, 3) float64, F (m, 3) int64) from OBJ(.gz), PLY, OFF, STL, glTF/GLB and the other formats
    pymeshlab reads. Polygons are triangulated; vertex order and count are the file's.

    Raises ``ValueError`` naming the file for a missing, empty or unreadable file, or NaN coordinates.
    """
    return _read_mesh(path)[:2]


def _read_mesh(path: str | Path, texture: bool = False
               ) -> tuple[NDArray[np.float64], NDArray[np.int64], ObjTextureParts | None]:
    """:func:`read_mesh`, and with ``texture`` an OBJ's :class:`ObjTextureParts` (None for the other formats)."""
    path = Path(path)
    name = path.name.lower()
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file")
    texture_parts = None
    if name.endswith((".obj", ".obj.gz")):
        v, f, texture_parts = _read_obj(path, texture)
    elif name.endswith(MESHLAB_FORMATS):
        import pymeshlab

        ms = pymeshlab.MeshSet()
        try:
            ms.load_new_mesh(str(path))
        except pymeshlab.PyMeshLabException as exc:
            raise ValueError(f"{path}: not a readable mesh ({str(exc).strip()})") from None
        if ms.mesh_number() > 1:  # a glTF scene with several meshes: concatenate, in file order
            parts = [ms.mesh(i) for i in range(ms.mesh_number())]
        else:
            parts = [ms.current_mesh()]
        vs, fs, base = [], [], 0
        for m in parts:
            vs.append(np.asarray(m.vertex_matrix(), np.float64))
            fs.append(np.asarray(m.face_matrix(), np.int64).reshape(-1, 3) + base)
            base += len(vs[-1])
        v, f = np.concatenate(vs), np.concatenate(fs)
    else:
        raise ValueError(f"{path}: unsupported mesh format; expected .obj, .obj.gz or one of {MESHLAB_FORMATS}")
    if len(v) == 0:
        raise ValueError(f"{path}: no vertices")
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise ValueError(f"{path}: {bad} vertices have NaN or infinite coordinates")
    return v, f, texture_parts


@dataclass(frozen=True)
class MeshReport:
    """What :func:`inspect_mesh` found. Index arrays are into the original vertex and face order.

    ``representative[i]`` is the first vertex at the same position as vertex ``i`` (``i`` itself when
    unique); ``good_faces`` are the faces that are not degenerate (repeated index or zero area);
    ``unreferenced`` vertices belong to no good face; ``component`` labels each vertex's connected
    component (after merging duplicates; unreferenced vertices get their own labels); ``units`` is
    the guess from the size ("m", "cm", "mm" or "unknown").
    """

    n_vertices: int
    n_faces: int
    representative: NDArray[np.int64]
    good_faces: NDArray[np.bool_]
    unreferenced: NDArray[np.int64]
    component: NDArray[np.int64]
    n_components: int
    diagonal: float
    units: str

    @property
    def n_duplicates(self) -> int:
        return int(np.count_nonzero(self.representative != np.arange(self.n_vertices)))

    def summary(self) -> str:
        return (f"{self.n_vertices} vertices, {self.n_faces} triangles, {self.n_duplicates} duplicate and "
                f"{len(self.unreferenced)} unreferenced vertices, {int((~self.good_faces).sum())} degenerate "
                f"faces, {self.n_components} components, size {self.diagonal:.4g} (looks like {self.units})")


def guess_units(vertices: NDArray[np.float64]) -> tuple[float, str]:
    """(bounding-box diagonal, "m" | "cm" | "mm" | "unknown") for a face or head mesh."""
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0
    for unit, (lo, hi) in UNIT_RANGES.items():
        if lo <= diag < hi:
            return diag, unit
    return diag, "unknown"


def pieces_of(n: int, faces: NDArray[np.int64], joined: NDArray[np.int64] | None = None) -> NDArray[np.int64]:
    """(n,) the connected piece of each of ``n`` vertices over the triangles ``faces`` (m, 3), and the
    vertex pairs ``joined`` (p, 2) taken as one (duplicates); a vertex on neither is a piece of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = [faces[:, :2], faces[:, 1:]]  # two edges of a triangle already join its three corners
    if joined is not None:
        pairs.append(joined)
    edges = np.concatenate(pairs).astype(np.int64, copy=False)
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(adj, directed=False)[1].astype(np.int64)


def first_of_equal_rows(key: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) for each row of ``key`` (n, d) the first row equal to it (itself when unique).

    What ``np.unique(key, axis=0, return_index=True, return_inverse=True)`` gives, by a stable
    lexicographic sort of the columns: 4x faster at 1.7 M rows.
    """
    order = np.lexsort(key.T[::-1])  # stable: equal rows keep their order, the first comes first
    ordered = key[order]
    starts = np.ones(len(key), bool)
    starts[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    first = np.empty(len(key), np.int64)
    first[order] = order[starts][np.cumsum(starts) - 1]
    return first


def snap_close_vertices(vertices: NDArray[np.float64], radius: float,
                        tree: cKDTree | None = None) -> tuple[NDArray[np.float64], int]:
    """Vertices within ``radius`` of one another moved onto one position, so that an exact duplicate
    merge joins them: what VCG's close-vertex merge does before its duplicate removal, on a KD-tree.

    Parameters
    ----------
    vertices : (n, 3) float64, any units; ``radius`` in the same units (>= 0).
    tree : a ``scipy.spatial.cKDTree`` of ``vertices``, if one is at hand.

    Returns
    -------
    (n, 3) float64, the vertices (a copy only when some move), each group of vertices chained by
    distances <= ``radius`` on the position of its lowest-index vertex; and how many moved.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    if not radius >= 0:
        raise ValueError(f"radius: expected a distance >= 0, got {radius!r}")
    tree = cKDTree(v) if tree is None else tree
    pairs = tree.query_pairs(radius, output_type="ndarray") if len(v) and radius > 0 else np.zeros((0, 2), int)
    pairs = pairs[(v[pairs[:, 0]] != v[pairs[:, 1]]).any(axis=1)]  # bitwise twins already merge: no move
    if not len(pairs):
        return v, 0
    members, local = np.unique(pairs, return_inverse=True)
    group = pieces_of(len(members), np.zeros((0, 3), np.int64), local.reshape(-1, 2))
    first = np.full(group.max() + 1, len(v), np.int64)
    np.minimum.at(first, group, members)  # the lowest index of each group
    out = v.copy()
    out[members] = v[first[group]]
    return out, int(np.count_nonzero((out[members] != v[members]).any(axis=1)))


def inspect_mesh(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> MeshReport:
    """Find duplicate and unreferenced vertices, degenerate faces and components; changes nothing."""
    import igl

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    n = len(v)
    diag, units = guess_units(v)
    # duplicates: same position to well below any modelling precision (relative to the mesh size)
    scale = max(diag, LENGTH_EPS_CM)
    representative = first_of_equal_rows(np.round(v / (scale * DUPLICATE_REL)).astype(np.int64))
    fr = representative[f]
    repeated = (fr[:, 0] == fr[:, 1]) | (fr[:, 1] == fr[:, 2]) | (fr[:, 0] == fr[:, 2])
    area2 = igl.doublearea(v, f)  # 10x faster than NumPy's cross product at 1.7 M vertices
    good = ~repeated & (area2 > 2 * SLIVER_AREA_REL * scale**2)
    used = np.zeros(n, bool)
    used[fr[good].ravel()] = True
    used = used[representative]
    unreferenced = np.flatnonzero(~used)
    twins = np.flatnonzero(representative != np.arange(n))  # the faces already use the representatives
    labels = pieces_of(n, fr[good], np.stack([twins, representative[twins]], axis=1))
    # count components among referenced vertices only (each stray vertex is its own "component")
    n_surface = int(np.count_nonzero(np.bincount(labels[used]))) if used.any() else 0
    return MeshReport(n, len(f), representative, good, unreferenced, labels, n_surface, diag, units)
