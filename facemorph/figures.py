"""Matplotlib figures for the library's plots, made without pyplot.

A library function that called ``matplotlib.use("Agg")`` would switch the calling program's backend
(a notebook's inline plots, an app's Qt window) for the rest of its life, and pyplot keeps every
figure it makes until it is closed. Here each figure is a plain :class:`matplotlib.figure.Figure`
on its own Agg canvas: nothing global is read or changed, and the PNG is written atomically (as every
file facemorph writes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .files import atomic_write


def figure(figsize: tuple[float, float], dpi: float = 110, nrows: int = 1, ncols: int = 1) -> tuple[Any, Any]:
    """A new figure (inches, dots per inch) and its axes: one ``Axes`` for 1 x 1, else an array of
    them (as ``pyplot.subplots``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols)


def save_png(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path``, atomically; returns the path."""
    path = Path(path)
    with atomic_write(path) as fh:
        fig.savefig(fh, format="png")
    return path
