"""Atomic file writes and safe npz loading."""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

log = logging.getLogger(__name__)

#: The most array bytes :func:`save_npz` compresses (larger ones are stored: deflate is ~70 MB/s).
COMPRESS_MAX_BYTES = 256 * 2**20


def _plain_mode() -> int:
    """The mode a plain ``open(path, "w")`` gives a new file: 0666 less the umask."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[Path]:
    """A temporary path in ``path``'s folder for a writer that opens files itself (USD, a video
    encoder), renamed into place when the block ends, with the mode a plain write would have given
    (a temporary file is made private, 0600). ``suffix``: the temporary's (writers that pick the
    format from it), default ``path``'s. A failure leaves any old file intact."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix,
                                   dir=folder)
    except OSError as exc:
        raise OSError(f"cannot write {path}: {exc.strerror}") from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _plain_mode())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        kept = "the previous file is unchanged" if path.exists() else "nothing was written"
        raise OSError(f"cannot write {path}: {exc.strerror or exc} ({kept})") from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Write ``path`` through a temporary file in the same folder, then rename it into place, with
    the mode a plain write would have given.

    A failure (full disk, read-only folder, an exception in the block) leaves any old file intact.
    """
    with atomic_path(path, ".tmp") as tmp, open(tmp, mode) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def write_rows(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]],
               columns: Sequence[str] | None = None) -> Path:
    """A CSV table, written atomically: ``columns`` (default every key of the rows, in order of first
    appearance) as the header, one line per row (keys outside ``columns`` left out)."""
    import csv

    cols = list(columns) if columns is not None else list(dict.fromkeys(k for r in rows for k in r))
    with atomic_write(path, "w") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return Path(path)


def save_npz(path: str | os.PathLike[str], arrays: Mapping[str, Any], compressed: bool = True) -> Path:
    """Save ``arrays`` to ``path`` atomically. Strings are stored as unicode arrays (no pickle).

    ``compressed`` (zip deflate) holds only up to :data:`COMPRESS_MAX_BYTES` of arrays: deflate runs
    at ~70 MB/s on one core, so a scan-size rig (2.3 GB at 1.7 M vertices) is stored as it is (8 s
    instead of 37 s; about twice the size). ``np.load`` reads both alike.
    """
    path = Path(path)
    data = {k: np.asarray(v) for k, v in arrays.items()}
    size = sum(a.nbytes for a in data.values())
    if compressed and size > COMPRESS_MAX_BYTES:
        log.info("%s: %.1f GB of arrays stored uncompressed (deflate would take about %.0f s)", path.name,
                 size / 1e9, size / 70e6)
        compressed = False
    with atomic_write(path) as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **data)
    return path


#: The first bytes of a zip archive (an .npz: local file header, or an empty archive's end record)
#: and of a single .npy array.
ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
NPY_MAGIC = b"\x93NUMPY"


def load_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load every array of an npz file with ``allow_pickle=False``.

    Raises ``ValueError`` naming the file when it is missing, truncated, not an npz, or holds objects.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder; expected an .npz file (a session or a model)")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(len(NPY_MAGIC))
    # np.load takes anything that is neither a zip nor an .npy for a pickle, and refuses it as one:
    # a video or a text file given by mistake is named for what it is not
    if not head:
        raise ValueError(f"{path}: is empty; expected an .npz archive (a session or a model)")
    if head.startswith(NPY_MAGIC):
        raise ValueError(f"{path}: a single NumPy array (.npy); expected an .npz archive (a session or a model)")
    if not head.startswith(ZIP_MAGIC):
        raise ValueError(f"{path}: not an npz file (a NumPy zip archive: a session or a model); "
                         f"it starts with {head[:4]!r}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except ValueError as exc:
        raise ValueError(f"{path}: holds Python objects, refused (loading them could run code): {exc}") from None
    except (OSError, EOFError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable npz file ({exc})") from None
    except Exception as exc:  # zipfile.BadZipFile and friends: corrupt archives
        raise ValueError(f"{path}: corrupt npz file ({type(exc).__name__}: {exc})") from None


def scalar_int(data: Mapping[str, Any], key: str, source: str, default: int | None = None) -> int:
    """``data[key]`` as an int, or ``ValueError`` naming ``source`` when it is not one integer."""
    if key not in data:
        if default is None:
            raise ValueError(f"{source}: missing {key!r}")
        return default
    value = np.asarray(data[key])
    if value.size != 1 or not np.issubdtype(value.dtype, np.number) or not np.isfinite(value).all():
        raise ValueError(f"{source}: {key}: expected one integer, got {value.dtype} of shape {value.shape}")
    return int(value.reshape(()))
