"""Export sessions and models to animators' tools: glTF 2.0 binary (GLB), CSV and OBJ."""

from __future__ import annotations

from .csv import write_csv
from .gltf import read_glb, write_glb, write_session_glb
from .obj import write_obj_shapes

__all__ = ["read_glb", "write_csv", "write_glb", "write_obj_shapes", "write_session_glb"]
