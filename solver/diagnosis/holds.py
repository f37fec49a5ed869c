"""The holds of a recording: samples whose inputs have stood still long enough that a
measurement lag predicts no error there, and the test a time delay must pass on them."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..recording import Recording

if TYPE_CHECKING:
    from .fit import Fit
    from .problem import FitProblem

#: a held command whose residual RMS stays above this (× noise) contradicts a time delay
HOLD_RMS = 2.0
#: fewest held samples that can judge a delay
MIN_HOLDS = 10
#: input changes smaller than these count as held: commands (m), forces (N)
HELD_L, HELD_F = 1e-7, 1e-3


def held_samples(data: Recording, idx: np.ndarray, delay: float) -> np.ndarray:
    """(len(idx),) True where every input has been constant for at least 2τ + one sample
    interval: a measurement lag τ predicts no error there."""
    dL = np.abs(np.diff(data.L, axis=0)).max(axis=1) > HELD_L
    dF = np.abs(np.diff(data.F, axis=0)).max(axis=1) > HELD_F
    change = np.r_[True, dL | dF]
    last = np.maximum.accumulate(np.where(change, np.arange(len(data)), 0))
    dt = float(np.median(np.diff(data.t))) if len(data) > 1 else 0.0
    return (data.t[idx] - data.t[last[idx]]) >= 2 * delay + dt


def hold_rms(f: Fit, holds: np.ndarray) -> float | None:
    """RMS of the normalised residuals of fit `f` on held samples (None: too few)."""
    if holds.sum() < MIN_HOLDS or f.residual is None:
        return None
    r = f.residual[holds]
    n = np.count_nonzero(r)
    return float(np.sqrt(np.sum(r**2) / max(n, 1)))


def delay_contradicted(tau: float, f: Fit, problem: FitProblem) -> str | None:
    """Why fit `f` with a time delay τ (s) contradicts the holds of its samples, or None."""
    rms = hold_rms(f, held_samples(problem.recording, problem.samples, tau))
    if rms is not None and rms > HOLD_RMS:
        return (f"a delay of {tau * 1e3:.1f} ms predicts no error once a command is held, but the "
                f"held samples keep {rms:.1f}× the noise")
    return None
