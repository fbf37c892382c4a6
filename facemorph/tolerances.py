"""Named numerical tolerances, in one place.

Every float comparison in the library uses one of these; each says why it has the value it has.
"""

from __future__ import annotations

#: Below this a length (cm) is treated as zero, e.g. a degenerate edge or a zero-norm delta.
#: 1e-9 cm is far below any measurement (landmark noise is ~0.05 cm) and far above float64 round-off
#: on face-sized coordinates (~1e-15 * 10 cm).
LENGTH_EPS_CM = 1e-9

#: Triangle area (cm^2) under which a face counts as degenerate.
AREA_EPS_CM2 = 1e-10

#: Relative tolerance for the bounded least-squares solver's KKT conditions (gradient sign on the
#: active bounds). Relative to the gradient scale so it is independent of units.
KKT_RTOL = 1e-10

#: Diagonal ridge added to Gram matrices that may be singular (duplicate shapes), relative to their
#: trace / k. Small enough not to bias well-posed fits (< 1e-9 relative), big enough for Cholesky.
GRAM_RIDGE_REL = 1e-12

#: Scores (probabilities) from the networks are compared against thresholds in [0, 1]; this is the
#: clip applied to logits before the sigmoid, as MediaPipe does (score_clipping_thresh).
LOGIT_CLIP = 100.0

#: Two vertices of a mesh from a file are "the same" when they agree to this fraction of the mesh's
#: bounding-box diagonal (1e-9 of a 30 cm head is 3 nm: only exact or float-printing duplicates).
DUPLICATE_REL = 1e-9

#: A triangle is degenerate when its area is below this fraction of the squared bounding-box diagonal
#: (1e-14 of (30 cm)^2 ~ 1e-11 cm^2): a cotangent weight on it would overflow.
SLIVER_AREA_REL = 1e-14

#: A blendshape weight may pass its [0, 1] box by this much (round-off of the bounded solves) and still
#: be valid (facemorph.testing.assert_weights_valid).
WEIGHT_BOX_TOL = 1e-9
