"""Memory pages for the large arrays of scan-size work.

NumPy advises the kernel to back every allocation of 4 MiB or more with transparent huge pages. On a
kernel whose huge-page defragmentation is "madvise" (the default of Debian and Ubuntu), the first touch
of such memory makes the kernel compact physical memory to find 2 MiB pages: filling a fresh 2 GiB array
took 4.3 s against 0.85 s with ordinary pages on the development machine, and the 1.7 M-vertex transfer
of ``benchmarks/scan_transfer.py`` 43 s against 34 s. The arrays here are written once and read in
streams, where huge pages buy nothing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np


def _setter():
    core = getattr(np, "_core", None) or getattr(np, "core", None)  # NumPy 2 / NumPy 1
    return getattr(getattr(core, "multiarray", None), "_set_madvise_hugepage", None)


@contextlib.contextmanager
def ordinary_pages() -> Iterator[None]:
    """NumPy's huge-page advice off inside the block (the whole process: NumPy's setting is global),
    restored after it. A no-op where NumPy has no such setting."""
    setter = _setter()
    if setter is None:
        yield
        return
    before = setter(False)
    try:
        yield
    finally:
        setter(before)
