"""Blendshape models that grow on the fly.

- :mod:`~facemorph.blendshapes.model`: the model, its evaluation and its npz file;
- :mod:`~facemorph.blendshapes.solver`: the bounded least-squares fit (exact active set);
- :mod:`~facemorph.blendshapes.groups`: soft vertex groups (presets and TOML);
- :mod:`~facemorph.blendshapes.regularise`: Laplacian smoothing of new shapes (libigl);
- :mod:`~facemorph.blendshapes.generation`: automatic generation policies and the online loop;
- :mod:`~facemorph.blendshapes.selection`: which generated shapes a take keeps (its end-of-take moves);
- :mod:`~facemorph.blendshapes.neutral`: robust neutral estimation.
"""

from __future__ import annotations

from .generation import AutoGenerator, GenerationSettings, autogen, fit_sequence
from .model import BlendshapeModel
from .solver import BoundedSolver, FitResult

__all__ = ["AutoGenerator", "BlendshapeModel", "BoundedSolver", "FitResult", "GenerationSettings",
           "autogen", "fit_sequence"]
