"""Block principal pivoting for box-constrained QPs, compiled with numba.

Solves ``min 1/2 x^T H x - c^T x`` subject to ``lo <= x <= hi`` exactly (both per variable), for H
symmetric positive definite (Judice and Pires 1994; the algorithm of :func:`facemorph.blendshapes.solver.solve_box_qp`):
each variable is free, at ``lo`` or at ``hi``; the free system is solved by Cholesky, then every
infeasible variable (a free one out of the box, a bound one whose multiplier has the wrong sign) moves
to the other side; when that stops reducing the number of infeasibilities, Murty's single-pivot rule
takes over, which guarantees termination.

The kernels allocate nothing (the caller passes the work arrays) and release the GIL. A frame
warm-starts from the previous frame's bound pattern, and the Cholesky factor of the last free set is
reused when the free set repeats (the common case along a coherent sequence), so a frame costs one
product with the (k, 3n) shape matrix, done outside in BLAS, and O(k^2) here.

Compiled code is cached on disk (``cache=True``): the first run on a machine compiles (~2 s),
later runs load it. ``facemorph models`` compiles it at set-up.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

#: Upper bound on pivoting rounds per variable (each round fixes or frees at least one), as in
#: :mod:`facemorph.blendshapes.solver`.
MAX_ITER_PER_SHAPE = 3
#: Block rounds allowed without fewer infeasibilities before the single-pivot rule (Judice-Pires: 3).
BPP_TRIES = 3


@numba.njit(cache=True, nogil=True)
def _cholesky_solve(h, idx, nf, rhs, chol, out, reuse):  # pragma: no cover - compiled
    """Solve H[idx, idx] out = rhs for the first ``nf`` entries of ``idx`` (Cholesky into ``chol``,
    unless ``reuse``: ``chol`` already holds this free set's factor). False if not positive definite."""
    if not reuse:
        for a in range(nf):
            ia = idx[a]
            for b in range(a + 1):
                s = h[ia, idx[b]]
                for m in range(b):
                    s -= chol[a, m] * chol[b, m]
                if a == b:
                    if s <= 0.0:
                        return False
                    chol[a, a] = np.sqrt(s)
                else:
                    chol[a, b] = s / chol[b, b]
    for a in range(nf):
        s = rhs[a]
        for m in range(a):
            s -= chol[a, m] * out[m]
        out[a] = s / chol[a, a]
    for a in range(nf - 1, -1, -1):
        s = out[a]
        for m in range(a + 1, nf):
            s -= chol[m, a] * out[m]
        out[a] = s / chol[a, a]
    return True


@numba.njit(cache=True, nogil=True)
def bpp_solve(h, c, lo, hi, state, x, work, iwork, chol, last_free):  # pragma: no cover - compiled
    """One box QP, ``lo`` and ``hi`` (k,) per variable. ``state`` (k,) int8 in/out: the warm
    start and the final pattern (0 free, -1 at lo, +1 at hi). ``x`` (k,) out. ``work`` (4, k)
    float64, ``iwork`` (k,) int64 and ``chol`` (k, k) float64 scratch;
    ``last_free`` (k + 1,) int64 in/out: the free set whose factor ``chol`` holds ([0] = its size,
    -1 when none). Returns the rounds taken, or -1 when a free system was not positive definite."""
    k = c.shape[0]
    if k == 0:
        return 0
    cmax = 0.0
    for i in range(k):
        if abs(c[i]) > cmax:
            cmax = abs(c[i])
    tol = 1e-10 * cmax
    rhs = work[0]
    sol = work[1]
    g = work[2]
    bad = work[3]  # 1.0 where infeasible
    idx = iwork
    best = k + 1
    tries = BPP_TRIES
    rounds = 0
    for _ in range(MAX_ITER_PER_SHAPE * k + 10):
        rounds += 1
        nf = 0
        for i in range(k):
            if state[i] == 0:
                idx[nf] = i
                nf += 1
                x[i] = 0.0
            elif state[i] < 0:
                x[i] = lo[i]
            else:
                x[i] = hi[i]
        if nf:
            for a in range(nf):
                i = idx[a]
                s = c[i]
                for j in range(k):
                    if state[j] != 0:
                        s -= h[i, j] * x[j]
                rhs[a] = s
            reuse = last_free[0] == nf
            if reuse:
                for a in range(nf):
                    if last_free[1 + a] != idx[a]:
                        reuse = False
                        break
            if not _cholesky_solve(h, idx, nf, rhs, chol, sol, reuse):
                last_free[0] = -1
                return -1
            last_free[0] = nf
            for a in range(nf):
                last_free[1 + a] = idx[a]
                x[idx[a]] = sol[a]
        n_bad = 0
        last_bad = -1
        for i in range(k):
            s = -c[i]
            for j in range(k):
                s += h[i, j] * x[j]
            g[i] = s
            if state[i] == 0:
                b = x[i] < lo[i] - tol or x[i] > hi[i] + tol
            elif state[i] < 0:
                b = s < -tol
            else:
                b = s > tol
            bad[i] = 1.0 if b else 0.0
            if b:
                n_bad += 1
                last_bad = i
        if n_bad == 0:
            break
        if n_bad < best:
            best = n_bad
            tries = BPP_TRIES
        else:
            tries -= 1
        for i in range(k):
            if bad[i] == 0.0 or (tries <= 0 and i != last_bad):  # Murty's rule: only the last one moves
                continue
            if state[i] == 0:
                state[i] = -1 if x[i] < lo[i] else 1
            else:
                state[i] = 0
    for i in range(k):
        x[i] = min(max(x[i], lo[i]), hi[i])
    return rounds


@numba.njit(cache=True, nogil=True)
def bpp_solve_many(h, cs, lo, hi, states, xs, work, iwork, chol, last_free):  # pragma: no cover - compiled
    """:func:`bpp_solve` for every row of ``cs`` (T, k), each warm-started from ``states[t]``
    ((T, k) int8 in/out; fill a row with the previous row's result to chain frames). Returns the
    largest round count, or -1 if a system was not positive definite."""
    most = 0
    for t in range(cs.shape[0]):
        r = bpp_solve(h, cs[t], lo, hi, states[t], xs[t], work, iwork, chol, last_free)
        if r < 0:
            return -1
        most = max(most, r)
    return most


class BoxQP:
    """A box QP with a fixed H (k, k) and the kernels' scratch, for frame after frame.

    ``solve(c, x0)`` gives the exact minimiser for one right-hand side, warm-started from the bound
    pattern of ``x0`` (default: the previous call's); ``solve_many(cs)`` solves (T, k) right-hand sides,
    each warm-started from the one before. ``lo`` and ``hi`` are scalars or (k,) per variable.
    """

    def __init__(self, h: NDArray[np.float64], lo: float | NDArray[np.floating] = 0.0,
                 hi: float | NDArray[np.floating] = 1.0) -> None:
        self.h = np.ascontiguousarray(h, np.float64)
        k = len(self.h)
        self.lo = np.ascontiguousarray(np.broadcast_to(np.asarray(lo, np.float64), (k,)))  # (k,) per variable
        self.hi = np.ascontiguousarray(np.broadcast_to(np.asarray(hi, np.float64), (k,)))  # (k,) per variable
        self.state = np.zeros(k, np.int8)
        self._work = np.zeros((4, k))
        self._iwork = np.zeros(k, np.int64)
        self._chol = np.zeros((k, k))
        self._last_free = np.full(k + 1, -1, np.int64)

    def pattern(self, x0: NDArray[np.floating]) -> NDArray[np.int8]:
        """The bound pattern of ``x0`` (k,): -1 at or under lo, +1 at or over hi, 0 free."""
        x0 = np.asarray(x0, np.float64)
        return np.where(x0 <= self.lo, -1, np.where(x0 >= self.hi, 1, 0)).astype(np.int8)

    def solve(self, c: NDArray[np.floating], x0: NDArray[np.floating] | None = None) -> NDArray[np.float64]:
        """(k,) minimiser for ``c`` (k,)."""
        if x0 is not None:
            self.state[:] = self.pattern(x0)
        x = np.empty(len(self.h))
        if bpp_solve(self.h, np.ascontiguousarray(c, np.float64), self.lo, self.hi, self.state, x, self._work,
                     self._iwork, self._chol, self._last_free) < 0:
            raise np.linalg.LinAlgError("normal matrix not positive definite")
        return x

    def solve_many(self, cs: NDArray[np.floating], x0: NDArray[np.floating] | None = None,
                   chain: bool = True) -> NDArray[np.float64]:
        """(T, k) minimisers for (T, k) right-hand sides. ``chain``: each frame starts from the previous
        frame's pattern (a coherent sequence); else every frame starts from ``x0``'s (default x = 0's: at
        lo where lo is 0, free where it is below), or, for a (T, k) ``x0``, each from its own row's (an
        earlier answer to nearly the same problem: the same minimisers, in fewer rounds)."""
        cs = np.ascontiguousarray(cs, np.float64)
        t, k = cs.shape
        xs = np.empty((t, k))
        if x0 is not None and np.ndim(x0) == 2:
            if chain or np.shape(x0) != (t, k):
                raise ValueError(f"x0: expected (k,) = ({k},), or ({t}, {k}) with chain=False, got {np.shape(x0)}")
            return self._solve_apart(cs, self.pattern(x0), xs)
        start = self.pattern(x0) if x0 is not None else (self.state if chain else self.pattern(np.zeros(k)))
        if chain:
            # one frame at a time so each takes the pattern the previous one ended with
            self.state[:] = start
            for i in range(t):
                if bpp_solve(self.h, cs[i], self.lo, self.hi, self.state, xs[i], self._work, self._iwork,
                             self._chol, self._last_free) < 0:
                    raise np.linalg.LinAlgError("normal matrix not positive definite")
            return xs
        return self._solve_apart(cs, np.tile(start, (t, 1)), xs)

    def _solve_apart(self, cs: NDArray[np.float64], states: NDArray[np.int8], xs: NDArray[np.float64]
                     ) -> NDArray[np.float64]:
        """Unrelated frames, each from its row of ``states`` ((T, k) int8, in/out)."""
        status = bpp_solve_many(self.h, cs, self.lo, self.hi, states, xs, self._work, self._iwork, self._chol,
                                self._last_free)
        if status < 0:
            raise np.linalg.LinAlgError("normal matrix not positive definite")
        if len(states):
            self.state[:] = states[-1]
        return xs


def warm_up() -> None:
    """Compile (or load from the disk cache) the kernels now rather than on the first frame."""
    h = np.array([[2.0, 0.5], [0.5, 1.0]])
    BoxQP(h).solve(np.array([1.0, -1.0]))
    BoxQP(h).solve_many(np.array([[1.0, 3.0], [0.2, 0.1]]), chain=False)
