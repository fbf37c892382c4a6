"""Many clips at once: captures spread over Ray workers that keep their networks loaded.

``run(inputs, out, settings)`` captures every input into ``out/<name>/session.npz`` (plus the
exports asked for) and writes ``out/summary.csv``, one row per input (:data:`COLUMNS`).

- **Workers keep their models.** One Ray actor per worker compiles the networks once
  (:func:`facemorph.landmarks.networks.keep_loaded`) and captures clip after clip; a clip's session
  is the one ``facemorph capture`` makes with the same settings.
- **Nothing half-written.** A worker writes into ``out/.work/`` and moves finished files into the
  clip's folder, the session last: a killed worker leaves no partial file where the results are.
  Ray restarts a lost worker and retries its clip (:data:`TASK_RETRIES`).
- **Nothing redone.** Each session records a key (:func:`input_key`: the input's bytes, the settings,
  the exports, facemorph's version) in its provenance; a re-run skips every clip whose session has the
  same key and whose exports exist.
- **A bad clip stops nothing.** It is ``failed`` in the summary, with the one line ``facemorph capture``
  would have printed.

``address``: None or ``"local"`` starts Ray on this machine (``workers`` processes, default one per
core); ``"auto"`` or ``HOST:PORT`` joins a running cluster (``ray start --head``). Ray is the
``batch`` extra: ``pip install 'facemorph-capture[batch]'``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from . import __version__
from .capture import CaptureSettings
from .export.formats import FORMATS
from .sources import IMAGE_SUFFIXES, VIDEO_SUFFIXES

log = logging.getLogger(__name__)

COLUMNS = ("input", "status", "frames", "faces_found", "blendshapes", "rms_mm_median", "seconds", "error")
STATUSES = ("ok", "failed", "skipped")
SUMMARY = "summary.csv"
SESSION = "session.npz"
#: Where workers write before a clip's files are moved into place (removed at the end of a run).
WORK = ".work"
#: A text file of inputs, one path a line (blank lines and ``#`` comments ignored; relative paths are
#: relative to the file).
MANIFEST_SUFFIXES = frozenset({".txt", ".lst"})
#: Times Ray retries a clip whose worker died (the worker is restarted as often).
TASK_RETRIES = 3
#: Bytes read at a time when hashing an input.
HASH_CHUNK = 1 << 20


def ray_missing_message() -> str:
    return "Ray is not installed: pip install 'facemorph-capture[batch]' (or pip install ray)"


# --- inputs ---------------------------------------------------------------------------------------


def _is_image_folder(path: Path) -> bool:
    return path.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir() if p.is_file())


def collect_inputs(inputs: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """The clips named by ``inputs``: video or image files as given, image folders as one clip each,
    other folders by every video and image folder inside (recursively, sorted), and manifests
    (:data:`MANIFEST_SUFFIXES`) by the paths they list. Each clip once, in order."""
    out: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_file() and path.suffix.lower() in MANIFEST_SUFFIXES:
            lines = [ln.strip() for ln in path.read_text().splitlines()]
            listed = [Path(ln) for ln in lines if ln and not ln.startswith("#")]
            missing = [str(p) for p in listed if not (p if p.is_absolute() else path.parent / p).exists()]
            if missing:
                raise ValueError(f"inputs: {path} lists paths that do not exist: {', '.join(missing[:3])}"
                                 + (f" and {len(missing) - 3} more" if len(missing) > 3 else ""))
            out += collect_inputs([p if p.is_absolute() else path.parent / p for p in listed])
        elif path.is_dir() and not _is_image_folder(path):
            found = [p for p in sorted(path.rglob("*")) if (p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
                     or _is_image_folder(p)]
            found = [p for p in found if WORK not in p.parts]
            if not found:
                raise ValueError(f"inputs: {path} holds no videos ({', '.join(sorted(VIDEO_SUFFIXES))}) "
                                 "or image folders")
            out += found
        elif path.exists():
            out.append(path)  # a video, an image, an image folder, or a file capture will reject
        else:
            raise ValueError(f"inputs: {path} does not exist")
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def clip_names(paths: Sequence[Path]) -> list[str]:
    """A folder name per clip: its stem, with its parent folders prepended where stems collide."""
    def own(p: Path) -> str:
        return p.stem if p.suffix.lower() in VIDEO_SUFFIXES | IMAGE_SUFFIXES else p.name

    names = [own(p) for p in paths]
    depth = 1
    while len(set(names)) < len(names) and depth < 8:
        counts = {n: names.count(n) for n in names}
        names = [("_".join([*p.resolve().parent.parts[-depth:], own(p)])
                  if counts[n] > 1 else n) for p, n in zip(paths, names, strict=True)]
        depth += 1
    return [n.replace(os.sep, "_") for n in names]


def input_key(path: Path, settings: CaptureSettings, exports: Sequence[str] = ()) -> str:
    """What a clip's result depends on, hashed (sha256, hex): the input's bytes (an image folder's
    file names and bytes), the capture settings, the exports and facemorph's version."""
    h = hashlib.sha256()
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(f.name.encode() if path.is_dir() else b"")
        with open(f, "rb") as fh:
            while chunk := fh.read(HASH_CHUNK):
                h.update(chunk)
    h.update(json.dumps(settings.as_dict(), sort_keys=True, default=str).encode())
    h.update(json.dumps(sorted(exports)).encode())
    h.update(__version__.encode())
    return h.hexdigest()


def expected_files(name: str, exports: Sequence[str]) -> list[str]:
    """The files a finished clip's folder holds: the session, then one per export."""
    return [SESSION, *(FORMATS[f].format(name=name) for f in exports)]


def finished_summary(folder: Path, name: str, exports: Sequence[str], key: str) -> dict[str, Any] | None:
    """The summary of the finished clip in ``folder`` when its session records ``key`` and its exports
    exist, else None (the clip is to be captured)."""
    from .session import Session

    if not all((folder / f).exists() for f in expected_files(name, exports)):
        return None
    try:
        session = Session.load(folder / SESSION)
    except (ValueError, OSError):
        return None
    return session.summary() if session.provenance.get("batch", {}).get("key") == key else None


# --- one clip (what a worker runs) -----------------------------------------------------------------


def capture_clip(path: Path, folder: Path, work: Path, settings: CaptureSettings, exports: Sequence[str],
                 key: str) -> dict[str, Any]:
    """Capture ``path`` into ``folder`` (through ``work``) and export it; returns its summary row.
    Every failure becomes a ``failed`` row with the line ``facemorph capture`` would have printed."""
    from .capture import capture
    from .export.formats import export
    from .models import ModelsMissingError

    t0 = time.perf_counter()
    row: dict[str, Any] = {"input": str(path), "status": "failed", "frames": "", "faces_found": "",
                           "blendshapes": "", "rms_mm_median": "", "seconds": "", "error": ""}
    name = folder.name
    staging = work / f"{name}-{key[:12]}"
    shutil.rmtree(staging, ignore_errors=True)  # what a killed attempt left
    try:
        staging.mkdir(parents=True)
        session = capture(str(path), staging / SESSION, replace(settings))
        session.provenance["batch"] = {"key": key, "input": str(path), "exports": list(exports)}
        for fmt in exports:
            export(staging / FORMATS[fmt].format(name=name), fmt, session.model, session)
        session.save(staging / SESSION)
        folder.mkdir(parents=True, exist_ok=True)
        for f in [*expected_files(name, exports)[1:], SESSION]:  # the session last: it marks the clip done
            target = folder / f
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(staging / f, target)
        summary = session.summary()
        row.update({k: summary[k] for k in ("frames", "faces_found", "blendshapes", "rms_mm_median")}, status="ok")
        stats = session.provenance.get("stats", {})
        row["fps"] = stats.get("fps")
    except (ValueError, OSError, ModelsMissingError) as exc:
        row["error"] = f"facemorph capture: error: {exc}"
    except Exception as exc:  # a bug, not a bad input: recorded, and the batch goes on
        log.exception("capturing %s", path)
        row["error"] = f"facemorph capture: {type(exc).__name__}: {exc}"
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


class ClipWorker:
    """A worker's state: the compiled networks, kept from clip to clip (a Ray actor in :func:`run`)."""

    def __init__(self) -> None:
        from .landmarks.networks import keep_loaded

        keep_loaded(True)
        logging.basicConfig(level=logging.WARNING, format="facemorph: %(message)s")

    def pid(self) -> int:
        return os.getpid()

    def capture(self, path: str, folder: str, work: str, settings: CaptureSettings, exports: Sequence[str],
                key: str) -> dict[str, Any]:
        return capture_clip(Path(path), Path(folder), Path(work), settings, exports, key)


# --- the batch -------------------------------------------------------------------------------------


def check_settings(settings: CaptureSettings, exports: Sequence[str]) -> None:
    """What a batch cannot do: a live stream, or an export that does not exist."""
    if settings.stream:
        raise ValueError(f"settings.stream: a batch streams nothing, got {settings.stream!r}")
    if settings.live:
        raise ValueError("settings.live: a batch reads files as fast as it can (live: drop frames when behind)")
    bad = [f for f in exports if f not in FORMATS]
    if bad:
        raise ValueError(f"exports: expected some of {', '.join(FORMATS)}, got {', '.join(bad)}")


def init_ray(address: str | None, workers: int | None) -> bool:
    """Connect to (or start) Ray; True when this call started it (and :func:`run` shuts it down)."""
    try:
        import ray
    except ImportError:
        raise ValueError(ray_missing_message()) from None
    if ray.is_initialized():
        return False
    common = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address in (None, "local"):
        ray.init(num_cpus=workers or os.cpu_count() or 1, **common)
    else:
        ray.init(address=address, **common)
    return True


def run(inputs: Iterable[str | os.PathLike[str]], out: str | os.PathLike[str], settings: CaptureSettings | None = None,
        address: str | None = None, workers: int | None = None, exports: Sequence[str] = (),
        on_result: Callable[[dict[str, Any]], None] | None = None, worker_pids: list[int] | None = None,
        ) -> list[dict[str, Any]]:
    """Capture every input on Ray workers; returns the summary rows (also in ``out/summary.csv``).

    Parameters
    ----------
    inputs
        Files, folders and manifests (:func:`collect_inputs`).
    out
        The output folder: ``out/<name>/session.npz`` and the exports per clip, ``out/summary.csv``.
    settings
        The capture settings, the same for every clip (default :class:`CaptureSettings`).
    address
        None or ``"local"``: Ray on this machine; ``"auto"`` or ``HOST:PORT``: a running cluster.
    workers
        Worker processes (default: one per CPU the cluster has).
    exports
        Formats to write per clip (:data:`facemorph.export.formats.FORMATS`).
    on_result
        Called with each row as its clip finishes (progress bars).
    worker_pids
        Filled with the workers' process ids once they run (tests kill one).
    """
    settings = settings or CaptureSettings()
    exports = list(dict.fromkeys(exports))
    check_settings(settings, exports)
    paths = collect_inputs(inputs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / WORK
    names = clip_names(paths)
    rows: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, str]] = []
    for i, (path, name) in enumerate(zip(paths, names, strict=True)):
        key = input_key(path, settings, exports)
        s = finished_summary(out / name, name, exports, key)
        if s is not None:
            rows[i] = {"input": str(path), "status": "skipped", **{k: s[k] for k in COLUMNS[2:6]}, "seconds": 0.0,
                       "error": ""}
            if on_result:
                on_result(rows[i])
        else:
            todo.append((i, key))
    if todo:
        rows.update(_dispatch(paths, names, todo, out, work, settings, exports, address, workers, on_result,
                              worker_pids))
    shutil.rmtree(work, ignore_errors=True)
    ordered = [rows[i] for i in range(len(paths))]
    write_summary(ordered, out / SUMMARY)
    return ordered


def _dispatch(paths, names, todo, out: Path, work: Path, settings, exports, address, workers, on_result,
              worker_pids) -> dict[int, dict[str, Any]]:
    import ray

    started = init_ray(address, workers)
    try:
        n = max(1, min(len(todo), workers or int(ray.cluster_resources().get("CPU", 1))))
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=TASK_RETRIES)(ClipWorker)
        pool = [actor.remote() for _ in range(n)]
        if worker_pids is not None:
            worker_pids[:] = ray.get([a.pid.remote() for a in pool])
        pending = list(todo)
        running: dict[Any, tuple[int, Any]] = {}
        done: dict[int, dict[str, Any]] = {}
        idle = list(pool)
        while pending or running:
            while pending and idle:
                i, key = pending.pop(0)
                a = idle.pop()
                ref = a.capture.remote(str(paths[i]), str(out / names[i]), str(work), settings, exports, key)
                running[ref] = (i, a)
            ready, _ = ray.wait(list(running), num_returns=1)
            i, a = running.pop(ready[0])
            try:
                row = ray.get(ready[0])
            except ray.exceptions.RayError as exc:  # the worker died more often than Ray retries
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                row = {"input": str(paths[i]), "status": "failed", **dict.fromkeys(COLUMNS[2:], ""),
                       "error": f"facemorph batch: the worker was lost: {first}"}
            done[i] = row
            idle.append(a)
            if on_result:
                on_result(row)
        return done
    finally:
        if started:
            ray.shutdown()


def write_summary(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """``summary.csv``: :data:`COLUMNS`, one row per input (written atomically)."""
    from .files import write_rows

    return write_rows(path, rows, COLUMNS)


def totals(rows: Sequence[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """The batch in numbers: clips ok, failed, skipped, the wall time and clips per minute."""
    count = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    return {**count, "clips": len(rows), "seconds": round(seconds, 2),
            "clips_per_minute": round(60.0 * (count["ok"] + count["failed"]) / seconds, 2) if seconds > 0 else None}
