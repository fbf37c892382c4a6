"""What every verb shares: the user-error exception and its exit status, the JSON summary, the
progress bar, output folders, and flag names in error messages."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tqdm import tqdm

#: The command's one-line description (``facemorph --help``).
DESCRIPTION = "The ``facemorph`` command line: a thin layer over the library."

#: The ``facemorph`` logger: every verb's one-line report and warnings go there (stderr).
log = logging.getLogger("facemorph")

#: The exit status of a user error (argparse's own for a bad flag).
EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem with what the user asked for: reported as one line, exit status 2."""


def progress(total: int | None, desc: str, enabled: bool | None = None) -> tqdm:
    """A frame counter on stderr (``total`` None or <= 0: open-ended); ``enabled`` default: when
    stderr is a terminal."""
    from tqdm import tqdm

    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total if total and total > 0 else None, desc=desc, unit="frame",
                disable=not enabled, dynamic_ncols=True, leave=False)


def emit(args: argparse.Namespace, summary: dict[str, Any], line: str) -> None:
    """A verb's result: ``line`` to the log (stderr), and ``summary`` as JSON on stdout with ``--json``."""
    log.info("%s", line)
    if getattr(args, "json", False):
        print(json.dumps(summary, sort_keys=True))


def parse_slice(text: str | None, flag: str) -> slice | None:
    """``A:B`` (either end may be left out) as a slice of frame indices; ``flag`` names it in errors."""
    if not text:
        return None
    try:
        a, b = (int(x) if x else None for x in text.split(":"))
    except ValueError:
        raise UserError(f"{flag}: expected A:B frame indices, got {text!r}") from None
    if a is not None and b is not None and 0 <= a and b <= a:
        raise UserError(f"{flag}: expected A < B (frames A to B-1), got {text!r}: no frames")
    return slice(a, b)


#: The capture and generation settings' fields and the flags that set them (a flag's argparse name is
#: the flag without its dashes): the settings are made from them, and a bad value is reported by its flag.
FLAG_OF = {"threshold_mm": "--threshold", "tolerance_sse": "--tolerance-sse", "policy": "--policy",
           "groups": "--groups", "max_shapes": "--max-shapes", "neutral": "--neutral",
           "min_cutoff": "--filter-min-cutoff", "beta": "--filter-beta", "fov_deg": "--fov",
           "keep_landmarks": "--keep-landmarks", "live": "--live", "autosave_s": "--autosave",
           "threads": "--threads", "orientation": "--orientation", "rotate": "--rotate", "mirror": "--mirror",
           "max_frames": "--max-frames", "stream": "--stream", "backend": "--backend", "rig": "--rig",
           "rig_transfer": "--rig-transfer", "score_prior": "--score-prior", "smoothing": "--smoothing",
           "source": "--source", "lip_fit": "--lip-fit", "overdrive": "--overdrive",
           "join_growth": "--join-growth"}


def flag_error(exc: ValueError) -> UserError:
    """``threshold_mm: expected > 0 mm, got -1`` -> ``--threshold: expected > 0 mm, got -1``."""
    text = str(exc)
    field, sep, rest = text.partition(":")
    return UserError(f"{FLAG_OF[field]}:{rest}" if sep and field in FLAG_OF else text)


#: Arguments that name an output (a file, or a folder the verb fills): their parent folders are made.
OUTPUT_ARGS = ("output", "glb", "write_map", "preview", "screenshot")


def make_parent(path: Path) -> None:
    """Create the output's folder, or say in one line why it cannot be (a file in the way, no rights)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"cannot write {path}: {path.parent} is a file, not a folder") from None
    except OSError as exc:
        raise UserError(f"cannot write {path}: cannot create {path.parent} ({exc.strerror})") from None


def session_path(path: str) -> Path:
    p = Path(path)
    if p.suffix != ".npz":
        raise UserError(f"{path}: a session is one .npz file; give a name ending in .npz")
    make_parent(p)
    return p
