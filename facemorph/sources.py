"""Frame sources: webcam, video file, image folder, single image, or a photo shipped in a dependency.

Every source yields :class:`Frame` objects holding an RGB ``uint8`` image (OpenCV's BGR is converted
here, once), its timestamp in seconds and its index. Timestamps come from the container for files,
from the monotonic clock for webcams, and from a nominal rate for images.

Orientation: ``rotate`` (degrees clockwise, a multiple of 90) turns the image upright; ``mirror``
flips it left-right, for cameras that deliver a mirrored (selfie) image, so that Left/Right stay the
subject's. Video rotation metadata is applied by OpenCV on read.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"})
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
#: Nominal frame rate of image folders and single images (frames/s).
IMAGE_FPS = 30.0


@dataclass
class Frame:
    """One frame: ``image`` (h, w, 3) RGB uint8, ``timestamp`` in seconds, ``index`` from 0."""

    image: NDArray[np.uint8]
    timestamp: float
    index: int


#: The photos shipped in dependencies that ``sample:NAME`` opens.
SAMPLES = ("astronaut", "grace_hopper")


def sample_image(name: str) -> NDArray[np.uint8]:
    """A real face photo that ships inside a dependency, as RGB uint8.

    ``astronaut``: scikit-image's ``astronaut.png`` (NASA, public domain), needs scikit-image.
    ``grace_hopper``: matplotlib's ``grace_hopper.jpg`` (US Navy, public domain).
    """
    import cv2

    if name == "astronaut":
        try:
            import skimage.data
        except ImportError:
            raise ValueError("sample:astronaut needs scikit-image: pip install scikit-image") from None
        return np.ascontiguousarray(skimage.data.astronaut())
    if name == "grace_hopper":
        import matplotlib.cbook

        path = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
        return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    raise ValueError(f"sample: expected one of {', '.join(SAMPLES)}, got {name!r}")


def to_rgb8(image: NDArray, bgr: bool = True) -> NDArray[np.uint8]:
    """Any OpenCV-decoded image (grey, BGR, BGRA; 8 or 16 bit; float) to RGB uint8 (h, w, 3)."""
    import cv2

    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        image = (np.clip(np.nan_to_num(image), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"image: expected 8/16-bit or float pixels, got {image.dtype}")
    if image.ndim == 2 or image.shape[2] == 1:
        return cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if bgr else cv2.COLOR_RGBA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if bgr else np.ascontiguousarray(image)


def read_image(path: str | Path) -> NDArray[np.uint8]:
    """Read one image file as RGB uint8, or ``ValueError`` naming the file."""
    import cv2

    path = Path(path)
    data = np.fromfile(path, np.uint8) if path.is_file() else None
    if data is None:
        raise ValueError(f"{path}: no such file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return to_rgb8(image)


class FrameSource:
    """An iterable of :class:`Frame`, with what is known about the source.

    Attributes
    ----------
    name : str
        What the user gave.
    fps : float
        Nominal frames per second (0 when unknown).
    frame_count : int
        Number of frames if known in advance, else -1.
    live : bool
        Frames arrive in real time (a webcam).
    """

    def __init__(self, name: str, fps: float, frame_count: int, live: bool,
                 frames: Iterator[Frame], width: int = 0, height: int = 0) -> None:
        self.name, self.fps, self.frame_count, self.live = name, fps, frame_count, live
        self.width, self.height = width, height
        self._frames = frames

    def __iter__(self) -> Iterator[Frame]:
        return self._frames


def _orient(image: NDArray[np.uint8], rotate: int, mirror: bool) -> NDArray[np.uint8]:
    import cv2

    if rotate:
        code = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}[rotate]
        image = cv2.rotate(image, code)
    if mirror:
        image = np.ascontiguousarray(image[:, ::-1])
    return image


def _video_frames(cap, rotate: int, mirror: bool, live: bool, max_frames: int | None) -> Iterator[Frame]:
    import cv2

    t0 = time.monotonic()
    index = 0
    try:
        while max_frames is None or index < max_frames:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                if live:
                    log.warning("camera stopped delivering frames after %d frames", index)
                break
            ts = time.monotonic() - t0 if live else cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            yield Frame(_orient(to_rgb8(bgr), rotate, mirror), float(ts), index)
            index += 1
    finally:
        cap.release()


def _image_frames(paths: list[Path], rotate: int, mirror: bool, fps: float) -> Iterator[Frame]:
    index = 0
    for path in paths:
        try:
            image = read_image(path)
        except ValueError as exc:
            log.warning("skipping %s", exc)
            continue
        yield Frame(_orient(image, rotate, mirror), index / fps, index)
        index += 1


def open_source(spec: str | Path, rotate: int = 0, mirror: bool = False,
                max_frames: int | None = None, image_fps: float = IMAGE_FPS) -> FrameSource:
    """Open ``spec``: ``cam:N``, a video file, an image folder, an image file, or ``sample:NAME``.

    Raises ``ValueError`` naming the input when it cannot be opened.
    """
    import cv2

    if rotate not in (0, 90, 180, 270):
        raise ValueError(f"rotate: expected 0, 90, 180 or 270 degrees, got {rotate}")
    text = str(spec)
    if text.startswith("sample:"):
        image = sample_image(text.split(":", 1)[1])
        frames = iter([Frame(_orient(image, rotate, mirror), 0.0, 0)])
        return FrameSource(text, image_fps, 1, False, frames, image.shape[1], image.shape[0])
    if text.startswith("cam:"):
        try:
            device = int(text[4:])
        except ValueError:
            raise ValueError(f"input: expected cam:N with a device number, got {text!r}") from None
        cap = cv2.VideoCapture(device)
        if not cap.isOpened():
            raise ValueError(f"{text}: no camera at device {device}")
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        return FrameSource(text, fps, -1, True, _video_frames(cap, rotate, mirror, True, max_frames),
                           int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    path = Path(spec)
    if path.is_dir():
        paths = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        images = [p for p in paths if p.suffix.lower() in IMAGE_SUFFIXES]
        for p in sorted(set(paths) - set(images)):
            log.warning("skipping %s: not an image file", p)
        if not images:
            raise ValueError(f"{path}: folder holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        if max_frames is not None:
            images = images[:max_frames]
        return FrameSource(str(path), image_fps, len(images), False,
                           _image_frames(images, rotate, mirror, image_fps))
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        image = read_image(path)
        frames = iter([Frame(_orient(image, rotate, mirror), 0.0, 0)])
        return FrameSource(str(path), image_fps, 1, False, frames, image.shape[1], image.shape[0])
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"{path}: unsupported input type {suffix!r}; expected a video "
                         f"({', '.join(sorted(VIDEO_SUFFIXES))}), an image, a folder or cam:N")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file")
    # one decoder thread: FFmpeg's frame threads cost 1.3-1.4x the CPU of one (0.86 vs 1.23 ms a
    # 512x512 frame, 4.7 vs 6.0 ms at 1080p), and the capture's other stages need that CPU
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, DECODE_THREADS])
    if not cap.isOpened():
        cap = cv2.VideoCapture(str(path))  # a build without FFmpeg's parameters: its default backend
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open video (corrupt, or a codec this OpenCV build lacks)")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if max_frames is not None:
        count = min(count, max_frames) if count > 0 else max_frames
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    return FrameSource(str(path), fps, count if count > 0 else -1, False,
                       _video_frames(cap, rotate, mirror, False, max_frames),
                       int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))


#: FFmpeg decoder threads for video files (see open_source).
DECODE_THREADS = 1


def prefetch(frames: Iterator[Frame] | FrameSource, depth: int = 4) -> Iterator[Frame]:
    """Decode on a background thread (OpenCV releases the GIL) while the caller runs inference.

    Exceptions in the decoder are re-raised in the caller. Stops the thread when the caller stops.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def worker() -> None:
        try:
            for frame in frames:
                while not stop.is_set():
                    try:
                        q.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # handed to the consumer, which re-raises it
            q.put(exc)

    thread = threading.Thread(target=worker, name="facemorph-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=1.0)
