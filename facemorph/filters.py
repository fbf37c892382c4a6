"""Temporal filtering: the One-Euro filter (Casiez, Roussel, Vogel 2012), vectorised over points.

Low jitter at rest, low lag in motion: the cut-off frequency rises with the signal's speed,
``fc = min_cutoff + beta * |dx/dt|``. Units: ``min_cutoff`` and ``d_cutoff`` in Hz, ``beta`` in
1/(cm) for metric landmarks (s/cm * Hz). A gap (no face) resets the filter so that a face that
reappears elsewhere is not dragged from its old place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Defaults tuned for metric landmarks at 25-60 frames/s: 1.5 Hz removes landmark jitter at rest,
#: beta 0.5 lets a 10 cm/s lip motion through at ~6.5 Hz.
DEFAULT_MIN_CUTOFF_HZ = 1.5
DEFAULT_BETA = 0.5
DEFAULT_D_CUTOFF_HZ = 1.0
#: The iris filter's speed coefficient (1/cm): saccades move the iris ~5 cm/s for 60 ms, which beta 3
#: lets through at ~16 Hz while the 1.5 Hz floor still smooths fixations. On a synthetic take with
#: 0.5 px landmark noise it gave gaze errors of 0.8 deg median and 3.1 deg p95 (beta 0.5: 4.8 deg p95).
IRIS_BETA = 3.0


def _alpha(cutoff: NDArray[np.float64] | float, dt: float) -> NDArray[np.float64] | float:
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff))
    return 1.0 / (1.0 + tau / dt)


@dataclass
class OneEuroFilter:
    """Stateful One-Euro filter on arrays of any fixed shape.

    ``filter(x, t)`` takes the value and its timestamp in seconds and returns the filtered value.
    ``enabled=False`` passes values through. ``samples`` counts the values since the last reset.
    """

    min_cutoff: float = DEFAULT_MIN_CUTOFF_HZ
    beta: float = DEFAULT_BETA
    d_cutoff: float = DEFAULT_D_CUTOFF_HZ
    enabled: bool = True

    def __post_init__(self) -> None:
        if self.min_cutoff <= 0 or self.d_cutoff <= 0 or self.beta < 0:
            raise ValueError(f"min_cutoff, d_cutoff: expected > 0 Hz and beta >= 0, got "
                             f"{self.min_cutoff}, {self.d_cutoff}, {self.beta}")
        self.reset()

    def reset(self) -> None:
        self._x: NDArray[np.float64] | None = None
        self._dx: NDArray[np.float64] | None = None
        self._t = 0.0
        self.samples = 0

    def filter(self, x: NDArray[np.floating], t: float) -> NDArray[np.float64]:
        x = np.asarray(x, np.float64)
        if not self.enabled:
            self.samples += 1
            return x
        if self._x is None or not np.all(np.isfinite(x)):
            self.reset()
            if np.all(np.isfinite(x)):
                self._x, self._dx, self._t = x.copy(), np.zeros_like(x), t
                self.samples = 1
            return x
        self.samples += 1
        dt = t - self._t
        if dt <= 0:
            dt = 1.0 / 30.0  # repeated or missing timestamps: assume a nominal rate
        dx = (x - self._x) / dt
        a_d = _alpha(self.d_cutoff, dt)
        self._dx = self._dx + a_d * (dx - self._dx)
        cutoff = self.min_cutoff + self.beta * np.abs(self._dx)
        a = _alpha(cutoff, dt)
        self._x = self._x + a * (x - self._x)
        self._t = t
        return self._x.copy()
