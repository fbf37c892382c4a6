"""Dense transfer at scan scale: pymeshlab prepares the target, the solve runs on a proxy.

Scans (photogrammetry, structured light) have 0.5-5 M vertices, duplicate vertices, holes, floating
bits. The smoothness solve of :class:`.transfer.DeformationTransfer` grows faster than the mesh
(a 1.7 M-vertex biharmonic system took 11 GiB), and it needs no such resolution: the field it
interpolates is smooth. So:

1. **Preparation** (:func:`prepare_target`, pymeshlab filters): merge close vertices
   (closer than :data:`MERGE_REL` of the bounding-box diagonal: snapped together on a KD-tree, then
   joined by ``meshing_remove_duplicate_vertices``; ``meshing_merge_close_vertices`` does the same in
   two steps of its own, and merges the same vertices at 1.7 M in 5.3 s against 1.6 s), remove
   duplicate faces, zero-area faces and unreferenced vertices (``meshing_remove_duplicate_faces``,
   ``meshing_remove_null_faces``, ``meshing_remove_unreferenced_vertices``), repair non-manifold edges and vertices
   (``meshing_repair_non_manifold_edges``, ``meshing_repair_non_manifold_vertices``). Small
   disconnected pieces and holes are counted (``get_topological_measures``), never changed. The
   :class:`CleaningReport` says what was found. The cleaned mesh only serves the solve: the output
   keeps the file's vertices, count and order.
2. **The proxy** (:func:`decimate_proxy`): above :data:`PROXY_VERTICES`, pymeshlab's quadric edge
   collapse (``meshing_decimation_quadric_edge_collapse``) to :data:`PROXY_SIZE` vertices, boundaries
   kept, and a per-vertex quality that makes collapses near the correspondences :data:`NEAR_WEIGHT`
   times costlier (the face stays dense). A piece over :data:`CLUSTER_ABOVE` times the proxy's size
   is first clustered (:func:`cluster_vertices`, which keeps the lips apart) to about four vertices
   per proxy vertex: the collapse's cost is linear in what it removes. Flat triangles are left out.
3. **The solve** on the proxy (biharmonic, factorised once for all shapes), each correspondence on
   the proxy vertex nearest its target vertex (same connected piece), that vertex moved onto it.
4. **Back to every vertex** (:class:`ProxyMap`): each full-resolution vertex takes the barycentric
   interpolation of the proxy's displacement at its closest point on the proxy, among the proxy
   triangles of its own connected piece (an eyelid never reads the eyeball under it).

Both cores stay busy: pymeshlab's filters and libigl's queries let go of the GIL, so the full mesh's
inspection runs on a thread beside the preparation, the topology count on a copy beside the merge
and the pieces, the carry-back map beside the factorisation, and the two halves of the decimation in
two processes. Large NumPy arrays get ordinary pages (:func:`facemorph.memory.ordinary_pages`).
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..memory import ordinary_pages
from ..meshio import first_of_equal_rows, inspect_mesh, pieces_of, snap_close_vertices
from ..validation import as_array, check_faces, check_vertices
from .transfer import DeformationTransfer, TransferReport

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

#: Targets with more vertices than this are solved on a proxy (below it, on the full mesh: a 110 k
#: mesh factorises in seconds).
PROXY_VERTICES = 200_000
#: The proxy's size, vertices (about twice as many triangles): at 1.7 M, 50 k and 100 k give the same error
#: (benchmarks/scan_transfer.py), and 50 k solves in half the time.
PROXY_SIZE = 50_000
#: Vertices closer than this many median correspondence spacings to a correspondence are the face:
#: their collapses cost NEAR_WEIGHT times more, so the proxy stays dense there.
NEAR_SPACINGS = 3.0
NEAR_WEIGHT = 20.0
#: ... and collapses at the correspondences' own vertices this much more: they stay where they are.
KEEP_WEIGHT = 1e4
#: Above this many vertices, the proxy is decimated in two halves at once (two cores).
PARALLEL_VERTICES = 400_000
#: A piece with more than this many times the triangles it is decimated to is first clustered
#: (:func:`cluster_vertices`): the collapse's cost is linear in what it removes, and at 1.7 M vertices
#: it took 23 s of a 40 s run. At 4 rather than 8 the 420 k head's (5x) is clustered too: its
#: decimation 5.1-6.2 s instead of 10.4-10.8 s, 18.33% error instead of 18.42%.
CLUSTER_ABOVE = 4.0
#: ... on a grid whose cell is this share of the proxy's mean edge (an equilateral mesh of the
#: piece's area and target triangle count): about four vertices per proxy vertex are left to collapse.
CLUSTER_CELL = 0.5
#: A clustered or proxy triangle whose height is under this share of its longest edge is flat, and
#: left out of the solve: a cluster can land on (or, on a file's rounded coordinates, next to) the
#: line between two others, and one such triangle made the 1.7 M proxy's factorisation fail.
FLAT_HEIGHT = 1e-3
#: A cluster's point is its quadric's, pulled toward its vertices' mean by this share of the
#: quadric's mean eigenvalue: 0.01-1 gave the same error at 1.7 M (12.64-12.66%, against 12.87% at
#: the mean), with the captured face's topology as source.
CLUSTER_PULL = 0.1
#: Vertices closer than this share of the bounding-box diagonal are merged (1e-6 of a 30 cm head is
#: 0.3 um: float-printing twins; a modelled gap is wider).
MERGE_REL = 1e-6
#: A connected piece with fewer than this share of the vertices is "small" (reported, not removed).
SMALL_PIECE_SHARE = 0.01
#: Every parameter of the quadric collapse that a call does not set itself, at pymeshlab's documented
#: defaults. pymeshlab keeps some of a filter's last-used values, process-wide, for the parameters a
#: call leaves out: after one ``qualitythr=0`` call elsewhere in a program, a collapse asked for 10 of
#: 64 faces stopped at 54, and the 1.7 M-vertex proxy ran for over 30 CPU-minutes instead of 25 s.
QUADRIC_DEFAULTS = {"targetperc": 0.0, "qualitythr": 0.3, "boundaryweight": 1.0, "preservetopology": False,
                    "optimalplacement": True, "planarquadric": False, "planarweight": 0.001, "selected": False}
#: ... and of the repairs: non-manifold edges by removing faces (method 0, not splitting vertices),
#: non-manifold vertices split without moving the copies apart.
REPAIR_EDGES_METHOD = 0
REPAIR_VERTEX_DISPLACEMENT = 0.0


@dataclass(frozen=True)
class CleaningReport:
    """What :func:`prepare_target` found on the target (counts), and what the solve mesh is."""

    vertices: int
    faces: int
    merged_vertices: int
    duplicate_faces: int
    zero_area_faces: int
    unreferenced_vertices: int
    non_manifold_edges: int
    non_manifold_vertices: int
    pieces: int
    small_pieces: int
    small_piece_vertices: int
    holes: int
    boundary_edges: int
    solve_vertices: int
    solve_faces: int
    seconds: float

    def lines(self) -> list[str]:
        """The report, one finding a line."""
        return [f"{self.vertices} vertices, {self.faces} triangles",
                f"merged {self.merged_vertices} close vertices",
                f"removed {self.duplicate_faces} duplicate and {self.zero_area_faces} zero-area faces, "
                f"{self.unreferenced_vertices} unreferenced vertices (for the solve only)",
                f"repaired {self.non_manifold_edges} non-manifold edges and {self.non_manifold_vertices} "
                "non-manifold vertices",
                f"{self.pieces} connected pieces, {self.small_pieces} small (under {SMALL_PIECE_SHARE:.0%} of the "
                f"vertices; {self.small_piece_vertices} vertices in all; left as they are)",
                f"{self.holes} holes and borders ({self.boundary_edges} boundary edges; left as they are)"]

    def as_dict(self) -> dict[str, int | float]:
        from dataclasses import asdict

        return asdict(self)


def _meshset(vertices: NDArray[np.float64], faces: NDArray[np.int64], quality: NDArray[np.float64] | None = None):
    import pymeshlab as ml

    extra = {} if quality is None else {"v_scalar_array": quality}
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32), **extra))
    return ms


def _arrays(ms) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)


def prepare_target(vertices: ArrayLike, faces: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64],
                                                                  CleaningReport]:
    """The solve mesh (V', F') of a target, cleaned with pymeshlab's filters, and the report.

    The target itself is not changed; ``V'`` is a new vertex set (merged, unreferenced removed).
    """
    return _prepare(vertices, faces)[:3]


def _solve_mesh(ms) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """The mesh set's current mesh as arrays, and the connected piece of each vertex."""
    vs, fs = _arrays(ms)
    return vs, fs, pieces_of(len(vs), fs)


def _prepare(vertices: ArrayLike, faces: ArrayLike, tree: cKDTree | None = None):
    """:func:`prepare_target`, and the connected piece of each solve-mesh vertex (n',); ``tree`` a
    KD-tree of the vertices if one is at hand."""
    import pymeshlab as ml

    t0 = time.perf_counter()
    v = check_vertices("vertices", vertices)
    f = check_faces("faces", faces, len(v))
    # VCG's close merge moves close vertices together, then removes the duplicates; its search took
    # 5.3 s at 1.7 M vertices (and its percentage is of 1/100 of the diagonal: PyMeshLab issue 377)
    diagonal = float(np.linalg.norm(np.ptp(v, axis=0))) if len(v) else 0.0
    snapped, _moved = snap_close_vertices(v, MERGE_REL * diagonal, tree)
    ms = _meshset(snapped, f)
    n0, m0 = ms.current_mesh().vertex_number(), ms.current_mesh().face_number()
    ms.meshing_remove_null_faces()  # first: a face with a repeated index is zero-area, not a duplicate
    m1 = ms.current_mesh().face_number()
    ms.meshing_remove_duplicate_faces()
    m2 = ms.current_mesh().face_number()
    # what the file's own surface has (degenerate and repeated faces, which look non-manifold, gone):
    # measured before merging, which may join pieces that only touch (an eyelid and its socket), on a
    # copy and a thread (pymeshlab's filters let go of the GIL) while this one is merged; a copy is
    # faster than a second mesh set made from the arrays
    measured = ml.MeshSet()
    measured.add_mesh(ms.current_mesh())
    with ThreadPoolExecutor(1) as pool:
        measuring = pool.submit(measured.get_topological_measures)
        ms.meshing_remove_duplicate_vertices()
        n1 = ms.current_mesh().vertex_number()
        ms.meshing_remove_unreferenced_vertices()
        n2 = ms.current_mesh().vertex_number()
        # the solve mesh and its pieces while the count runs: a two-manifold target needs no repair
        vs, fs, label = _solve_mesh(ms)
        found = measuring.result()
    del measured
    nm_edges, nm_vertices = int(found["non_two_manifold_edges"]), int(found["non_two_manifold_vertices"])
    if nm_edges or nm_vertices:  # else no repair (the filters cost seconds), and the arrays stand
        ms.meshing_repair_non_manifold_edges(method=REPAIR_EDGES_METHOD)
        ms.meshing_repair_non_manifold_vertices(vertdispratio=REPAIR_VERTEX_DISPLACEMENT)
        ms.meshing_remove_unreferenced_vertices()
        vs, fs, label = _solve_mesh(ms)
    # holes are counted on a two-manifold surface (pymeshlab gives -1 otherwise): after the repair then
    holes = found if found["number_holes"] >= 0 else ms.get_topological_measures()
    n = len(vs)
    pieces = int(label.max()) + 1 if n else 0
    sizes = np.bincount(label, minlength=pieces)
    small = sizes < SMALL_PIECE_SHARE * n
    report = CleaningReport(
        vertices=n0, faces=m0, merged_vertices=n0 - n1, duplicate_faces=m1 - m2, zero_area_faces=m0 - m1,
        unreferenced_vertices=n1 - n2, non_manifold_edges=nm_edges, non_manifold_vertices=nm_vertices,
        pieces=int(pieces), small_pieces=int(small.sum()), small_piece_vertices=int(sizes[small].sum()),
        holes=max(int(holes["number_holes"]), 0), boundary_edges=int(holes["boundary_edges"]),
        solve_vertices=n, solve_faces=len(fs), seconds=time.perf_counter() - t0)
    log.info("target preparation: %s", "; ".join(report.lines()))
    return vs, fs, report, label


def cluster_vertices(vertices: ArrayLike, faces: ArrayLike, cell: float, fixed: ArrayLike | None = None,
                     centres: ArrayLike | None = None
                     ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Vertex clustering that keeps sheets apart: a fast first pass before an edge collapse.

    The vertices in one cube of a grid of side ``cell`` whose normals lean toward the same one of the
    six axis directions, and which are joined by edges inside the cube, become one vertex. So two
    surfaces closer than a cell (the upper and the lower lip, an eyelid and the eyeball) are never
    merged, nor the two sides of a fold (a lip's margin). The vertex is at the point nearest the
    planes of the cluster's triangles (Lindstrom 2000, :func:`_quadric_positions`): the mean would
    round off a crease (a lip's margin, an eyelid's rim). A triangle that loses a corner is dropped, a triangle
    repeated (in either orientation) is kept once, and a flat one (:func:`_flat`) is left out.
    Unlike an edge collapse, clustering may leave non-manifold edges: it serves a proxy's first pass,
    where the collapse that follows sets the surface. (pymeshlab's ``meshing_decimation_clustering``
    and Open3D's ``simplify_vertex_clustering`` cluster by position alone, and join the lips.)

    Parameters
    ----------
    vertices : (n, 3) float64; faces : (m, 3) int64.
    cell : the grid's side, in the vertices' units (> 0).
    fixed : (n,) bool, optional. Vertices left as they are, each a cluster of its own.
    centres : (n,) bool, optional. Vertices that keep their positions as their clusters' points:
        within two cells of one, the vertices of a cube go with their nearest centre (so two centres
        never share a cluster).

    Returns
    -------
    (c, 3) float64 the cluster vertices, (m', 3) int64 the triangles on them (in the input's order),
    and (n,) int64 each input vertex's cluster.
    """
    v = check_vertices("vertices", vertices)
    f = check_faces("faces", faces, len(v))
    if not (np.isfinite(cell) and cell > 0):
        raise ValueError(f"cell: expected a grid side > 0, got {cell}")
    alone = np.zeros(len(v), bool) if fixed is None else as_array("fixed", fixed, bool).reshape(-1)
    if alone.shape != (len(v),):
        raise ValueError(f"fixed: expected ({len(v)},) flags, got {alone.shape}")
    if not len(f):
        return v.copy(), f.copy(), np.arange(len(v), dtype=np.int64)
    import igl

    normal = igl.per_vertex_normals(v, f)
    axis = np.argmax(np.abs(normal), axis=1)
    side = 2 * axis + (normal[np.arange(len(v)), axis] > 0)
    columns = [np.floor((v - v.min(axis=0)) / cell).astype(np.int64), side]
    anchor = np.zeros(len(v), bool) if centres is None else as_array("centres", centres, bool).reshape(-1)
    if anchor.shape != (len(v),):
        raise ValueError(f"centres: expected ({len(v)},) flags, got {anchor.shape}")
    if anchor.any():
        from scipy.spatial import cKDTree

        nearest = cKDTree(v[anchor]).query(v, distance_upper_bound=2.0 * cell)[1]
        columns.append(np.where(nearest < anchor.sum(), nearest, -1))
    key = np.column_stack(columns)
    # within a cell and a direction, only what edges inside it join: each such group is a cluster
    edges = np.concatenate([f[:, :2], f[:, 1:], f[:, ::2]])
    inside = ~alone[edges[:, 0]] & ~alone[edges[:, 1]] & (key[edges[:, 0]] == key[edges[:, 1]]).all(axis=1)
    group = pieces_of(len(v), np.zeros((0, 3), np.int64), edges[inside])
    label = np.unique(group, return_inverse=True)[1].reshape(-1).astype(np.int64)
    count = np.bincount(label)
    clustered = np.column_stack([np.bincount(label, v[:, i], len(count)) for i in range(3)]) / count[:, None]
    clustered = _quadric_positions(v, f, label, clustered)
    clustered[label[alone]] = v[alone]  # exactly (a fixed vertex is alone in its cluster)
    clustered[label[anchor]] = v[anchor]
    tri = label[f]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 2] != tri[:, 0])]
    first = first_of_equal_rows(np.sort(tri, axis=1))
    tri = tri[first == np.arange(len(tri))]
    # a cluster can land on the line between two others (exactly, on a midpoint-subdivided surface)
    return clustered, tri[~_flat(clustered, tri)], label


def _quadric_positions(vertices: NDArray[np.float64], faces: NDArray[np.int64], label: NDArray[np.int64],
                       mean: NDArray[np.float64]) -> NDArray[np.float64]:
    """(c, 3) each cluster's point of least squared distance to the planes of its vertices'
    triangles (area-weighted: Lindstrom 2000), pulled toward its vertices' mean by
    :data:`CLUSTER_PULL` of the quadric's mean eigenvalue (so a flat cluster stays at its mean)."""
    from scipy.sparse import csr_matrix

    corner = vertices[faces]
    normal = np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
    area2 = np.linalg.norm(normal, axis=1)
    unit = normal / np.maximum(area2, np.finfo(float).tiny)[:, None]
    outer = (unit[:, :, None] * unit[:, None, :] * area2[:, None, None]).reshape(-1, 9)
    rhs = unit * (np.einsum("ij,ij->i", unit, corner[:, 0]) * area2)[:, None]
    c, m = len(mean), len(faces)
    # each triangle's plane counts for the cluster of each of its corners: one sparse sum
    incidence = csr_matrix((np.ones(3 * m), (label[faces].reshape(-1), np.repeat(np.arange(m), 3))), shape=(c, m))
    summed = incidence @ np.hstack([outer, rhs])
    a, b = summed[:, :9].reshape(c, 3, 3), summed[:, 9:]
    pull = CLUSTER_PULL * np.trace(a, axis1=1, axis2=2) / 3.0 + np.finfo(float).tiny
    return np.linalg.solve(a + pull[:, None, None] * np.eye(3), (b + pull[:, None] * mean)[:, :, None])[:, :, 0]


def _flat(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(m,) the triangles lower than :data:`FLAT_HEIGHT` of their longest edge: their cotangents
    would make the solve singular."""
    import igl

    corner = vertices[faces]
    area2 = igl.doublearea(vertices, faces)
    longest2 = np.max(np.sum((corner - np.roll(corner, 1, axis=1)) ** 2, axis=2), axis=1)
    return area2 <= FLAT_HEIGHT * longest2


def _clustered(vertices: NDArray[np.float64], faces: NDArray[np.int64], quality: NDArray[np.float64],
               target_faces: int) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """The first pass of :func:`_decimate` on a large piece: :func:`cluster_vertices` on a cell of
    :data:`CLUSTER_CELL` proxy edges, the boundaries (the halves' cut among them) fixed and the
    correspondences' own vertices the centres of theirs; each cluster's quality the mean of its
    vertices' (a correspondence's :data:`KEEP_WEIGHT`)."""
    import igl

    area = 0.5 * float(igl.doublearea(vertices, faces).sum())
    edge = np.sqrt(4.0 * area / (np.sqrt(3.0) * max(target_faces, 1)))
    border = np.zeros(len(vertices), bool)
    on_border = np.asarray(igl.is_border_vertex(faces), bool)
    border[: len(on_border)] = on_border
    # a correspondence as a centre, not fixed alone: a fine ring in a coarse mesh made the collapse
    # slide it along its tangent plane (0.4 points more error)
    keep = quality >= KEEP_WEIGHT
    v, f, label = cluster_vertices(vertices, faces, CLUSTER_CELL * edge, border, keep)
    q = np.bincount(label, quality, len(v)) / np.bincount(label, minlength=len(v))
    q[label[keep]] = KEEP_WEIGHT
    log.debug("proxy first pass: %d vertices clustered to %d (cell %.3g)", len(vertices), len(v), CLUSTER_CELL * edge)
    return v, f, q


def _decimate(vertices: NDArray[np.float64], faces: NDArray[np.int64], quality: NDArray[np.float64],
              target_faces: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    if len(faces) > CLUSTER_ABOVE * target_faces:
        vertices, faces, quality = _clustered(vertices, faces, quality, target_faces)
    ms = _meshset(vertices, faces, quality)
    # autoclean drops the vertices the collapses left unreferenced; every other parameter stated
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=max(int(target_faces), 4), preserveboundary=True,
                                                preservenormal=True, qualityweight=True, autoclean=True,
                                                **QUADRIC_DEFAULTS)
    return _arrays(ms)


#: What the forked half of :func:`decimate_proxy` decimates (set only while it runs, one at a time).
_HALVES = None
_HALVES_LOCK = threading.Lock()


def _decimate_half(first: bool) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    vertices, faces, keep_near, mask, target = _HALVES
    mask = mask if first else ~mask
    v, f = _submesh(vertices, faces, mask)
    return _decimate(v, f, _quality(v, keep_near), target * mask.sum() / len(faces))


def _quality(vertices: NDArray[np.float64], keep_near: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n,) the collapse weight of each vertex: NEAR_WEIGHT near the points ``keep_near``, KEEP_WEIGHT on them."""
    from scipy.spatial import cKDTree

    tree = cKDTree(keep_near)
    spacing = float(np.median(tree.query(keep_near, k=2)[0][:, 1])) if len(keep_near) > 1 else 1.0
    dist = tree.query(vertices)[0]
    quality = np.where(dist < NEAR_SPACINGS * spacing, NEAR_WEIGHT, 1.0)
    quality[dist <= 1e-12 * (1.0 + spacing)] = KEEP_WEIGHT  # the correspondences themselves stay put
    return quality


def _submesh(vertices, faces, mask):
    """The faces ``mask`` selects, on their own vertices (in their order)."""
    sub = faces[mask]
    marked = np.zeros(len(vertices), bool)
    marked[sub.reshape(-1)] = True
    used = np.flatnonzero(marked)
    local = np.full(len(vertices), -1, np.int64)
    local[used] = np.arange(len(used))
    return vertices[used], local[sub]


def decimate_proxy(vertices: NDArray[np.float64], faces: NDArray[np.int64], keep_near: NDArray[np.float64],
                   size: int = PROXY_SIZE, workers: int = 2) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A proxy of about ``size`` vertices by quadric edge collapse (pymeshlab), boundaries kept, dense
    near the points ``keep_near`` (the correspondences' positions). Vertices no face uses are left out.

    Above :data:`PARALLEL_VERTICES` and with ``workers`` >= 2, the mesh is cut in two along its
    widest axis and the halves are decimated at once, one in a forked process: the cut is a boundary
    of both, which the collapse keeps vertex for vertex, so the halves join again exactly.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    if size < 100:
        raise ValueError(f"size: expected a proxy of >= 100 vertices, got {size}")
    target = 2 * size
    if len(faces) < 2 * PARALLEL_VERTICES or workers < 2 or "fork" not in multiprocessing.get_all_start_methods():
        v, f = _submesh(vertices, faces, np.ones(len(faces), bool))
        return _without_flat(*_decimate(v, f, _quality(v, keep_near), target))
    axis = int(np.argmax(np.ptp(vertices, axis=0)))
    centre = vertices[:, axis][faces].mean(axis=1)
    first = centre < np.median(centre)
    global _HALVES
    # the forked process reads the mesh from its copy of this process's memory (nothing pickled) and
    # cuts its half out itself, while this one cuts the other
    with _HALVES_LOCK:
        _HALVES = (vertices, faces, keep_near, first, target)
        try:
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
                other = pool.submit(_decimate_half, False)
                mine = _decimate_half(True)
                theirs = other.result()
        finally:
            _HALVES = None
    v = np.concatenate([mine[0], theirs[0]])
    f = np.concatenate([mine[1], theirs[1] + len(mine[0])])
    merged, inverse = np.unique(v, axis=0, return_inverse=True)  # the cut's vertices, in both halves
    return _without_flat(merged, inverse.reshape(-1)[f])


def _without_flat(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> tuple[NDArray[np.float64],
                                                                                   NDArray[np.int64]]:
    """The proxy without flat triangles (:func:`_flat`), and the vertices only they used."""
    flat = _flat(vertices, faces)
    if flat.any():
        log.info("proxy: %d flat triangles left out of the solve", int(flat.sum()))
        return _submesh(vertices, faces, ~flat)
    return vertices, faces


class ProxyMap:
    """Each point's closest point on a proxy mesh, as barycentric weights of one proxy triangle, found
    among the proxy triangles of the point's own connected piece.

    Parameters
    ----------
    points : (n, 3) the full-resolution vertices; ``point_piece`` (n,) their piece labels.
    proxy_vertices, proxy_faces : the proxy; ``proxy_piece`` (p,) the piece label of each proxy vertex.
    """

    def __init__(self, points: NDArray[np.float64], point_piece: NDArray[np.int64], proxy_vertices: NDArray[np.float64],
                 proxy_faces: NDArray[np.int64], proxy_piece: NDArray[np.int64]) -> None:
        import igl

        n = len(points)
        self.corner = np.zeros((n, 3), np.int64)
        self.weight = np.zeros((n, 3))
        self.distance = np.full(n, np.inf)
        face_piece = proxy_piece[proxy_faces[:, 0]]
        order = np.argsort(point_piece, kind="stable")
        pieces = np.unique(point_piece)
        bounds = np.searchsorted(point_piece[order], pieces, side="left")
        ends = np.append(bounds[1:], n)
        # the largest piece first: its query starts before a solver's factorisation beside it holds the
        # GIL (cholespy's does), and runs on through it
        for j in np.argsort(bounds - ends, kind="stable"):
            piece = pieces[j]
            idx = order[bounds[j] : ends[j]]
            fsel = proxy_faces[face_piece == piece]
            if not len(fsel):  # the piece vanished in the proxy (a speck): the whole proxy
                fsel = proxy_faces
            d2, fi, c = igl.point_mesh_squared_distance(points[idx], proxy_vertices, fsel)
            tri = fsel[np.asarray(fi, np.int64)]
            a, b, cc = (np.ascontiguousarray(proxy_vertices[tri[:, i]]) for i in range(3))
            w = igl.barycentric_coordinates(np.ascontiguousarray(c), a, b, cc)
            self.corner[idx], self.weight[idx], self.distance[idx] = tri, w, np.sqrt(np.maximum(d2, 0))

    def apply(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k, n, 3) the points' interpolation of per-proxy-vertex values (k, p, 3)."""
        return gather(np.arange(len(self.corner)), self.corner, self.weight, values, len(self.corner))


@functools.cache
def _gather_kernel():
    """out[:, i] = sum_c weight[i, c] * values[:, corner[i, c]], rows in parallel (numba, disk-cached)."""
    from ..kernels import parallel_numba

    numba = parallel_numba()

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def gather(rows, corner, weight, values, out):  # pragma: no cover - compiled
        k = out.shape[0]
        for j in numba.prange(len(rows)):
            i = rows[j]
            a, b, c = corner[j, 0], corner[j, 1], corner[j, 2]
            wa, wb, wc = weight[j, 0], weight[j, 1], weight[j, 2]
            for s in range(k):
                for x in range(3):
                    col = 3 * s + x
                    out[s, i, x] = wa * values[a, col] + wb * values[b, col] + wc * values[c, col]

    return gather


def gather(rows: NDArray[np.int64], corner: NDArray[np.int64], weight: NDArray[np.float64],
           values: NDArray[np.float64], n_rows: int) -> NDArray[np.float64]:
    """(k, n_rows, 3) contiguous: rows ``rows`` the barycentric interpolation of per-proxy-vertex values
    (k, p, 3) at ``corner`` with ``weight`` (len(rows), 3); the other rows zero. Written in place in
    the model's layout (2 GB for 53 shapes at 1.7 M vertices: a transposing copy afterwards took 9 s).
    Compiled, both cores: 3x faster than the sparse product here."""
    k, p = values.shape[:2]
    flat = np.ascontiguousarray(values.transpose(1, 0, 2)).reshape(p, 3 * k)  # each corner's k shapes together
    out = np.zeros((k, n_rows, 3)) if len(rows) < n_rows else np.empty((k, n_rows, 3))
    _gather_kernel()(rows, corner, weight, flat, out)
    return out


def _tree(points: NDArray[np.float64]):
    """A KD-tree for a few nearest-point queries: unbalanced and loose, it builds 3x faster."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _full_resolution(vertices: NDArray[np.float64], faces: NDArray[np.int64]):
    """The full mesh's :class:`~facemorph.meshio.MeshReport`; the carry-back kernel loaded."""
    _gather_kernel()
    return inspect_mesh(vertices, faces)


class ProxyTransfer:
    """:class:`.transfer.DeformationTransfer` for scan-size targets: prepared, solved on a proxy, and
    carried back to every vertex. Same arguments and :meth:`transfer` as ``DeformationTransfer``,
    plus ``proxy_size``; ``report`` is the proxy solve's, ``cleaning`` the :class:`CleaningReport`,
    ``proxy_mesh`` the proxy (vertices (p, 3), faces (q, 3)) and ``snap_distance`` (c,) how far each
    correspondence's nearest proxy vertex was moved onto it (target units)."""

    @ordinary_pages()
    def __init__(self, target_vertices: ArrayLike, target_faces: ArrayLike, target_index: ArrayLike,
                 source_points: ArrayLike, proxy_size: int = PROXY_SIZE, **kwargs) -> None:
        from scipy.spatial import cKDTree

        t0 = time.perf_counter()
        v = check_vertices("target_vertices", target_vertices)
        f = check_faces("target_faces", target_faces, len(v))
        idx = as_array("target_index", target_index, np.int64).reshape(-1)
        if len(idx) < 3 or idx.min() < 0 or idx.max() >= len(v):
            raise ValueError(f"target_index: expected at least 3 indices in [0, {len(v)}), got {len(idx)}")
        self.n = len(v)
        # the full mesh's own pieces are needed only after the decimation: a thread finds them (and
        # loads the compiled carry-back) while pymeshlab prepares the target
        tree = _tree(v)
        with ThreadPoolExecutor(1) as pool:
            full = pool.submit(_full_resolution, v, f)
            vs, fs, self.cleaning, piece = _prepare(v, f, tree)
            t1 = time.perf_counter()
            # only the pieces the correspondences reach are solved (the others do not move, or move rigidly)
            reached = np.unique(piece[_tree(vs).query(v[idx])[1]])
            fs = fs[np.isin(piece[fs[:, 0]], reached)]
            rep = full.result()  # before the decimation, which takes both cores
        if np.bincount(piece)[reached].sum() > proxy_size:
            pv, pf = decimate_proxy(vs, fs, v[idx], proxy_size)
        else:
            pv, pf = _submesh(vs, fs, np.ones(len(fs), bool))
        self.decimate_seconds = time.perf_counter() - t1
        self.proxy_vertices = len(pv)
        # the pieces of the full mesh, and of the proxy by its nearest full-resolution vertex
        full_piece = rep.component
        proxy_piece = full_piece[tree.query(pv)[1]]
        # each correspondence on the nearest proxy vertex of its own piece
        pidx = np.empty(len(idx), np.int64)
        for piece in np.unique(full_piece[idx]):
            sel = np.flatnonzero(full_piece[idx] == piece)
            cand = np.flatnonzero(proxy_piece == piece)
            if not len(cand):
                cand = np.arange(len(pv))
            pidx[sel] = cand[cKDTree(pv[cand]).query(v[idx[sel]])[1]]
        self.snap_distance = np.linalg.norm(pv[pidx] - v[idx], axis=1)
        # ... and that vertex moved onto it (the first of several sharing one): after the clustering
        # first pass the mesh around a correspondence is as coarse as the rest, and the collapse may
        # slide it along its tangent plane despite its weight (0.08 cm at most at 1.7 M vertices)
        pinned = np.unique(pidx, return_index=True)[1]
        pv = pv.copy()
        pv[pidx[pinned]] = v[idx[pinned]]
        self.proxy_mesh = (pv, pf)
        t2 = time.perf_counter()
        mapped = np.ones(self.n, bool)
        mapped[rep.unreferenced] = False
        mapped &= np.isin(full_piece, proxy_piece)
        self._referenced = np.flatnonzero(mapped)
        self._unreached = np.flatnonzero(~mapped)
        self._far = kwargs.get("far", "still")
        self._v = v
        # the carry-back map on a thread while the solve is factorised (libigl lets go of the GIL)
        with ThreadPoolExecutor(1) as pool:
            mapping = pool.submit(ProxyMap, v[self._referenced], full_piece[self._referenced], pv, pf, proxy_piece)
            self._dt = DeformationTransfer(pv, pf, pidx, source_points, **kwargs)
            self.solve_seconds = time.perf_counter() - t2
            self._map = mapping.result()
        self.map_seconds = time.perf_counter() - t2
        self.setup_seconds = time.perf_counter() - t0
        rpt = self._dt.report
        self.report = TransferReport(rep, rpt.n_constrained, rpt.n_far, rpt.n_free, rpt.scale, rpt.far_distance,
                                     self.setup_seconds, rpt.n_fading)
        log.info("scan transfer: prepared in %.1f s, proxy of %d vertices in %.1f s, solve set up in %.1f s, "
                 "mapped back in %.1f s; proxy vertices moved onto the correspondences by %.3g target units (median)",
                 self.cleaning.seconds, len(pv), self.decimate_seconds, self.solve_seconds, self.map_seconds,
                 float(np.median(self.snap_distance)))

    @ordinary_pages()
    def transfer(self, deltas: ArrayLike) -> NDArray[np.float64]:
        """Target deltas (k, n, 3) for source deltas (k, c, 3) at the correspondences."""
        z = self._dt.transfer(deltas)
        out = gather(self._referenced, self._map.corner, self._map.weight, z, self.n)
        if self._far == "rigid" and len(self._unreached):
            out[:, self._unreached] = self._dt.rigid_at(deltas, self._v[self._unreached])
        return out


def make_transfer(target_vertices: ArrayLike, target_faces: ArrayLike, target_index: ArrayLike,
                  source_points: ArrayLike, proxy: str | int = "auto", **kwargs):
    """:class:`ProxyTransfer` when ``proxy`` is ``"auto"`` and the target has more than
    :data:`PROXY_VERTICES` vertices, or when ``proxy`` is a proxy size; else the full
    :class:`.transfer.DeformationTransfer` (``proxy="off"``)."""
    n = len(np.asarray(target_vertices))
    if not (proxy in ("auto", "off") or (isinstance(proxy, int) and proxy >= 100)):
        raise ValueError(f"proxy: expected 'auto', 'off' or a proxy size >= 100 vertices, got {proxy!r}")
    if proxy == "off" or (proxy == "auto" and n <= PROXY_VERTICES):
        return DeformationTransfer(target_vertices, target_faces, target_index, source_points, **kwargs)
    size = PROXY_SIZE if proxy == "auto" else int(proxy)
    return ProxyTransfer(target_vertices, target_faces, target_index, source_points, proxy_size=size, **kwargs)
