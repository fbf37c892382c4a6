"""The capture's first stage: frames in, landmark packets out, on worker threads.

Takes a :class:`~facemorph.sources.FrameSource`; gives :class:`LandmarkPacket`s (the 478 image
landmarks, the presence and tongue-out scores, MediaPipe's 52 ARKit scores, and the stage's timings)
on a bounded queue, then ``None``; an exception in the stage is put on the queue for the consumer to
re-raise. Decoding runs on its own thread (OpenCV releases the GIL), the networks on the stage's
thread, so the consumer's geometry and fitting have the other core.

With ``live`` the frames arrive at the source's real rate and a frame that arrives while the networks
are busy replaces the waiting one (webcam semantics); the drops are counted.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .sources import Frame, FrameSource, prefetch


@dataclass
class LandmarkPacket:
    """One frame through the landmark stage.

    Attributes
    ----------
    frame : Frame
    landmarks : (478, 3) float32
        Image pixels; NaN rows when there is no face.
    tongue_out : float
        The landmark network's tongue-out score in [0, 1]; NaN when no face.
    arkit : (52,) float32
        MediaPipe's ARKit scores (:data:`~facemorph.landmarks.arkit.ARKIT_NAMES`); NaN when no face.
    decode_s, landmarks_s, arkit_s : float
        Seconds spent waiting for the decoded frame, in the landmark networks, in the ARKit network.
    """

    frame: Frame
    landmarks: NDArray[np.float32]
    tongue_out: float = float("nan")
    arkit: NDArray[np.float32] | None = None
    decode_s: float = 0.0
    landmarks_s: float = 0.0
    arkit_s: float = 0.0


class LandmarkStage:
    """The networks of the landmark stage, made on the stage's own thread (onnxruntime's denormal
    flushing then stays on that thread, never on the caller's).

    Parameters
    ----------
    make_tracker
        Builds the :class:`~facemorph.landmarks.FaceTracker`.
    make_scorer
        Builds the :class:`~facemorph.landmarks.arkit.ArkitScorer`, or None for no ARKit scores.
    """

    def __init__(self, make_tracker: Callable, make_scorer: Callable | None = None) -> None:
        self._make_tracker = make_tracker
        self._make_scorer = make_scorer
        self.tracker = None
        self.scorer = None
        self.dropped = 0

    def _packet(self, fr: Frame, waited: float) -> LandmarkPacket:
        t0 = time.perf_counter()
        result = self.tracker(fr.image, fr.timestamp)
        t1 = time.perf_counter()
        arkit = self.scorer(result.landmarks) if self.scorer is not None else None
        return LandmarkPacket(fr, result.landmarks, result.tongue_out, arkit, waited, t1 - t0,
                              time.perf_counter() - t1)

    def run(self, source: FrameSource, out: queue.Queue, stop: threading.Event, live: bool, skip: int = 0) -> None:
        """The stage's thread body: every frame from ``skip`` on goes out as a packet, then None."""
        try:
            self.tracker = self._make_tracker()
            self.scorer = self._make_scorer() if self._make_scorer is not None else None
            frames = self._live_frames(source, stop) if live else prefetch(source)
            while not stop.is_set():
                t0 = time.perf_counter()
                fr = next(frames, None)
                if fr is None:
                    break
                if fr.index < skip:
                    continue
                out.put(self._packet(fr, time.perf_counter() - t0))
            out.put(None)
        except BaseException as exc:  # handed to the consumer, which re-raises it
            out.put(exc)

    def _live_frames(self, source: FrameSource, stop: threading.Event):
        """Frames at the source's real rate through a one-frame slot: the newest waiting frame wins."""
        pending: list[Frame] = []
        lock = threading.Lock()
        done = threading.Event()

        def reader() -> None:
            t0 = time.monotonic()
            first_ts = None
            try:
                for fr in source:
                    if stop.is_set():
                        break
                    if not source.live:  # a file played as if live: wait for each frame's time
                        first_ts = fr.timestamp if first_ts is None else first_ts
                        delay = (fr.timestamp - first_ts) - (time.monotonic() - t0)
                        if delay > 0:
                            time.sleep(delay)
                    with lock:
                        if pending:
                            self.dropped += 1
                            pending[:] = [fr]
                        else:
                            pending.append(fr)
            finally:
                done.set()

        threading.Thread(target=reader, name="facemorph-source", daemon=True).start()
        while not stop.is_set():
            with lock:
                fr = pending.pop() if pending else None
            if fr is not None:
                yield fr
            elif done.is_set():
                with lock:
                    fr = pending.pop() if pending else None
                if fr is None:
                    return
                yield fr
            else:
                time.sleep(0.001)
