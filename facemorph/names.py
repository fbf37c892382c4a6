"""Blendshape names across spellings: ARKit's ``eyeBlinkLeft``, Live Link's ``EyeBlinkLeft``, ICT's
``eyeBlink_L``, and rigs that split one ARKit shape into halves (ICT's ``browInnerUp_L``/``_R``).

:func:`name_key` folds a name to one key (``eyeblinkleft``); :func:`name_matrix` is the conversion
matrix that carries weights from one naming to another by name alone: a shape drives the target of
the same key with weight 1, a whole shape drives both halves of a split target with weight 1, and
two halves of a split source drive their whole target with 1/2 each (the mean). Left/Right are the
subject's in every spelling.
"""

from __future__ import annotations

import re

import numpy as np
from numpy.typing import NDArray

HALVES = ("left", "right")


def name_key(name: str) -> str:
    """``eyeBlink_L`` / ``EyeBlinkLeft`` / ``eyeblink_left`` -> ``eyeblinkleft``."""
    n = name.strip()
    n = re.sub(r"[_\-. ]?(L|l)$", "Left", n) if re.search(r"[_\-. ](L|l)$", n) else n
    n = re.sub(r"[_\-. ]?(R|r)$", "Right", n) if re.search(r"[_\-. ](R|r)$", n) else n
    return re.sub(r"[^a-z0-9]", "", n.lower())


def _whole(key: str) -> str | None:
    """The unsplit key of a half (``browinnerupleft`` -> ``browinnerup``), None for other keys."""
    for half in HALVES:
        if key.endswith(half) and len(key) > len(half):
            return key[: -len(half)]
    return None


def name_matrix(source_names: list[str], target_names: list[str]) -> NDArray[np.float64]:
    """(t, s) weights from source shapes to target shapes by name (see the module doc); zero rows
    for targets no source name reaches, zero columns for sources no target name takes."""
    src = [name_key(n) for n in source_names]
    tgt = [name_key(n) for n in target_names]
    a = np.zeros((len(tgt), len(src)))
    src_keys, tgt_keys = set(src), set(tgt)
    for i, t in enumerate(tgt):
        same = [j for j, s in enumerate(src) if s == t]
        if same:
            a[i, same] = 1.0 / len(same)
            continue
        whole = _whole(t)
        if whole is not None and whole in src_keys:  # a split target: the whole source drives each half
            a[i, [j for j, s in enumerate(src) if s == whole]] = 1.0
            continue
        halves = [j for j, s in enumerate(src) if _whole(s) == t and s not in tgt_keys]
        if halves:  # a split source: its halves' mean drives the whole target
            a[i, halves] = 1.0 / len(halves)
    return a
