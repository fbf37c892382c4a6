"""Live streaming of the performance over VMC (the Virtual Motion Capture OSC protocol).

Every frame is one OSC bundle: ``/VMC/Ext/Blend/Val (name, value)`` for each shape, then
``/VMC/Ext/Blend/Apply``, then ``/VMC/Ext/Bone/Pos ("Head", px, py, pz, qx, qy, qz, qw)`` (metres,
face frame -> camera frame) and, with gaze, ``/VMC/Ext/Bone/Pos ("LeftEye" | "RightEye", ...)``: each
eye bone at its eyeball centre relative to the head (metres), rotated by its gaze (facemorph.gaze:
the subject's sides, identity looking along +z). Sending runs on its own thread behind a small
queue: a slow network or receiver never blocks the capture; when the queue is full the oldest frame is
dropped and counted.

The names are the model's: with the ARKit rig (the default) ARKit's own (``eyeBlinkLeft``), which
VSeeFace's and VTube Studio's perfect-sync avatars look up (UniVRM matches clip names without
case), plus ``tongueOut`` from the landmark network's score (:func:`blend_channels`); the rig's
correctives follow under their ``corrective_NNN`` names, which an avatar without them ignores.
"""

from __future__ import annotations

import logging
import queue
import threading
from urllib.parse import urlparse

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 39539
QUEUE_FRAMES = 8


def parse_vmc_url(url: str) -> tuple[str, int]:
    """``vmc://HOST:PORT`` (defaults 127.0.0.1:39539) -> (host, port)."""
    p = urlparse(url if "://" in url else f"vmc://{url}")
    if p.scheme != "vmc":
        raise ValueError(f"--stream: expected vmc://HOST:PORT, got {url!r}")
    try:
        port = p.port or DEFAULT_PORT
    except ValueError:
        raise ValueError(f"--stream: bad port in {url!r}") from None
    return p.hostname or DEFAULT_HOST, port


#: ARKit's tongue shape: no rig shape carries it, the landmark network scores it.
TONGUE = "tongueOut"


def blend_channels(names: list[str], weights: NDArray[np.floating],
                   tongue_out: float | None = None) -> tuple[list[str], NDArray[np.float64]]:
    """The (name, value) channels of one frame: the model's shapes, and for an ARKit-named model
    without a tongue shape, ``tongueOut`` from the network's score (``tongue_out`` in [0, 1])."""
    from .livelink import MIN_MATCHES, arkit_columns

    names, values = list(names), np.asarray(weights, np.float64)
    if (tongue_out is not None and np.isfinite(tongue_out) and TONGUE.lower() not in {n.lower() for n in names}
            and len(arkit_columns(names)) >= MIN_MATCHES):
        names.append(TONGUE)
        values = np.append(values, float(tongue_out))
    return names, values


#: VMC / VRM humanoid bone names of the eyes, in facemorph.gaze's eye order.
EYE_BONES = ("LeftEye", "RightEye")


def _bone(name: str, position: NDArray[np.floating], quat: NDArray[np.floating]):
    from pythonosc.osc_message_builder import OscMessageBuilder

    msg = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    msg.add_arg(name)
    for x in (*position, *quat):
        msg.add_arg(float(x))
    return msg.build()


def frame_bundle(names: list[str], weights: NDArray[np.floating], pose: NDArray[np.floating] | None,
                 gaze: NDArray[np.floating] | None = None, eye_centres: NDArray[np.floating] | None = None):
    """The OSC bundle of one frame (python-osc objects); ``gaze`` (2, 2) rad and ``eye_centres``
    (2, 3) cm add the eye bones."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    bundle = OscBundleBuilder(IMMEDIATELY)
    for name, value in zip(names, np.clip(np.nan_to_num(weights), 0.0, 1.0), strict=True):
        msg = OscMessageBuilder("/VMC/Ext/Blend/Val")
        msg.add_arg(str(name))
        msg.add_arg(float(value))
        bundle.add_content(msg.build())
    bundle.add_content(OscMessageBuilder("/VMC/Ext/Blend/Apply").build())
    if pose is not None and np.isfinite(pose).all():
        bundle.add_content(_bone("Head", pose[:3, 3] * 0.01, Rotation.from_matrix(pose[:3, :3]).as_quat()))
    if gaze is not None and eye_centres is not None and np.isfinite(gaze).all():
        from ..gaze import gaze_rotation

        rot = gaze_rotation(np.asarray(gaze)[:, 0], np.asarray(gaze)[:, 1])
        for e, name in enumerate(EYE_BONES):
            bundle.add_content(_bone(name, np.asarray(eye_centres)[e] * 0.01, Rotation.from_matrix(rot[e]).as_quat()))
    return bundle.build()


class VmcStreamer:
    """Sends frames to a VMC receiver from a background thread."""

    def __init__(self, url: str) -> None:
        from pythonosc.udp_client import SimpleUDPClient

        self.host, self.port = parse_vmc_url(url)
        self._client = SimpleUDPClient(self.host, self.port)
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self.sent = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="facemorph-vmc", daemon=True)
        self._thread.start()

    def send(self, names: list[str], weights: NDArray[np.floating], pose: NDArray[np.floating] | None,
             gaze: NDArray[np.floating] | None = None, eye_centres: NDArray[np.floating] | None = None) -> None:
        item = (list(names), np.array(weights, np.float64), None if pose is None else np.array(pose),
                None if gaze is None else np.array(gaze), None if eye_centres is None else np.array(eye_centres))
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            try:
                self._queue.get_nowait()
                self.dropped += 1
            except queue.Empty:
                pass
            self._queue.put_nowait(item)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._client.send(frame_bundle(*item))
                self.sent += 1
            except OSError as exc:  # an unreachable receiver must not stop the capture
                log.debug("VMC send failed: %s", exc)

    def close(self, timeout: float = 2.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout)
