"""An experiment's test suite, as a facemorph user writes one (the fixtures come from facemorph's
pytest plugin; run it with ``pytest examples/`` once facemorph is installed).

It checks a generation policy on a synthetic performance with known truth: weights valid, the
held-out frames within 1.5 mm RMS on the lips, closed lips within 0.5 mm of closed.
``FACEMORPH_EXAMPLE_POLICY=too-few-shapes`` swaps in a deliberately wrong policy (a growth threshold
no expression passes: no shapes at all), to see how a failure reads.
"""

import os

import numpy as np

from facemorph.blendshapes import GenerationSettings, autogen, fit_sequence
from facemorph.metrics import lip_gap_error_mm
from facemorph.testing import assert_meshes_close, assert_weights_valid

POLICIES = {"mine": GenerationSettings(threshold_mm=1.0), "too-few-shapes": GenerationSettings(threshold_mm=30.0)}
POLICY = POLICIES[os.environ.get("FACEMORPH_EXAMPLE_POLICY", "mine")]


def test_my_policy_keeps_the_lips(synthetic_performance, facemorph_record):
    perf = synthetic_performance(seed=1, shapes=6, noise_mm=0.5)
    model, _ = autogen(perf.frames[:200], perf.faces, perf.neutral, POLICY)
    held = fit_sequence(model, perf.frames[200:])
    assert_weights_valid(held.weights, model.n_shapes, upper=held.upper)  # the fit's bounds (overdrive)
    recon = model.evaluate(np.nan_to_num(held.weights))
    assert_meshes_close(recon, perf.clean[200:], rms_mm=1.5, region="lips", name="held-out frames")
    gap_mm, closed = lip_gap_error_mm(recon, perf.clean[200:], perf.neutral)
    facemorph_record("lip_gap_mm", gap_mm)
    assert closed > 0 and gap_mm <= 0.5
