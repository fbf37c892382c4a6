"""Input validation at the public API boundary.

Every checker raises :class:`ValueError` naming the argument, the expected and the actual value, and
returns the array converted to the library's contract (``float64`` vertices, ``int64`` faces).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


def _describe(a: Any) -> str:
    if isinstance(a, np.ndarray):
        return f"shape {a.shape} dtype {a.dtype}"
    return f"{type(a).__name__}"


def as_array(name: str, value: ArrayLike, dtype: Any = np.float64) -> NDArray[Any]:
    """Convert ``value`` to a numpy array of ``dtype``, raising ``ValueError`` naming ``name``."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array, got {type(value).__name__} ({exc})") from None
    if arr.dtype == object:
        raise ValueError(f"{name}: expected a numeric array, got an object array")
    if np.issubdtype(np.dtype(dtype), np.integer):
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected integers, got {_describe(arr)}")
            if np.any(arr != np.round(arr)):
                raise ValueError(f"{name}: expected integers, got non-integral values")
    elif not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"{name}: expected a numeric array, got {_describe(arr)}")
    return np.ascontiguousarray(arr, dtype=dtype)


def check_shape(name: str, arr: NDArray[Any], shape: tuple[int | None, ...]) -> None:
    """Check ``arr.shape`` against ``shape`` (``None`` matches any size)."""
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape, strict=True))
    if not ok:
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")


def check_vertices(name: str, value: ArrayLike, n: int | None = None, allow_nan: bool = False) -> NDArray[np.float64]:
    """Vertices ``(n, 3) float64``; finite unless ``allow_nan``."""
    v = as_array(name, value, np.float64)
    check_shape(name, v, (n, 3))
    if not allow_nan and not np.all(np.isfinite(v)):
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
        raise ValueError(f"{name}: expected finite coordinates, got {bad} vertices with NaN or inf")
    return v


def check_faces(name: str, value: ArrayLike, n_vertices: int | None = None, at_least: int = 0) -> NDArray[np.int64]:
    """Triangles ``(m, 3) int64`` indexing ``[0, n_vertices)``; ``at_least`` of them (1: a surface, not a
    point cloud)."""
    f = as_array(name, value, np.int64)
    if f.size == 0:
        f = f.reshape(0, 3)
    check_shape(name, f, (None, 3))
    if len(f) < at_least:
        raise ValueError(f"{name}: expected a triangle mesh with >= {at_least} faces, got {len(f)}")
    if f.size and f.min() < 0:
        raise ValueError(f"{name}: expected indices >= 0, got minimum {int(f.min())}")
    if n_vertices is not None and f.size and f.max() >= n_vertices:
        raise ValueError(
            f"{name}: expected indices < {n_vertices} (the vertex count), got maximum {int(f.max())}"
        )
    return f


def check_range(name: str, value: float, lo: float | None = None, hi: float | None = None) -> float:
    """A finite scalar within ``[lo, hi]``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not np.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x}")
    if lo is not None and x < lo:
        raise ValueError(f"{name}: expected >= {lo}, got {x}")
    if hi is not None and x > hi:
        raise ValueError(f"{name}: expected <= {hi}, got {x}")
    return x
