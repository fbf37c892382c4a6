"""The rig's readings of a frame: what the fit of the ARKit rig's named shapes is pulled toward.

A stage of the capture (:mod:`facemorph.capture` wires it). It takes, per frame, the iris points
(10, 3) cm in the face frame and MediaPipe's 52 ARKit scores, and gives:

- the gaze, (2, 2) rad: each eye's yaw and pitch (:func:`facemorph.gaze.gaze_angles`), with a
  closing eye's held at its last open value (under a closing lid the network places the iris by
  guess: it follows the lid down);
- the reading of the named shapes, name -> weight in [0, 1]: MediaPipe's score for each, taken
  relative to what it reads on this person's neutral, and for the eyeLook shapes the gaze relative to
  the neutral's (:func:`facemorph.gaze.eye_look`).

It holds what the neutral calibrates (the eyeball centres, the neutral's gaze and scores), which a
session stores and a resumed take brings back.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .gaze import EyeModel, calibrate_eyes, eye_look, gaze_angles
from .landmarks.arkit import ARKIT_NAMES
from .validation import as_array, check_shape

if TYPE_CHECKING:
    from .blendshapes.generation import AutoGenerator

#: An eye whose eyeBlink score passes this is closing: its gaze is held at its last open value.
BLINK_GATE = 0.4
#: The floor of 1 - s0 in the relative score (s - s0) / (1 - s0): a channel the neutral reads at 1.
SCORE_HEADROOM_MIN = 1e-3


class RigReadings:
    """The readings' calibration (eyeball centres, the neutral's gaze and ARKit scores) and the last
    open gaze of each eye.

    Attributes
    ----------
    eyes : the eyeball centres (:class:`facemorph.gaze.EyeModel`), or None before calibration.
    gaze_rest : (2, 2) rad, the neutral's gaze (eyeLook's zero), or None.
    arkit_rest : (52,) MediaPipe's scores on the neutral (their zero), or None.
    """

    def __init__(self, eyes: EyeModel | None = None, gaze_rest: NDArray[np.floating] | None = None,
                 arkit_rest: NDArray[np.floating] | None = None) -> None:
        self.eyes = eyes
        self.gaze_rest = None if gaze_rest is None else np.asarray(gaze_rest, np.float64)
        self.arkit_rest = None if arkit_rest is None else np.asarray(arkit_rest, np.float64)
        self._open_gaze: NDArray[np.float64] | None = None  # each eye's gaze when it was last open
        self._scored: tuple | None = None  # (generator key, scored names, their ARKit indices)

    def calibrate_eyes(self, iris: NDArray[np.float64], pose: NDArray[np.float64]) -> None:
        """Eyeball centres from (F, 10, 3) cm iris points and (F, 4, 4) poses of frames where the
        subject looks at the camera (:func:`facemorph.gaze.calibrate_eyes`), and the rest gaze there.
        Frames with a NaN iris are left out; with none left nothing changes."""
        ok = np.isfinite(iris).all(axis=(1, 2))
        if ok.any():
            self.eyes = calibrate_eyes(iris[ok], pose[ok])
            self.gaze_rest = np.median(gaze_angles(iris[ok], self.eyes), axis=0)

    def calibrate_scores(self, scores: NDArray[np.floating]) -> None:
        """The neutral's ARKit scores: the median of (F, 52) ``scores`` over the frames without NaN
        (none: nothing changes)."""
        ok = np.isfinite(scores).all(axis=1)
        if ok.any():
            self.arkit_rest = np.median(scores[ok], axis=0).astype(np.float64)

    def gaze(self, iris: NDArray[np.float64], arkit: NDArray[np.floating] | None) -> NDArray[np.float64] | None:
        """(2, 2) rad the gaze of one frame's (10, 3) cm iris points, each closing eye's (its eyeBlink
        score over :data:`BLINK_GATE`) held at its last open value; None before the eyes are
        calibrated."""
        arkit = _scores(arkit)
        if self.eyes is None:
            return None
        out = np.array(gaze_angles(iris, self.eyes), np.float64)
        if arkit is None or not np.isfinite(arkit).all():
            return out
        if self._open_gaze is None:
            self._open_gaze = out.copy()
        for e, side in enumerate(("Left", "Right")):
            if arkit[ARKIT_NAMES.index(f"eyeBlink{side}")] > BLINK_GATE:
                out[e] = self._open_gaze[e]
            else:
                self._open_gaze[e] = out[e]
        return out

    def named_target(self, gen: AutoGenerator | None, arkit: NDArray[np.floating] | None,
                     gaze: NDArray[np.floating] | None) -> dict[str, float] | None:
        """A frame's reading of ``gen``'s named shapes (name -> weight): MediaPipe's score for each,
        relative to the neutral's, (s - s0) / (1 - s0), clipped to [0, 1] (it reads a face against a
        generic neutral, the rig against this person's); for the eyeLook shapes the gaze. None
        without a rig."""
        arkit = _scores(arkit)
        if gaze is not None:
            gaze = as_array("gaze", gaze, np.float64)
            check_shape("gaze", gaze, (2, 2))
        if gen is None or not gen.prior:
            return None
        key = (id(gen.prior), gen.driven)
        if self._scored is None or self._scored[0] != key:  # the scored names (not the gaze-driven ones)
            names = [n for n in gen.prior if n in ARKIT_NAMES and n not in gen.driven]
            self._scored = (key, names, np.array([ARKIT_NAMES.index(n) for n in names], np.int64))
        _, names, index = self._scored
        out: dict[str, float] = {}
        if arkit is not None and np.isfinite(arkit).all():
            rest = self.arkit_rest[index] if self.arkit_rest is not None else np.zeros(len(index))
            rel = np.clip((arkit[index] - rest) / np.maximum(1.0 - rest, SCORE_HEADROOM_MIN),
                          0.0, 1.0)
            out = dict(zip(names, rel.tolist(), strict=True))
        if gaze is not None and self.gaze_rest is not None:
            out.update(eye_look(gaze, self.gaze_rest))
        return out


def _scores(arkit: NDArray[np.floating] | None) -> NDArray[np.float64] | None:
    """One frame's ARKit scores as (52,) float64, or None."""
    if arkit is None:
        return None
    a = as_array("arkit", arkit, np.float64)
    check_shape("arkit", a, (len(ARKIT_NAMES),))
    return a
