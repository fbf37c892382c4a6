"""The factorised solve with fixed values (facemorph.retarget.quadratic): analytic, oracle, validators."""

from __future__ import annotations

import ctypes
import logging

import igl
import numpy as np
import pytest
import scipy.sparse as sp

from facemorph.retarget.quadratic import FixedQuadratic, c_stdout_to_log, minimise_with_fixed

#: A direct solve of a well-conditioned system agrees with another to round-off (relative).
SOLVE_REL = 1e-9


def path_laplacian(n: int) -> sp.csc_matrix:
    """(n, n) the graph Laplacian of a path of n nodes (positive semi-definite)."""
    main = np.full(n, 2.0)
    main[[0, -1]] = 1.0
    return sp.diags([main, -np.ones(n - 1), -np.ones(n - 1)], [0, 1, -1]).tocsc()


def random_system(seed: int, n: int = 60) -> sp.csc_matrix:
    """(n, n) sparse, symmetric, positive definite: a random graph's Laplacian plus a small diagonal."""
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, n, (2, 4 * n))
    keep = i != j
    w = sp.coo_matrix((rng.uniform(0.5, 2.0, keep.sum()), (i[keep], j[keep])), shape=(n, n)).tocsr()
    w = w + w.T
    lap = sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w
    return (lap + 0.1 * sp.eye(n)).tocsc()


def test_path_with_fixed_ends_is_linear():
    """The harmonic field on a path with its ends fixed at 0 and 1 is the straight line."""
    n = 11
    z = minimise_with_fixed(path_laplacian(n), [0, n - 1], None, np.array([[0.0], [1.0]]))
    np.testing.assert_allclose(z[:, 0], np.linspace(0.0, 1.0, n), atol=SOLVE_REL)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_dense_oracle_and_libigl(seed):
    """Against the free rows' dense solve, and libigl's min_quad_with_fixed, for several columns."""
    q = random_system(seed)
    n = q.shape[0]
    rng = np.random.default_rng(10 + seed)
    known = rng.choice(n, 7, replace=False)
    b = rng.normal(size=(n, 5))
    y = rng.normal(size=(7, 5))
    z = FixedQuadratic(q, known).solve(b, y)
    free = np.setdiff1d(np.arange(n), known)
    qd = q.toarray()
    want = np.empty_like(z)
    want[known] = y
    want[free] = np.linalg.solve(qd[np.ix_(free, free)], -(b[free] + qd[np.ix_(free, known)] @ y))
    scale = np.abs(want).max()
    np.testing.assert_allclose(z, want, atol=SOLVE_REL * scale)
    data = igl.min_quad_with_fixed_data()
    igl.min_quad_with_fixed_precompute(q, known.astype(np.int64), sp.csc_matrix((0, n)), True, data)
    ref = np.asarray(igl.min_quad_with_fixed_solve(data, b, y, np.zeros((0, 5))))
    np.testing.assert_allclose(z, ref, atol=SOLVE_REL * scale)


def test_invariants():
    """Fixed rows come back as given; nothing fixed is a plain solve; everything fixed is y; one
    factorisation serves any number of columns, and a column alone gives the same as in a block."""
    q = random_system(3)
    n = q.shape[0]
    rng = np.random.default_rng(4)
    known = np.array([3, 17, 40])
    y = rng.normal(size=(3, 4))
    solver = FixedQuadratic(q, known)
    z = solver.solve(None, y)
    assert np.array_equal(z[known], y)
    np.testing.assert_allclose(solver.solve(None, y[:, 1])[:, 0], z[:, 1], atol=SOLVE_REL)
    b = rng.normal(size=(n, 2))
    np.testing.assert_allclose(FixedQuadratic(q, []).solve(b, np.zeros((0, 2))), np.linalg.solve(q.toarray(), -b),
                               atol=SOLVE_REL * np.abs(b).max() * 10)
    all_known = rng.normal(size=(n, 2))
    assert np.array_equal(FixedQuadratic(q, np.arange(n)).solve(None, all_known), all_known)


def test_validators():
    q = random_system(5, n=10)
    with pytest.raises(ValueError, match="q: expected a square sparse matrix"):
        FixedQuadratic(q.toarray(), [0])
    with pytest.raises(ValueError, match="q: expected a square sparse matrix"):
        FixedQuadratic(sp.csc_matrix(np.ones((3, 4))), [0])
    with pytest.raises(ValueError, match=r"known: expected row indices in \[0, 10\)"):
        FixedQuadratic(q, [0, 10])
    with pytest.raises(ValueError, match="known: expected distinct indices"):
        FixedQuadratic(q, [2, 2])
    with pytest.raises(ValueError, match="q: expected positive definite on the 9 free rows"):
        FixedQuadratic(path_laplacian(10) - 0.5 * sp.eye(10), [0])  # indefinite
    solver = FixedQuadratic(q, [0, 1])
    with pytest.raises(ValueError, match=r"y: expected \(2, r\) fixed values"):
        solver.solve(None, np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"b: expected shape \(10, 1\)"):
        solver.solve(np.zeros((9, 1)), np.zeros((2, 1)))


def test_a_failed_factorisation_prints_nothing(capfd):
    """CHOLMOD's own warning (C's printf on standard output) does not stand beside the error."""
    with pytest.raises(ValueError, match="q: expected positive definite"):
        FixedQuadratic(path_laplacian(10) - 0.5 * sp.eye(10), [0])
    out, err = capfd.readouterr()
    assert out == ""
    assert err == ""


def test_c_output_routed_by_prefix(capfd, caplog):
    """Lines with the prefix go to the log, any other C output through to standard output, in order."""
    libc = ctypes.CDLL(None)
    print("before", flush=True)
    with caplog.at_level(logging.DEBUG, logger="facemorph.retarget.quadratic"):
        with c_stdout_to_log("CHOLMOD"):
            libc.printf(b"kept\n")
            libc.printf(b"CHOLMOD warning: routed\n")
    print("after", flush=True)
    assert capfd.readouterr().out == "before\nkept\nafter\n"
    assert [r.getMessage() for r in caplog.records] == ["CHOLMOD warning: routed"]
