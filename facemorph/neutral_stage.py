"""The capture's neutral calibration: the frames that arrive before the neutral is known, and the
neutral chosen from them.

Takes each frame with a face (its row in the take, its image landmarks, time and mouth texture) while
no model exists. It is ready when the neutral can be chosen: at once for a given neutral (a file, a
resumed take, the studio's "set neutral now"), once the take has passed frame N for ``neutral="N"``,
and by default (``"auto"``) once the buffered frames span ``seconds``. Gives a :class:`NeutralChoice`:
the neutral, the rows it came from and the buffered frames, for the capture to build its model and
then fit them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .canonical import NUM_VERTICES
from .geometry import FaceGeometry

log = logging.getLogger(__name__)


def load_neutral(spec: str) -> NDArray[np.float64]:
    """A neutral (468, 3) cm from a file: an npz with ``neutral``, a model or a session."""
    from .files import load_npz

    data = load_npz(spec)
    for key in ("neutral", "model.neutral"):
        if key in data:
            v = np.asarray(data[key], np.float64)
            if v.shape != (NUM_VERTICES, 3) or not np.isfinite(v).all():
                raise ValueError(f"{spec}: {key}: expected ({NUM_VERTICES}, 3) finite cm, got {v.shape}")
            return v
    raise ValueError(f"{spec}: no 'neutral' array (expected a neutral, model or session npz)")


@dataclass(frozen=True)
class NeutralChoice:
    """What :meth:`NeutralStage.choose` gives.

    Attributes
    ----------
    neutral : (468, 3) float64
        cm, in the canonical face frame of the geometry it was solved with (a given neutral as given).
    used : (q,) int64
        The take rows averaged into it (one for ``neutral="N"``; empty for a given neutral).
    rows : (p,) int64
        The buffered frames' rows, in arrival order.
    landmarks : (p, 478, 3) float64
        Their image landmarks, px.
    times : (p,) float64
        Their times, s.
    textures : (p,) float64
        Their mouth textures (:mod:`facemorph.occlusion`; NaN when unknown).
    """

    neutral: NDArray[np.float64]
    used: NDArray[np.int64]
    rows: NDArray[np.int64]
    landmarks: NDArray[np.float64]
    times: NDArray[np.float64]
    textures: NDArray[np.float64]

    @property
    def of_neutral(self) -> NDArray[np.bool_]:
        """(p,) which buffered frames went into the neutral."""
        return np.isin(self.rows, self.used)

    @property
    def reference(self) -> NDArray[np.bool_]:
        """(p,) the buffered frames that stand for the neutral: those averaged into it, or all of them
        when the neutral was given (its rest readings, eyes and mouth texture are taken from these)."""
        used = self.of_neutral
        return used if used.any() else np.ones(len(self.rows), bool)

    @property
    def texture_ref(self) -> float:
        """The neutral's mouth texture: the median over the :attr:`reference` frames; NaN when none is
        known."""
        tex = self.textures[self.reference]
        return float(np.nanmedian(tex)) if np.isfinite(tex).any() else float("nan")


class NeutralStage:
    """The buffered frames and the rule for the neutral (see the module's docstring).

    Parameters
    ----------
    spec : "auto", a frame index (``"12"``), or a file with a neutral (:func:`load_neutral`, read here).
    seconds : s, how long ``"auto"`` waits before it chooses.
    """

    def __init__(self, spec: str = "auto", seconds: float = 2.0) -> None:
        self.spec = str(spec)
        self.seconds = float(seconds)
        self.index = int(self.spec) if self.spec.lstrip("-").isdigit() else None
        #: (468, 3) cm, a neutral given rather than chosen (a file, a resumed take, "set neutral now")
        self.fixed: NDArray[np.float64] | None = None
        if self.spec != "auto" and self.index is None:
            self.fixed = load_neutral(self.spec)
        self._frames: list[tuple[int, NDArray[np.float32], float, float]] = []

    def __len__(self) -> int:
        """The frames buffered."""
        return len(self._frames)

    def add(self, row: int, landmarks: NDArray[np.floating], t: float, texture: float) -> None:
        """Buffer a frame with a face: its take ``row``, image ``landmarks`` (478, 3) px, time ``t``
        s and mouth ``texture``."""
        self._frames.append((int(row), landmarks, float(t), float(texture)))

    def ready(self, n_rows: int) -> bool:
        """Whether the neutral can be chosen now, the take holding ``n_rows`` rows."""
        if self.fixed is not None:
            return True
        if self.index is not None:
            return n_rows > self.index
        return bool(self._frames) and self._frames[-1][2] - self._frames[0][2] >= self.seconds

    def choose(self, geometry: FaceGeometry) -> NeutralChoice | None:
        """The neutral from the buffered frames, their metric meshes solved by ``geometry``; None when
        nothing is buffered. The buffer is emptied."""
        if not self._frames:
            return None
        rows = np.array([f[0] for f in self._frames], np.int64)
        lm = np.stack([f[1] for f in self._frames]).astype(np.float64)
        times = np.array([f[2] for f in self._frames], np.float64)
        textures = np.array([f[3] for f in self._frames], np.float64)
        self._frames.clear()
        if self.fixed is not None:
            neutral, used = self.fixed, np.zeros(0, np.int64)
        else:
            from .blendshapes.neutral import estimate_neutral

            metric = geometry.solve_sequence(lm).metric
            if self.index is not None:
                j = int(np.argmin(np.abs(rows - self.index)))
                neutral, used = metric[j], rows[j : j + 1]
                if rows[j] != self.index:
                    log.warning("frame %d has no face; using frame %d as the neutral", self.index, rows[j])
            else:
                neutral, local = estimate_neutral(metric)
                used = rows[np.asarray(local, np.int64)]
        return NeutralChoice(np.asarray(neutral, np.float64), used, rows, lm, times, textures)

    def clear(self) -> None:
        """Drop the buffered frames (the neutral was set another way)."""
        self._frames.clear()
