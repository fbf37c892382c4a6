"""A quadratic energy minimised with some values fixed: the factorised solve the transfers share.

Minimise ``1/2 z^T Q z + z^T b`` over ``z`` (n, r) with ``z[known] = y``. On the free rows ``u`` that
is ``Q_uu z_u = -(b_u + Q_uk y)``: ``Q_uu`` is factorised once, by CHOLMOD's supernodal Cholesky (the
``cholespy`` package), and each solve is one blocked back-substitution for all r columns. The
biharmonic transfer's 159 columns (53 shapes x 3 coordinates) on a 52,000-vertex proxy: 1.0 s against
libigl's simplicial ``min_quad_with_fixed_solve``'s 3.1 s, the factorisation 1.1 against 0.9 s
(2026-12-20, ``benchmarks/scan_transfer.py``'s proxy). Same problem as ``igl.min_quad_with_fixed``
without equality constraints, for a ``Q`` positive definite on the free rows.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..validation import as_array

log = logging.getLogger(__name__)

#: One redirection of the process's standard output at a time (two would restore each other's).
_STDOUT_LOCK = threading.Lock()


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers (a ``printf`` to a pipe or file waits in them)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to reach (CDLL(None) is POSIX's)
        pass


@contextmanager
def c_stdout_to_log(prefix: str) -> Iterator[None]:
    """Route what C code prints on the process's standard output (file descriptor 1) meanwhile:
    lines starting with ``prefix`` to this module's log (debug), any other line back to standard output.

    CHOLMOD prints its warnings with ``printf`` ("CHOLMOD warning: not positive definite. file: ...")
    beside the ``ValueError`` the factorisation raises: a stray line on a command's standard output,
    where the batch and capture commands print JSON.
    """
    with _STDOUT_LOCK:
        try:
            sys.stdout.flush()
        except (AttributeError, OSError, ValueError):  # no Python stdout, or a closed one
            pass
        _flush_c_stdio()
        saved = os.dup(1)
        with tempfile.TemporaryFile() as caught:
            os.dup2(caught.fileno(), 1)
            try:
                yield
            finally:
                _flush_c_stdio()
                os.dup2(saved, 1)
                os.close(saved)
                caught.seek(0)
                for line in caught.read().splitlines(keepends=True):  # bytes: passed on as they came
                    if line.startswith(prefix.encode()):
                        log.debug("%s", line.decode(errors="replace").rstrip())
                    else:
                        os.write(1, line)


class FixedQuadratic:
    """``Q`` factorised on its free rows once; :meth:`solve` for any ``b`` and fixed values ``y``.

    Parameters
    ----------
    q : (n, n) sparse, symmetric, positive definite on the rows not in ``known`` (only its lower
        triangle is read by the factorisation; the product with the fixed values uses all of it).
    known : (c,) int64, distinct row indices whose values are fixed.

    Raises
    ------
    ValueError
        If ``q`` is not square, ``known`` is out of range or repeated, or ``Q_uu`` is not positive
        definite (a degenerate mesh, or a free piece with nothing fixed).
    """

    def __init__(self, q: sp.spmatrix, known: ArrayLike) -> None:
        from cholespy import CholeskySolverD, MatrixType

        if not sp.issparse(q) or q.ndim != 2 or q.shape[0] != q.shape[1]:
            raise ValueError(f"q: expected a square sparse matrix, got {type(q).__name__} of shape {np.shape(q)}")
        n = q.shape[0]
        k = as_array("known", known, np.int64).reshape(-1)
        if len(k) and (k.min() < 0 or k.max() >= n):
            raise ValueError(f"known: expected row indices in [0, {n}), got {k.min()}..{k.max()}")
        if len(np.unique(k)) != len(k):
            raise ValueError(f"known: expected distinct indices, got {len(k) - len(np.unique(k))} repeated")
        free = np.ones(n, bool)
        free[k] = False
        self.n, self.known, self.free = n, k, np.flatnonzero(free)
        rows = sp.csr_matrix(q)[self.free]
        self._q_uk = rows[:, k].tocsr()
        self._solver = None
        if len(self.free):
            q_uu = sp.tril(rows[:, self.free]).tocsc()  # CHOLMOD reads the lower triangle: half the copy
            q_uu.sort_indices()
            try:
                with c_stdout_to_log("CHOLMOD"):  # its warning beside the error below
                    self._solver = CholeskySolverD(len(self.free), q_uu.indptr.astype(np.int32),
                                                   q_uu.indices.astype(np.int32), q_uu.data, MatrixType.CSC)
            except ValueError as err:  # cholespy's "Matrix is not positive definite!"
                raise ValueError(f"q: expected positive definite on the {len(self.free)} free rows, "
                                 f"the Cholesky factorisation failed ({err})") from None

    def solve(self, b: ArrayLike | None, y: ArrayLike) -> NDArray[np.float64]:
        """(n, r) the minimiser: ``b`` (n, r) the linear term (None: zero), ``y`` (c, r) the fixed values."""
        yk = as_array("y", y, np.float64)
        yk = yk[:, None] if yk.ndim == 1 else yk
        if yk.ndim != 2 or len(yk) != len(self.known):
            raise ValueError(f"y: expected ({len(self.known)}, r) fixed values, got shape {yk.shape}")
        r = yk.shape[1]
        rhs = -(self._q_uk @ yk) if len(self.known) else np.zeros((len(self.free), r))
        if b is not None:
            bb = as_array("b", b, np.float64)
            bb = bb[:, None] if bb.ndim == 1 else bb
            if bb.shape != (self.n, r):
                raise ValueError(f"b: expected shape ({self.n}, {r}), got {bb.shape}")
            rhs -= bb[self.free]
        z = np.empty((self.n, r))
        z[self.known] = yk
        if self._solver is not None:
            out = np.empty((len(self.free), r))
            self._solver.solve(np.ascontiguousarray(rhs), out)
            z[self.free] = out
        return z


def minimise_with_fixed(q: sp.spmatrix, known: ArrayLike, b: ArrayLike | None, y: ArrayLike) -> NDArray[np.float64]:
    """One call: :class:`FixedQuadratic` (``q``, ``known``) then :meth:`~FixedQuadratic.solve` (``b``, ``y``)."""
    return FixedQuadratic(q, known).solve(b, y)
