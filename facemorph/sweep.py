"""Experiment sweeps: a grid of generation settings times inputs, run on Ray, as one tidy table.

A sweep is a TOML file (``examples/sweep.toml``)::

    held_out = 0.33              # the last third of every input is fitted with the model frozen
    inputs = ["synthetic:1", "clip.mp4", "sequence.npz"]

    [[grid]]                     # each table is a product of its lists; the tables are joined
    policy = ["paper"]
    tolerance_sse = [2.0, 10.0, 50.0]

    [[grid]]
    policy = ["default"]
    threshold_mm = [0.7, 1.0, 2.0]

Inputs: ``synthetic:SEED`` (or ``synthetic:SEED:FRAMES``; a performance of known expressions with
0.5 mm noise, errors against its clean truth), a mesh sequence (``.npz``, :mod:`facemorph.sequence`),
or a clip (video or image folder, captured once with the default settings and ``rig="none"``, its
metric landmarks used as the sequence). Grid keys are :class:`GenerationSettings` fields, plus
``min_cutoff`` and ``beta`` (the One-Euro filter of a clip's capture).

Output in ``OUT``: ``results.csv`` (one row per run: input, the settings as columns, then ``shapes``,
``train_rms_mm``, ``held_out_rms_mm``, ``held_out_p95_mm``, ``lip_gap_error_mm``, ``seconds``,
``status``, ``error``), ``runs/<id>.npz`` (the model and the per-frame errors), and the plots drawn
from them: ``error_over_time.png`` (the paper's Figure 10), ``rms_vs_shapes.png`` and
``heatmap.png`` (held-out RMS over settings x inputs: the tolerance study).
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from .blendshapes.generation import GenerationSettings
from .tomlfile import read_toml

log = logging.getLogger(__name__)

RESULTS = "results.csv"
METRICS = ("shapes", "train_rms_mm", "held_out_rms_mm", "held_out_p95_mm", "lip_gap_error_mm", "seconds", "status",
           "error")
#: Grid keys that shape a clip's capture (its filter: CaptureSettings fields) rather than the generation.
CAPTURE_KEYS = ("min_cutoff", "beta")
GENERATION_KEYS = frozenset(f.name for f in fields(GenerationSettings))


@dataclass
class SweepConfig:
    """A parsed sweep: ``inputs`` as written, the ``runs`` (one settings dict each), the held-out share."""

    inputs: list[str]
    runs: list[dict[str, Any]]
    held_out: float
    base: Path


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    table: Path
    plots: list[Path]


def load_config(path: str | Path) -> SweepConfig:
    """Read and check a sweep file (``ValueError`` naming the key at fault)."""
    path = Path(path)
    try:
        data = read_toml(path).data  # missing, a folder, not UTF-8 text, a syntax error: named
    except ValueError as exc:
        raise ValueError(f"config: {exc}") from None
    inputs = data.get("inputs")
    if not isinstance(inputs, list) or not inputs or not all(isinstance(i, str) for i in inputs):
        raise ValueError(f"inputs: expected a non-empty list of paths or synthetic:SEED in {path}, got {inputs!r}")
    held = data.get("held_out", 0.33)
    if not isinstance(held, int | float) or not 0 < held < 1:
        raise ValueError(f"held_out: expected a share in (0, 1), got {held!r}")
    grids = data.get("grid", [{}])
    grids = [grids] if isinstance(grids, dict) else grids
    runs: list[dict[str, Any]] = []
    for g in grids:
        for key, values in g.items():
            if key not in GENERATION_KEYS and key not in CAPTURE_KEYS:
                raise ValueError(f"grid.{key}: not a setting (expected one of "
                                 f"{', '.join(sorted(GENERATION_KEYS | set(CAPTURE_KEYS)))})")
            if not isinstance(values, list) or not values:
                raise ValueError(f"grid.{key}: expected a non-empty list of values, got {values!r}")
        keys = list(g)
        for combo in itertools.product(*(g[k] for k in keys)):
            run = dict(zip(keys, combo, strict=True))
            GenerationSettings(**{k: v for k, v in run.items() if k in GENERATION_KEYS})  # validates
            runs.append(run)
    extra = set(data) - {"inputs", "held_out", "grid"}
    if extra:
        raise ValueError(f"config: unknown keys {', '.join(sorted(extra))} in {path} (expected inputs, held_out, grid)")
    return SweepConfig(list(inputs), runs, float(held), path.parent)


# --- inputs ---------------------------------------------------------------------------------------


def load_input(spec: str, base: Path, capture_keys: dict[str, Any]) -> dict[str, Any]:
    """An input as ``frames`` (T, n, 3) cm, ``clean`` (truth, or the frames), ``neutral`` (or None)
    and ``faces``."""
    from .canonical import load_canonical_face

    if spec.startswith("synthetic:"):
        from .synthetic import synthetic_performance

        parts = spec.split(":")
        try:
            seed, frames = int(parts[1]), int(parts[2]) if len(parts) > 2 else 600
        except (ValueError, IndexError):
            raise ValueError(f"inputs: expected synthetic:SEED or synthetic:SEED:FRAMES, got {spec!r}") from None
        p = synthetic_performance(frames, seed=seed)
        return {"frames": p.frames, "clean": p.clean, "neutral": None, "faces": p.faces}
    path = Path(spec) if Path(spec).is_absolute() else base / spec
    if not path.exists():
        raise ValueError(f"inputs: {path} does not exist")
    if path.suffix == ".npz":
        from .sequence import load_sequence

        seq = load_sequence(path)
        return {"frames": seq.frames, "clean": seq.frames, "neutral": seq.neutral, "faces": seq.faces}
    from .capture import CaptureSettings, capture

    settings = CaptureSettings(rig="none", keep_landmarks=True, **{k: float(v) for k, v in capture_keys.items()})
    session = capture(str(path), None, settings)
    metric = session.metric[session.found].astype(np.float64)
    if len(metric) < 10:
        raise ValueError(f"inputs: {path} has {len(metric)} frames with a face; a sweep needs at least 10")
    return {"frames": metric, "clean": metric, "neutral": session.model.neutral, "faces": load_canonical_face().faces}


def run_one(data: dict[str, Any], settings: dict[str, Any], held_out: float) -> dict[str, Any]:
    """One run: generate on the first part, fit the held-out rest frozen; the metrics and series."""
    from .blendshapes import autogen, fit_sequence
    from .metrics import lip_gap_error_mm, rms_mm

    t0 = time.perf_counter()
    frames, clean = data["frames"], data["clean"]
    split = max(2, round(len(frames) * (1 - held_out)))
    gen_settings = GenerationSettings(**{k: v for k, v in settings.items() if k in GENERATION_KEYS})
    model, fit = autogen(frames[:split], data["faces"], data["neutral"], gen_settings)
    held = fit_sequence(model, frames[split:], lip_fit=gen_settings.lip_fit, overdrive=gen_settings.overdrive)
    recon = model.evaluate(np.nan_to_num(held.weights.astype(np.float64)))
    e = rms_mm(recon, clean[split:])
    gap, _ = lip_gap_error_mm(recon, clean[split:], model.neutral)
    return {"shapes": model.n_shapes, "train_rms_mm": round(float(np.nanmedian(fit.rms_mm)), 4),
            "held_out_rms_mm": round(float(np.median(e)), 4), "held_out_p95_mm": round(float(np.quantile(e, 0.95)), 4),
            "lip_gap_error_mm": round(float(gap), 4), "seconds": round(time.perf_counter() - t0, 3), "status": "ok",
            "error": "", "series": {"online_rms_mm": fit.rms_mm, "held_out_rms_mm": e,
                                    "added_at": np.asarray(fit.added_at, np.int64), "split": split},
            "model": model}


# --- the sweep ------------------------------------------------------------------------------------


def run(config: SweepConfig, out: str | Path, address: str | None = None, workers: int | None = None) -> SweepResult:
    """Run every (input, settings) of ``config`` on Ray; write the table and the plots in ``out``."""
    from .batch import init_ray

    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    started = init_ray(address, workers)  # first: says how to install Ray when it is missing
    import ray

    try:
        remote_load = ray.remote(num_cpus=1, max_retries=2)(_load_or_error)
        remote_run = ray.remote(num_cpus=1, max_retries=2)(_run_or_error)
        # an input is loaded (a clip captured) once per filter setting, then shared by every run
        loads: dict[tuple, Any] = {}
        jobs = []
        for spec in config.inputs:
            for settings in config.runs:
                cap = tuple(sorted((k, settings[k]) for k in CAPTURE_KEYS if k in settings))
                if (spec, cap) not in loads:
                    loads[(spec, cap)] = remote_load.remote(spec, config.base, dict(cap))
                jobs.append((spec, settings, remote_run.remote(loads[(spec, cap)], settings, config.held_out)))
        rows = []
        for n, (spec, settings, ref) in enumerate(jobs):
            res = ray.get(ref)
            run_id = f"run{n:03d}"
            row = {"run": run_id, "input": spec, **{k: settings.get(k, "") for k in _setting_columns(config)},
                   **{k: res.get(k, "") for k in METRICS}}
            if res.get("status") == "ok":
                s = res["series"]
                res["model"].save(out / "runs" / f"{run_id}_model.npz")
                np.savez(out / "runs" / f"{run_id}.npz", online_rms_mm=s["online_rms_mm"],
                         held_out_rms_mm=s["held_out_rms_mm"], added_at=s["added_at"], split=s["split"])
            rows.append(row)
    finally:
        if started:
            ray.shutdown()
    table = write_table(rows, out / RESULTS)
    plots = plot_results(rows, out, config)
    return SweepResult(rows, table, plots)


def _load_or_error(spec: str, base: Path, cap: dict[str, Any]) -> dict[str, Any]:
    try:
        return load_input(spec, base, cap)
    except (ValueError, OSError) as exc:
        return {"error": str(exc)}


def _run_or_error(data: dict[str, Any], settings: dict[str, Any], held_out: float) -> dict[str, Any]:
    if "error" in data:
        return {"status": "failed", "error": data["error"]}
    try:
        return run_one(data, settings, held_out)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return {"status": "failed", "error": str(exc)}


def _setting_columns(config: SweepConfig) -> list[str]:
    return list(dict.fromkeys(k for r in config.runs for k in r))


def write_table(rows: list[dict[str, Any]], path: Path) -> Path:
    """The tidy table: one row per run, settings then metrics as columns (CSV, written atomically)."""
    from .files import write_rows

    return write_rows(path, rows)


def _label(row: dict[str, Any], keys: list[str]) -> str:
    return ", ".join(f"{k} {row[k]}" for k in keys if row.get(k, "") != "")


def plot_results(rows: list[dict[str, Any]], out: Path, config: SweepConfig) -> list[Path]:
    """The paper's plots from the table and the runs' series (matplotlib, without pyplot)."""
    from .figures import figure, save_png

    keys = _setting_columns(config)
    ok = [r for r in rows if r["status"] == "ok"]
    written = []
    if not ok:
        return written
    # 1. error over time on the first input, every run, with markers where shapes were added
    first = ok[0]["input"]
    fig, ax = figure((8, 3.6))
    for r in (r for r in ok if r["input"] == first):
        s = np.load(out / "runs" / f"{r['run']}.npz")
        line, = ax.plot(s["online_rms_mm"], lw=0.8, label=f"{_label(r, keys)} ({r['shapes']} shapes)")
        added = s["added_at"]
        ax.plot(added, s["online_rms_mm"][np.clip(added, 0, len(s["online_rms_mm"]) - 1)], "|", ms=8,
                color=line.get_color())
    ax.set_xlabel("frame (learning part)")
    ax.set_ylabel("fit RMS (mm)")
    ax.set_title(f"Error over time, {first} (ticks: shapes added)")
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    written.append(save_png(fig, out / "error_over_time.png"))
    # 2. held-out RMS and lip-gap error against the number of shapes
    fig, axes = figure((9, 3.6), ncols=2)
    groups = sorted({r.get("policy", "") or "default" for r in ok})
    for policy in groups:
        sel = [r for r in ok if (r.get("policy", "") or "default") == policy]
        axes[0].scatter([r["shapes"] for r in sel], [r["held_out_rms_mm"] for r in sel], label=f"{policy} policy")
        axes[1].scatter([r["shapes"] for r in sel], [r["lip_gap_error_mm"] for r in sel], label=f"{policy} policy")
    for a, what in zip(axes, ("held-out RMS median (mm)", "closed-lip gap error (mm)"), strict=True):
        a.set_xlabel("number of blendshapes")
        a.set_ylabel(what)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Accuracy against model size (one point per run)")
    fig.tight_layout()
    written.append(save_png(fig, out / "rms_vs_shapes.png"))
    # 3. held-out RMS over settings x inputs: the tolerance study as a heat map
    settings_labels = list(dict.fromkeys(_label(r, keys) for r in rows))
    inputs = list(dict.fromkeys(r["input"] for r in rows))
    grid = np.full((len(settings_labels), len(inputs)), np.nan)
    for r in ok:
        grid[settings_labels.index(_label(r, keys)), inputs.index(r["input"])] = float(r["held_out_rms_mm"])
    fig, ax = figure((2.5 + 1.3 * len(inputs), 1.2 + 0.35 * len(settings_labels)))
    im = ax.imshow(grid, cmap="viridis", aspect="auto")
    for (i, j), v in np.ndenumerate(grid):
        ax.text(j, i, "failed" if np.isnan(v) else f"{v:.2f}", ha="center", va="center", fontsize=7,
                color="white" if np.isnan(v) or v < np.nanmean(grid) else "black")
    ax.set_xticks(range(len(inputs)), [Path(i).name for i in inputs], rotation=20, fontsize=7)
    ax.set_yticks(range(len(settings_labels)), settings_labels, fontsize=7)
    fig.colorbar(im, ax=ax, label="held-out RMS median (mm)")
    ax.set_title("Held-out RMS, settings x inputs", fontsize=9)
    fig.tight_layout()
    written.append(save_png(fig, out / "heatmap.png"))
    return written
