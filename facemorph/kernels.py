"""The project's compiled (numba) kernels, in one list: compiling them once at set-up fills numba's
disk cache, so no capture pays the first compile (~2 s)."""

from __future__ import annotations

import numpy as np


def parallel_numba():
    """numba, with its threading layer chosen quietly (the TBB some wheels bring is too old for numba)."""
    import numba

    if numba.config.THREADING_LAYER == "default":
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
    return numba


def warm_up() -> None:
    """Compile, or load from the disk cache, every numba kernel of the library."""
    from .blendshapes.bpp import warm_up as bpp_warm_up
    from .procrustes import robust_similarity_one

    bpp_warm_up()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    robust_similarity_one(pts, pts * 2.0 + 1.0, np.ones(8), 0.5, 2, 1e-3)
    from .retarget.scan import gather

    gather(np.arange(1), np.zeros((1, 3), np.int64), np.full((1, 3), 1 / 3), np.zeros((1, 2, 3)), 1)
    from .render import VertexNormals, _compiled_fill

    VertexNormals(np.array([[0, 1, 2]]), 3)(np.eye(3))

    img, zbuf = np.zeros((4, 4, 3)), np.full((4, 4), np.inf)
    _compiled_fill()(np.array([[0.0, 0.0], [0.0, 3.0], [3.0, 0.0]]), np.ones(3), np.array([[0, 1, 2]], np.int64),
                     np.ones((3, 3)), img, zbuf)
