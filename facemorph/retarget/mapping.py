"""The conversion matrix of the paper: target weights ``b = clip(A @ a, 0, 1)``.

``A`` is (t, s): one column per source shape, one row per target shape, entries >= 0. It is written
and read as a commented TOML map, one table per source shape listing (target shape, weight) pairs::

    # facemorph conversion map: target weight = sum over source shapes of weight * source weight
    format = 1
    [map.jaw_open]          # source shape name
    jawOpen = 1.0           # target shape name = weight (>= 0)
    mouthFunnel = 0.2
    [map."shape 3 (left eye)"]
    eyeBlinkLeft = 1.0

Source shapes without a table, and target shapes nobody maps to, get zero. Errors name the file and
the line: TOML syntax, unknown keys, unknown shape names, and weights that are negative or not numbers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..files import atomic_write
from ..tomlfile import read_toml, toml_key
from ..validation import as_array

log = logging.getLogger(__name__)

MAP_FORMAT_VERSION = 1


@dataclass
class ConversionMap:
    """A conversion matrix between named source and target shapes.

    Attributes
    ----------
    source_names : list of str, s names.
    target_names : list of str, t names.
    matrix : (t, s) float64, entries >= 0.
    fit_error : (s,) float64 or None; when solved, each source shape's relative residual
        (|target rig at b_j - source shape j| / |source shape j| at the correspondences).
    """

    source_names: list[str]
    target_names: list[str]
    matrix: NDArray[np.float64]
    fit_error: NDArray[np.float64] | None = None
    comment: str = ""

    def __post_init__(self) -> None:
        self.source_names = [str(n) for n in self.source_names]
        self.target_names = [str(n) for n in self.target_names]
        a = as_array("matrix", self.matrix, np.float64)
        want = (len(self.target_names), len(self.source_names))
        if a.shape != want:
            raise ValueError(f"matrix: expected shape (targets, sources) = {want}, got {a.shape}")
        if not np.isfinite(a).all() or (a < 0).any():
            raise ValueError("matrix: expected finite entries >= 0")
        self.matrix = a
        if self.fit_error is not None:
            self.fit_error = as_array("fit_error", self.fit_error, np.float64).reshape(-1)
            if len(self.fit_error) != want[1]:
                raise ValueError(f"fit_error: expected ({want[1]},), got {self.fit_error.shape}")

    def apply(self, weights: ArrayLike) -> NDArray[np.float32]:
        """Target weights (T, t) float32 in [0, 1] from source weights (T, s); NaN rows stay NaN."""
        a = as_array("weights", weights, np.float64)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != len(self.source_names):
            raise ValueError(f"weights: expected shape (T, {len(self.source_names)}) for the map's source "
                             f"shapes, got {a.shape}")
        return np.clip(a @ self.matrix.T, 0.0, 1.0).astype(np.float32)  # NaN propagates through clip

    def aligned_to(self, source_names: list[str], target_names: list[str] | None = None) -> ConversionMap:
        """The same map with its columns in the order of ``source_names`` and its rows in the order of
        ``target_names`` (default: its own); shapes it does not mention get zero.

        Raises ValueError when the map gives weight to a shape not in those lists.
        """
        target_names = list(self.target_names if target_names is None else target_names)
        for names, mine, weight, what in ((source_names, self.source_names, self.matrix.any(axis=0), "source"),
                                          (target_names, self.target_names, self.matrix.any(axis=1), "target")):
            unknown = [n for n, used in zip(mine, weight, strict=True) if used and n not in names]
            if unknown:
                raise ValueError(f"map: {what} shapes {unknown[:5]} are not among the {what} shapes {names[:8]}...")
        cols = {n: j for j, n in enumerate(self.source_names)}
        rows = {n: i for i, n in enumerate(self.target_names)}
        a = np.zeros((len(target_names), len(source_names)))
        new_c = [j for j, n in enumerate(source_names) if n in cols]
        new_r = [i for i, n in enumerate(target_names) if n in rows]
        old_c = [cols[source_names[j]] for j in new_c]
        old_r = [rows[target_names[i]] for i in new_r]
        a[np.ix_(new_r, new_c)] = self.matrix[np.ix_(old_r, old_c)]
        err = None
        if self.fit_error is not None:
            err = np.array([self.fit_error[cols[n]] if n in cols else np.nan for n in source_names])
        return ConversionMap(list(source_names), target_names, a, err, self.comment)


def load_map(path: str | Path, source_names: list[str], target_names: list[str]) -> ConversionMap:
    """Read a TOML map (see the module doc) against the known source and target shape names."""
    doc = read_toml(path)
    data = doc.data
    doc.check_keys(data, {"format", "map", "comment"})
    version = data.get("format", MAP_FORMAT_VERSION)
    if not isinstance(version, int) or isinstance(version, bool) or version > MAP_FORMAT_VERSION:
        raise doc.error(f"format {version!r} is not supported (this facemorph reads format "
                        f"{MAP_FORMAT_VERSION})", "format")
    table = data.get("map")
    if not isinstance(table, dict):
        raise doc.error("expected [map.SOURCE_SHAPE] tables of TARGET_SHAPE = weight", "map")
    s_index = {n: j for j, n in enumerate(source_names)}
    t_index = {n: i for i, n in enumerate(target_names)}
    a = np.zeros((len(target_names), len(source_names)))
    for src, row in table.items():
        if src not in s_index:
            raise doc.error(f"unknown source shape {src!r}; the model has {_listing(source_names)}", "map", src)
        if not isinstance(row, dict):
            raise doc.error(f"[map.{src}] must be a table of TARGET_SHAPE = weight, got {type(row).__name__}",
                            "map", src)
        for tgt, w in row.items():
            if tgt not in t_index:
                raise doc.error(f"unknown target shape {tgt!r} (in [map.{src}]); the target has "
                                f"{_listing(target_names)}", "map", src, tgt)
            if isinstance(w, bool) or not isinstance(w, int | float) or not np.isfinite(w):
                raise doc.error(f"weight of {tgt!r} in [map.{src}] must be a number, got {w!r}", "map", src, tgt)
            if w < 0:
                raise doc.error(f"weight of {tgt!r} in [map.{src}] must be >= 0, got {w}", "map", src, tgt)
            a[t_index[tgt], s_index[src]] = float(w)
    comment = data.get("comment", "")
    return ConversionMap(list(source_names), list(target_names), a, comment=str(comment))


def save_map(path: str | Path, cmap: ConversionMap, min_weight: float = 1e-3) -> Path:
    """Write ``cmap`` as a TOML map; entries under ``min_weight`` are left out (they cannot matter
    once the result is clipped to [0, 1] and shown to a person)."""
    lines = ["# facemorph conversion map: target weight = clip(sum_j weight * source weight j, 0, 1)"]
    if cmap.comment:
        lines += [f"# {c}" for c in cmap.comment.splitlines()]
    lines += [f"format = {MAP_FORMAT_VERSION}", ""]
    for j, src in enumerate(cmap.source_names):
        col = cmap.matrix[:, j]
        order = [i for i in np.argsort(-col) if col[i] >= min_weight]
        note = ""
        if cmap.fit_error is not None and np.isfinite(cmap.fit_error[j]):
            note = f"  # fit error {100 * cmap.fit_error[j]:.1f}% of the shape's displacement"
        lines.append(f"[map.{toml_key(src)}]{note}")
        lines += [f"{toml_key(cmap.target_names[i])} = {col[i]:.4f}" for i in order]
        lines.append("")
    with atomic_write(Path(path), "w") as fh:
        fh.write("\n".join(lines))
    return Path(path)


def _listing(names: list[str], most: int = 8) -> str:
    shown = ", ".join(repr(n) for n in names[:most])
    return f"{len(names)} shapes ({shown}{', ...' if len(names) > most else ''})"
