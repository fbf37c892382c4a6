"""Packaging: the explicit package list in pyproject.toml covers every facemorph subpackage."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "facemorph").rglob("__init__.py")
             if "data" not in p.parts}
    assert found <= listed, sorted(found - listed)
    assert "facemorph_studio" in listed
