"""Robust statistics shared by the diagnosis and the live health."""

from __future__ import annotations

import numpy as np


def robust_sigma(residual: np.ndarray) -> float:
    """σ of white noise on a slowly varying signal: median |Δ²r| / (0.6745·√6) (axis 0),
    second differences touching a gap (`nan`) left out."""
    d2 = np.diff(residual, n=2, axis=0).ravel()
    d2 = d2[np.isfinite(d2)]
    return float(np.median(np.abs(d2)) / (0.6745 * np.sqrt(6.0))) if d2.size else 0.0
