"""Helpers shared by the benchmarks: shared-data lookup, results, tables."""

from __future__ import annotations

import datetime
import json
import os
import platform
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def shared_data() -> Path | None:
    path = Path(os.environ.get("FACEMORPH_SHARED", ROOT.parent / "shared" / "data"))
    return path if path.is_dir() else None


def shared_or_skip() -> Path | None:
    """The shared data folder, or None after saying what is skipped."""
    data = shared_data()
    if data is None:
        print("skipped: ../shared/data is absent (set FACEMORPH_SHARED to its path)")
    return data


def max_frames_args(doc: str, argv=None):
    import argparse

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--max-frames", type=int, default=None)
    return parser.parse_args(argv)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{os.cpu_count()} cores, {cpu}, no GPU, Python {platform.python_version()}"


def table(rows: list[dict], columns: list[str]) -> str:
    widths = [max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in columns]
    line = "| " + " | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(str(r.get(c, "")).ljust(w) for c, w in zip(columns, widths, strict=True)) + " |"
            for r in rows]
    return "\n".join([line, sep, *body])


def write_results(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"date": datetime.date.today().isoformat(), "machine": machine(), **payload}
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2))
    return path
