"""The blendshape model: S(a) = B0 + sum_j a_j * W[g_j][:, None] * D_j.

Arrays (the library's contract): neutral ``(n, 3) float64`` cm; deltas ``(k, n, 3) float64`` cm;
faces ``(m, 3) int64``; group_weights ``(g, n) float64`` in [0, 1]; shape_group ``(k,) int64``;
names ``k`` strings; group_names ``g`` strings. Weights ``a`` are in [0, 1]; a finished model's fit lets
generated shapes go past 1, to its overdrive (:class:`facemorph.blendshapes.GenerationSettings`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..files import load_npz, save_npz, scalar_int
from ..validation import as_array, check_faces, check_shape, check_vertices

#: Version of the model npz layout, stored as ``format_version``.
MODEL_FORMAT_VERSION = 1


@dataclass
class BlendshapeModel:
    """A blendshape model on a triangle mesh.

    Attributes
    ----------
    neutral : (n, 3) float64
        The user's neutral B0, cm.
    deltas : (k, n, 3) float64
        Delta shapes D_j, cm.
    names : list of str
        One name per shape.
    faces : (m, 3) int64
        Triangles, 0-based, counter-clockwise.
    group_weights : (g, n) float64
        Per-vertex vertex-group weights W in [0, 1].
    shape_group : (k,) int64
        The group of each shape.
    group_names : list of str
        One name per group.
    """

    neutral: NDArray[np.float64]
    faces: NDArray[np.int64]
    group_weights: NDArray[np.float64]
    group_names: list[str]
    deltas: NDArray[np.float64] = field(default=None)  # type: ignore[assignment]
    names: list[str] = field(default_factory=list)
    shape_group: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.neutral = check_vertices("neutral", self.neutral)
        n = len(self.neutral)
        self.faces = check_faces("faces", self.faces, n)
        gw = as_array("group_weights", self.group_weights, np.float64)
        if gw.ndim == 1:
            gw = gw[None]
        check_shape("group_weights", gw, (None, n))
        if len(gw) == 0 or np.any(~np.isfinite(gw)) or gw.min() < 0 or gw.max() > 1:
            raise ValueError(f"group_weights: expected (g, {n}) values in [0, 1] with g >= 1, got shape {gw.shape}")
        self.group_weights = gw
        self.group_names = [str(x) for x in self.group_names]
        if len(self.group_names) != len(gw):
            raise ValueError(f"group_names: expected {len(gw)} names, got {len(self.group_names)}")
        d = np.zeros((0, n, 3)) if self.deltas is None else as_array("deltas", self.deltas, np.float64)
        if d.size == 0:
            d = d.reshape(0, n, 3)
        check_shape("deltas", d, (None, n, 3))
        if not np.all(np.isfinite(d)):
            raise ValueError("deltas: expected finite values, got NaN or inf")
        self.deltas = d
        k = len(d)
        self.names = [str(x) for x in self.names]
        if len(self.names) != k:
            raise ValueError(f"names: expected {k} names (one per delta), got {len(self.names)}")
        sg = np.zeros(0, np.int64) if self.shape_group is None else as_array("shape_group", self.shape_group, np.int64)
        check_shape("shape_group", sg.reshape(-1), (k,))
        sg = sg.reshape(-1)
        if k and (sg.min() < 0 or sg.max() >= len(gw)):
            raise ValueError(f"shape_group: expected group indices in [0, {len(gw)}), got {sg.min()}..{sg.max()}")
        self.shape_group = sg

    # --- sizes and evaluation ---------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return len(self.neutral)

    @property
    def n_shapes(self) -> int:
        return len(self.deltas)

    def effective_deltas(self) -> NDArray[np.float64]:
        """(k, n, 3): each delta times its group's per-vertex weight, W[g_j][:, None] * D_j."""
        return self.group_weights[self.shape_group][:, :, None] * self.deltas

    def effective_delta(self, j: int, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """(n, 3): shape ``j``'s row of :meth:`effective_deltas`, without the (k, n, 3) array (gigabytes
        for a scan-size rig); into ``out`` (n, 3) float64 when given (a loop over shapes reuses it)."""
        if out is not None and (out.shape != (self.n_vertices, 3) or out.dtype != np.float64):
            raise ValueError(f"out: expected a ({self.n_vertices}, 3) float64 array, got {out.dtype} {out.shape}")
        return np.multiply(self.group_weights[self.shape_group[j]][:, None], self.deltas[j], out=out)

    def evaluate(self, weights: ArrayLike) -> NDArray[np.float64]:
        """S(a) for weights (k,) -> (n, 3), or (T, k) -> (T, n, 3)."""
        a = as_array("weights", weights, np.float64)
        if a.shape[-1:] != (self.n_shapes,) or a.ndim > 2:
            raise ValueError(f"weights: expected ({self.n_shapes},) or (T, {self.n_shapes}), got {a.shape}")
        eff = self.effective_deltas().reshape(self.n_shapes, 3 * self.n_vertices)
        out = self.neutral.reshape(-1) + a @ eff
        return out.reshape(*a.shape[:-1], self.n_vertices, 3)

    # --- editing ----------------------------------------------------------------------------------

    def with_shape(self, delta: ArrayLike, name: str, group: int = 0) -> BlendshapeModel:
        """A new model with one more shape (this one is unchanged)."""
        d = check_vertices("delta", delta, self.n_vertices)
        if not 0 <= int(group) < len(self.group_weights):
            raise ValueError(f"group: expected 0..{len(self.group_weights) - 1}, got {group}")
        return replace(self, deltas=np.concatenate([self.deltas, d[None]]), names=[*self.names, str(name)],
                       shape_group=np.append(self.shape_group, int(group)))

    def with_deltas(self, deltas: ArrayLike) -> BlendshapeModel:
        """A new model with every delta replaced (same names and groups), e.g. after refinement."""
        return replace(self, deltas=deltas)

    def without_shapes(self, indices: ArrayLike) -> BlendshapeModel:
        """A new model with the given shapes removed."""
        keep = np.setdiff1d(np.arange(self.n_shapes), as_array("indices", indices, np.int64))
        return replace(self, deltas=self.deltas[keep], names=[self.names[i] for i in keep],
                       shape_group=self.shape_group[keep])

    # --- files ------------------------------------------------------------------------------------

    def arrays(self) -> dict[str, NDArray]:
        """The npz layout (documented in the README)."""
        return {"format_version": np.int64(MODEL_FORMAT_VERSION), "neutral": self.neutral,
                "deltas": self.deltas, "names": np.array(self.names, dtype=np.str_),
                "faces": self.faces, "group_weights": self.group_weights,
                "group_names": np.array(self.group_names, dtype=np.str_), "shape_group": self.shape_group}

    def save(self, path: str | Path) -> Path:
        """Write the model npz atomically."""
        return save_npz(path, self.arrays())

    @classmethod
    def from_arrays(cls, data: dict[str, NDArray], source: str = "model") -> BlendshapeModel:
        version = scalar_int(data, "format_version", source, MODEL_FORMAT_VERSION)
        if version > MODEL_FORMAT_VERSION:
            raise ValueError(f"{source}: model format {version} is newer than this facemorph reads "
                             f"({MODEL_FORMAT_VERSION}); upgrade facemorph")
        missing = [k for k in ("neutral", "faces") if k not in data]
        if missing:
            raise ValueError(f"{source}: missing arrays {missing}")
        neutral = np.asarray(data["neutral"])
        if neutral.ndim != 2 or neutral.shape[1:] != (3,):
            raise ValueError(f"{source}: neutral: expected shape (n, 3), got {neutral.shape}")
        n = len(neutral)
        try:
            gw = data.get("group_weights", np.ones((1, n)))
            names = data.get("names", np.array([], np.str_))
            group_names = data.get("group_names", np.array([f"group{i}" for i in range(len(np.atleast_2d(gw)))]))
            deltas = data.get("deltas", np.zeros((0, n, 3)))
            sg = data.get("shape_group", np.zeros(len(np.atleast_1d(deltas)), np.int64))
            return cls(neutral=data["neutral"], faces=data["faces"], group_weights=gw,
                       group_names=[str(x) for x in np.atleast_1d(group_names)], deltas=deltas,
                       names=[str(x) for x in np.atleast_1d(names)], shape_group=sg)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> BlendshapeModel:
        """Read a model npz (``allow_pickle=False``); ``ValueError`` naming the file on bad content."""
        return cls.from_arrays(load_npz(path), str(path))
