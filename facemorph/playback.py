"""A session's source video, played in step with the session (the studio's playback).

A session records its input (``provenance["input"]``) and the timestamp of every frame. When that file
is still there (as recorded, or beside the session), :class:`SessionVideo` decodes it forward and
returns, for a session timestamp, the frame shown at that time; a timestamp earlier than the last one
(the player looping) reopens it. The frames are RGB, turned and un-mirrored as the capture saw them
(the session's ``rotate``/``mirror`` settings).

What is drawn over the video: the landmarks when the session kept them (``--keep-landmarks``), else
the model's reconstruction of the frame projected through the capture's camera (its pose and field of
view): the fit itself, at no cost (no network runs during playback).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

#: Seconds within which a decoded frame counts as the one at a session timestamp (half a frame at 30 fps).
SYNC_S = 1.0 / 60.0


def find_source(session, session_path: str | Path | None = None) -> Path | None:
    """The session's input file, if it is there: as recorded, else the same name beside the session;
    None for cameras, samples, image folders that are gone, or a moved file."""
    recorded = str((session.provenance or {}).get("input", ""))
    if not recorded or recorded.startswith(("cam:", "sample:")):
        return None
    candidates = [Path(recorded)]
    if session_path is not None:
        candidates.append(Path(session_path).resolve().parent / Path(recorded).name)
    return next((p for p in candidates if p.exists()), None)


class SessionVideo:
    """The source video of a session, decoded in step (see the module doc).

    Parameters
    ----------
    session : the played :class:`~facemorph.session.Session`.
    path : its source (:func:`find_source`).
    """

    def __init__(self, session, path: Path) -> None:
        self.path = Path(path)
        settings = session.settings or {}
        self._rotate = int(settings.get("rotate", 0) or 0)
        self._mirror = bool(settings.get("mirror", False))
        self._frames = None
        self._current = None  # (t, image) of the last decoded frame
        self._last_t = -np.inf
        self._open()

    def _open(self) -> None:
        from .sources import open_source

        self._frames = iter(open_source(self.path, rotate=self._rotate, mirror=self._mirror))
        self._current = None

    def frame_at(self, t: float) -> NDArray[np.uint8] | None:
        """(h, w, 3) RGB uint8: the frame on screen at time ``t`` (s, the session's clock), or None
        past the end of the file."""
        if t < self._last_t - SYNC_S:  # the player looped (or stepped back): start again
            self._open()
        self._last_t = t
        while self._current is None or self._current[0] < t - SYNC_S:
            item = next(self._frames, None)
            if item is None:
                return None if self._current is None else self._current[1]
            self._current = (float(item.timestamp), item.image)
        return self._current[1]


def projected_reconstruction(session, i: int) -> NDArray[np.float64] | None:
    """(468, 3) image landmarks (px; z as the network's) of frame ``i``'s reconstruction by the session's model,
    through its pose and the capture's pinhole camera; None without a face or an image size."""
    from .geometry import DEFAULT_VERTICAL_FOV_DEG, FaceGeometry

    w, h = (int(x) for x in session.image_size)
    if not session.found[i] or w < 1 or h < 1 or not np.isfinite(session.pose[i]).all():
        return None
    fov = float((session.settings or {}).get("fov_deg", DEFAULT_VERTICAL_FOV_DEG))
    recon = session.model.evaluate(np.nan_to_num(session.weights[i].astype(np.float64)))
    return FaceGeometry(w, h, fov).project(recon, session.pose[i])
