"""OBJ export: the neutral and one file per shape, same vertex count and order, cm."""

from __future__ import annotations

from pathlib import Path

from ..blendshapes.model import BlendshapeModel
from ..meshio import write_obj


def write_obj_shapes(folder: str | Path, model: BlendshapeModel) -> list[Path]:
    """``neutral.obj`` and ``<name>.obj`` (the shape at weight 1) in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    head = "facemorph blendshape; cm, +y up, +z toward the viewer; vertex order = the model's"
    paths = [write_obj(folder / "neutral.obj", model.neutral, model.faces, head)]
    for name, shape in zip(model.names, model.neutral + model.effective_deltas(), strict=True):
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
        paths.append(write_obj(folder / f"{safe}.obj", shape, model.faces, head + f"; shape {name}"))
    return paths
