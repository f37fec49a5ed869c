"""Noise levels of the measured channels, from the data itself.

On a quasi-static recording the model error is smooth in time and the noise is not, so
the robust (median) second difference of measured - model gives the noise whatever the
model gets wrong.  Gaps (`nan`) are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from ..effects import Effects
from ..params import RobotParams
from ..recording import Recording
from ..robust import robust_sigma
from ..sqp import Estimator
from .registration import map_points
from .replay import Channels, inputs_at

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


#: samples per window of `served_accuracy` (the live detector reacts to tens of samples)
ACCURACY_WINDOW = 25
#: margin of `served_accuracy` over the worst window
ACCURACY_MARGIN = 1.2
#: a window's mean square counts as misfit when noise alone reaches it with less than this chance
ACCURACY_LEVEL = 1e-3


def served_accuracy(
    data: Recording, params: RobotParams, effects: Effects, nu: np.ndarray, noise: Noise,
    window: int = ACCURACY_WINDOW, margin: float = ACCURACY_MARGIN,
) -> tuple[float, float | None]:
    """(tip, markers) m: the noise levels a fitted model file should state
    (`[measurement.noise]`), so that the live health watches for a change from what the
    fitted model achieves rather than from the tracker's noise.

    The model runs as the service runs it: the real-time `Estimator` ticks the recorded
    inputs (delayed by the model's τ, as the health pairs them) in order, twice (the
    second pass from the first's state, as a robot runs on); per channel, the worst RMS
    per coordinate of measured - estimate (in the tracker frame ν) over `window`
    consecutive samples, times `margin`, when noise alone would reach that window's mean
    square with a chance below `ACCURACY_LEVEL` (σ²·χ²_d/d, d the coordinates in the window),
    else the tracker's noise `noise`.  Where the fitted model captures the change exactly
    that is the tracker's noise; where the library's law is simpler than the robot's
    (friction) it is more, and the misfit is not white: it comes back in the same phase of
    every sweep, so the worst window, not the mean, is what the detector must accept.
    """
    L, F = inputs_at(data, np.arange(len(data)), effects.time_delay)
    est = Estimator(params, effects)
    for _ in range(2):
        ticks = [est.update(L[k], F[k]) for k in range(len(data))]

    def worst(measured: np.ndarray, estimated: np.ndarray, floor: float) -> float:
        r = (measured - map_points(estimated, nu)).reshape(len(data), -1)
        seen = np.isfinite(r).any(axis=1)
        ms = np.nanmean(r[seen] ** 2, axis=1)
        if not ms.size:
            return floor
        width = min(window, ms.size)
        means = np.convolve(ms, np.ones(width) / width, mode="valid")
        dof = width * r.shape[1]
        if means.max() <= floor**2 * chi2.ppf(1.0 - ACCURACY_LEVEL, dof) / dof:
            return floor  # within what the tracker's noise does
        return max(floor, margin * float(np.sqrt(means.max())))

    tip = worst(data.tip, np.array([e.tip for e in ticks]), noise.tip)
    markers = None
    if noise.markers is not None and data.markers is not None:
        markers = worst(data.markers, np.array([e.markers for e in ticks]), noise.markers)
    return tip, markers
