"""The ARKit template rig and the personal rig made from it.

``data/arkit_template/`` holds ICT-FaceKit's ARKit-style expressions sampled at the canonical face's
468 vertices (scripts/build_arkit_template.py; its README says how): 51 shapes under ARKit's names as
MediaPipe spells them (``eyeBlinkLeft``; Left/Right the subject's), all of ARKit's 52 but
``tongueOut``, which no landmark sees.

:func:`arkit_rig` makes a person's rig from it: the template's deltas carried onto their neutral
(:mod:`.adapt`, deformation transfer by default), the blinks made to close this person's lids, and
the shapes put in a vertex group of their own, ``rig``, that weighs every vertex fully (the vertex
groups of the preset stay for the correctives). The adapted deltas are also returned: they are the
prior that the refinement keeps each named shape near (:class:`.generation.AutoGenerator`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..validation import check_vertices
from .adapt import adapt_template
from .model import BlendshapeModel

#: The vertex group of the named (template) shapes: weight 1 at every vertex.
RIG_GROUP = "rig"
#: The ARKit name with no counterpart in the template (no landmark sees the tongue).
MISSING = ("tongueOut",)
#: Shapes whose meaning is that the lids meet: their upper lid lands on the lower lid.
BLINKS = {"eyeBlinkLeft": "left", "eyeBlinkRight": "right"}


def data_dir() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "arkit_template"


@dataclass(frozen=True)
class ArkitTemplate:
    """``neutral`` (468, 3) cm in the canonical face's frame, ``deltas`` (51, 468, 3) cm, ``names``."""

    neutral: NDArray[np.float64]
    deltas: NDArray[np.float64]
    names: tuple[str, ...]


@functools.cache
def load_arkit_template() -> ArkitTemplate:
    from ..files import load_npz

    data = load_npz(data_dir() / "arkit_template.npz")
    return ArkitTemplate(np.asarray(data["neutral"], np.float64), np.asarray(data["deltas"], np.float64),
                         tuple(str(x) for x in data["names"]))


def close_lids(neutral: NDArray[np.floating], deltas: NDArray[np.floating], names: list[str]) -> NDArray[np.float64]:
    """The blink shapes (:data:`BLINKS`) of ``deltas`` (k, 468, 3) changed so that at weight 1 each
    upper-lid vertex lands on the lower lid below it (its height at that x, plus the lower lid's own
    motion in the blink), as ARKit's eyeBlink means; the other shapes and the other axes unchanged.
    ``neutral`` (468, 3) cm is the person's."""
    from ..canonical import load_canonical_face

    v = check_vertices("neutral", neutral, 468)
    out = np.array(deltas, np.float64)
    regions = load_canonical_face().regions
    for name, side in BLINKS.items():
        if name not in names:
            continue
        j = names.index(name)
        upper, lower = regions[f"{side}_eye_upper_lid"], regions[f"{side}_eye_lower_lid"]
        corners = np.intersect1d(upper, lower)
        lower_pos = v[lower] + out[j][lower]
        order = np.argsort(lower_pos[:, 0])
        moving = np.setdiff1d(upper, corners)
        target_y = np.interp(v[moving, 0] + out[j][moving, 0], lower_pos[order, 0], lower_pos[order, 1])
        out[j][moving, 1] = target_y - v[moving, 1]
    return out


def arkit_rig(neutral: NDArray[np.floating], faces: NDArray[np.int64], groups: str = "three",
              transfer: str = "deformation") -> tuple[BlendshapeModel, NDArray[np.float64]]:
    """A person's ARKit rig on ``neutral`` (468, 3) cm: the model (the 51 named shapes in the ``rig``
    group, the preset's groups beside it for correctives) and the adapted deltas (51, 468, 3) cm, the
    refinement's prior."""
    from .generation import initial_model

    tpl = load_arkit_template()
    base = initial_model(check_vertices("neutral", neutral, 468), faces, groups)
    adapted = adapt_template(tpl.neutral, tpl.deltas, base.neutral, base.faces, transfer)
    adapted = close_lids(base.neutral, adapted, list(tpl.names))
    gw = np.vstack([base.group_weights, np.ones((1, base.n_vertices))])
    rig = len(gw) - 1
    model = replace(base, group_weights=gw, group_names=[*base.group_names, RIG_GROUP], deltas=adapted,
                    names=list(tpl.names), shape_group=np.full(len(tpl.names), rig, np.int64))
    return model, adapted


def rig_group(model: BlendshapeModel) -> int | None:
    """Index of the ``rig`` vertex group, or None (a model without a template rig)."""
    return model.group_names.index(RIG_GROUP) if RIG_GROUP in model.group_names else None


def template_prior(model: BlendshapeModel, transfer: str = "deformation") -> dict[str, NDArray[np.float64]]:
    """The adapted template delta of each of ``model``'s named shapes (recomputed from its neutral: the
    same as at calibration, so a resumed take keeps its prior)."""
    if rig_group(model) is None:
        return {}
    tpl = load_arkit_template()
    adapted = close_lids(model.neutral, adapt_template(tpl.neutral, tpl.deltas, model.neutral, model.faces,
                                                       transfer), list(tpl.names))
    return {n: adapted[i] for i, n in enumerate(tpl.names) if n in model.names}
