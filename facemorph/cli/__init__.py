"""The ``facemorph`` command line: a thin layer over the library.

Every verb logs to stderr and, with ``--json``, prints a machine-readable summary on stdout. A user
error (bad input, missing models) prints one line on stderr and exits with status 2.

The verbs live by what they work on, each module a thin layer over the library's own:
:mod:`.capture_verbs` (video in), :mod:`.model_verbs` (models and sequences), :mod:`.rig_verbs`
(transfer between rigs), :mod:`.output_verbs` (what a session shows and writes); :mod:`.parser`
declares them and :mod:`.common` holds what they share. ``main`` runs one.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from .common import EXIT_USER_ERROR, OUTPUT_ARGS, UserError, make_parent
from .parser import build_parser

__all__ = ["EXIT_USER_ERROR", "UserError", "build_parser", "main"]


def _interrupt_on_sigterm():
    """SIGTERM ends any verb like Ctrl-C: atomic writes drop their temp file, nothing is half-written
    (capture installs its own handler, which saves the session first). Returns the previous handler."""
    import signal
    import threading

    def interrupt(signum, frame) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, interrupt)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["studio"]:  # the GUI app parses its own arguments (apps/studio)
        try:
            from facemorph_studio.app import main as studio_main
        except ImportError as exc:
            print(f"facemorph studio: error: the studio app is not installed ({exc})", file=sys.stderr)
            return EXIT_USER_ERROR
        return studio_main(argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's usage error (2, printed) or --help (0): a status, not an exit
        return int(exc.code or 0)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="facemorph: %(message)s", stream=sys.stderr)
    from ..memory import ordinary_pages
    from ..models import ModelsMissingError

    previous = _interrupt_on_sigterm()
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        # one rule for every verb: the folders an output goes into are made (a file or a folder output)
        for name in OUTPUT_ARGS:
            if getattr(args, name, None):
                make_parent(Path(getattr(args, name)))
        # a verb's large arrays (a scan's rig is gigabytes) without NumPy's huge-page advice, whose
        # first touch waits for memory compaction (facemorph.memory)
        with ordinary_pages():
            return func(args)
    except (UserError, ValueError, ModelsMissingError, OSError) as exc:
        print(f"facemorph {args.verb}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"facemorph {args.verb}: interrupted; nothing half-written", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)
