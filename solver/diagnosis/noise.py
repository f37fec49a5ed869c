"""Noise levels of the measured channels, from the data itself.

On a quasi-static recording the model error is smooth in time and the noise is not, so
the robust (median) second difference of measured - model gives the noise whatever the
model gets wrong.  Gaps (`nan`) are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..recording import Recording

if TYPE_CHECKING:
    from ..identify import Channels

#: smallest tension error (N) the fit trusts: the tension change of the path change
#: that moves the tip by about 0.1 mm (k·Δl ≈ 22.5e3 N/m · 4 µm).
TENSION_MODEL_FLOOR = 0.1
#: smallest position noise (m) assumed
POSITION_FLOOR = 1e-7


@dataclass(frozen=True)
class Noise:
    """Noise standard deviation per coordinate: tip (m), markers (m), tensions (N)."""

    tip: float
    markers: float | None
    tensions: float | None

    @property
    def tip_floor(self) -> float:
        """Expected mean 3-D tip error of pure noise, σ·2·√(2/π) (m)."""
        return self.tip * 2 * np.sqrt(2 / np.pi)


def robust_sigma(residual: np.ndarray) -> float:
    """σ of white noise on a slowly varying signal: median |Δ²r| / (0.6745·√6) (axis 0),
    second differences touching a gap (`nan`) left out."""
    d2 = np.diff(residual, n=2, axis=0).ravel()
    d2 = d2[np.isfinite(d2)]
    return float(np.median(np.abs(d2)) / (0.6745 * np.sqrt(6.0))) if d2.size else 0.0


def estimate_noise(data: Recording, pred: Channels, use_markers: bool, use_tensions: bool) -> Noise:
    """Noise levels from the data: robust second differences of measured - predicted.

    Tensions are floored at `TENSION_MODEL_FLOOR`: a load cell resolves path lengths
    far finer than any model of the friction along a cable is right, and without the
    floor the tension channel alone would decide every fit.
    """
    tip = max(robust_sigma(data.tip - pred.tip), POSITION_FLOOR)
    mk = None
    if use_markers:
        mk = max(robust_sigma((data.markers - pred.markers).reshape(len(data), -1)), POSITION_FLOOR)
    tn = max(robust_sigma(data.T - pred.tensions), TENSION_MODEL_FLOOR) if use_tensions else None
    return Noise(tip, mk, tn)
