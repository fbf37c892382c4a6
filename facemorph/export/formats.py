"""One call that writes a session (or a model) in any of the export formats, by name."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..blendshapes import BlendshapeModel
    from ..session import Session

#: The formats by name, and the file name a batch gives each (``{name}``: the clip's name).
FORMATS = {"glb": "{name}.glb", "livelink": "{name}_livelink.csv", "csv": "{name}.csv", "usd": "{name}.usda",
           "obj": "{name}_obj"}
#: The formats that need a session's animation (a model alone has none).
ANIMATED = ("csv", "livelink", "usd")


def export(out: str | Path, fmt: str, model: BlendshapeModel, session: Session | None = None,
           fps: float | None = None, material: Any = None, step: bool = False, shapes_only: bool = False,
           ) -> list[Path]:
    """Write ``session`` (or ``model`` alone) to ``out`` as ``fmt`` (one of :data:`FORMATS`); returns
    the files written. ``fps`` resamples the animation (GLB, USD, Live Link); ``material`` a
    :mod:`.material` texture; ``step`` STEP interpolation (GLB)."""
    from . import write_csv, write_glb, write_obj_shapes

    if fmt not in FORMATS:
        raise ValueError(f"fmt: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt in ANIMATED and session is None:
        raise ValueError(f"session: a model has no animation to write as {fmt}; give a session")
    out = Path(out)
    if session is not None and fps is not None:
        from .animation import resampled_session

        session = resampled_session(session, float(fps))
    if fmt == "glb":
        if session is None or shapes_only:
            write_glb(out, model, material=material)
        else:
            write_glb(out, model, session.weights, session.timestamps, session.pose, "STEP" if step else "LINEAR",
                      session.gaze, session.eye_centres, material)
        return [out]
    if fmt == "livelink":
        from .livelink import write_livelink_csv

        return [write_livelink_csv(out, session, fps)]
    if fmt == "csv":
        return [write_csv(out, session)]
    if fmt == "usd":
        from .usd import write_usd

        return [write_usd(out, session, fps, material)]
    return list(write_obj_shapes(out, model))
