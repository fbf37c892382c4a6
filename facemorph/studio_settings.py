"""What the studio remembers between runs: :class:`StudioSettings` and its TOML file.

The file (:func:`settings_path`) is ``$FACEMORPH_CONFIG``, else
``$XDG_CONFIG_HOME/facemorph/studio.toml`` (default ``~/.config/facemorph/studio.toml``). The app
writes it; a user may edit it, and a wrong key or type is reported by its line.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from .files import atomic_write
from .tomlfile import read_toml, toml_key, toml_string


@dataclass
class StudioSettings:
    """What the studio remembers between runs (units: mm, Hz, px)."""

    threshold_mm: float = 1.0
    policy: str = "default"
    groups: str = "three"
    auto_generate: bool = True
    filter_min_cutoff: float = 1.0
    width: int = 1280
    height: int = 800
    last_input: str = ""
    #: top of the error colour scale, mm; 0: twice the threshold (facemorph.render.error_scale_mm)
    error_scale_mm: float = 0.0
    #: matplotlib colour map of the error colours: turbo, viridis or jet (facemorph.render.COLOUR_MAPS)
    colour_map: str = "turbo"

    def capture_overrides(self) -> dict[str, Any]:
        """The capture settings' fields these set (:class:`facemorph.capture.CaptureSettings`)."""
        return {"threshold_mm": self.threshold_mm, "policy": self.policy, "groups": self.groups,
                "min_cutoff": self.filter_min_cutoff, "generate": self.auto_generate}


def settings_path() -> Path:
    """Where the studio keeps its settings (see the module doc)."""
    if os.environ.get("FACEMORPH_CONFIG"):
        return Path(os.environ["FACEMORPH_CONFIG"])
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "facemorph" / "studio.toml"


def load_settings(path: str | Path | None = None) -> StudioSettings:
    """Settings from TOML; a missing file gives the defaults. Unknown keys or wrong types raise
    ``ValueError`` naming the line."""
    path = Path(path) if path is not None else settings_path()
    if not path.exists():
        return StudioSettings()
    doc = read_toml(path)
    known = {f.name: f for f in fields(StudioSettings)}
    doc.check_keys(doc.data, set(known))
    values = {}
    defaults = StudioSettings()
    for key, value in doc.data.items():
        want = type(getattr(defaults, key))
        ok = isinstance(value, want) and not (want is not bool and isinstance(value, bool))
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            raise doc.error(f"{key} must be {want.__name__}, got {type(value).__name__} {value!r}", key)
        values[key] = value
    from .render import COLOUR_MAPS

    if values.get("colour_map", "turbo") not in COLOUR_MAPS:
        raise doc.error(f"colour_map must be one of {COLOUR_MAPS}, got {values['colour_map']!r}", "colour_map")
    if values.get("error_scale_mm", 0.0) < 0:
        raise doc.error(f"error_scale_mm must be >= 0 mm (0: twice the threshold), got {values['error_scale_mm']}",
                        "error_scale_mm")
    return StudioSettings(**values)


def save_settings(settings: StudioSettings, path: str | Path | None = None) -> Path:
    """Write ``settings`` as TOML to ``path`` (default :func:`settings_path`), atomically."""
    path = Path(path) if path is not None else settings_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# facemorph studio settings (written by the app; safe to edit)"]
    for key, value in asdict(settings).items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, str):
            text = toml_string(value)
        else:
            text = repr(value)
        lines.append(f"{toml_key(key)} = {text}")
    with atomic_write(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path
