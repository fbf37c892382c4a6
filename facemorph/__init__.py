"""facemorph: performance-driven facial animation from an ordinary camera.

Video of a face -> 468 MediaPipe Face Mesh landmarks (onnxruntime) -> metric 3D face geometry and head
pose -> a blendshape model that grows on the fly, and its animation.

Array contract (applied once at each public boundary):
vertices ``(n, 3) float64``, faces ``(m, 3) int64``, deltas ``(k, n, 3) float64``, weights ``(k,)``.
"""

from __future__ import annotations

__version__ = "0.2.0"

__all__ = ["__version__"]
