"""Outlying measurements: samples that jump away from their neighbours, not the model.

On a quasi-static recording the model error (measured - model) changes smoothly or in
steps with the inputs; noise is white.  A sample whose residual departs from the median
of its neighbours' (a Hampel filter, k-h .. k+h without k) by more than `threshold` times
the noise (or the neighbours' own spread, where the model error changes fast), and by
more than 1.5 times the model's own motion between neighbouring
samples (so a measurement lag at a load step is not mistaken for an outlier), is an
outlier.  It is then treated as a gap: no noise estimate, fit, held-out figure or plot
uses it.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

#: Hampel half-window (samples on each side)
HALF_WINDOW = 3
#: deviation from the neighbours' median, in noise standard deviations per coordinate,
#: above which a 3-D point is an outlier (pure noise exceeds it with probability ~1e-6)
THRESHOLD = 6.0


def _neighbours(r: np.ndarray, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Median over k-h .. k+h except k of every sample of r (N, ..., 3), and the spread of
    the neighbours about it (1.4826·median of their distances to it), nan ignored."""
    pad = np.full((h, *r.shape[1:]), np.nan)
    win = sliding_window_view(np.concatenate([pad, r, pad]), 2 * h + 1, axis=0).copy()
    win[..., h] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-gap window gives nan
        med = np.nanmedian(win, axis=-1)
        spread = 1.4826 * np.nanmedian(np.linalg.norm(win - med[..., None], axis=-2), axis=-1)
    return med, spread


def point_outliers(
    measured: np.ndarray, model: np.ndarray, sigma: float,
    threshold: float = THRESHOLD, half_window: int = HALF_WINDOW,
) -> np.ndarray:
    """Outlying points of a measured point channel (N, ..., 3) against a model (same shape):
    True where the residual leaves its neighbours' median by more than threshold × the
    larger of σ and the neighbours' own spread, and by more than 1.5× the model's motion
    to the neighbouring samples; gaps are never outliers."""
    r = measured - model
    med, spread = _neighbours(r, half_window)
    dev = np.linalg.norm(r - med, axis=-1)
    sigma = np.maximum(sigma, np.nan_to_num(spread))
    step = np.linalg.norm(np.diff(model, axis=0), axis=-1)
    zero = np.zeros((1, *step.shape[1:]))
    motion = np.maximum(np.concatenate([zero, step]), np.concatenate([step, zero]))
    with np.errstate(invalid="ignore"):
        out = (dev > threshold * sigma) & (dev > 1.5 * motion)
    return out & np.isfinite(dev)
