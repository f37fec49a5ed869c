"""The joint stops: which joints rest on them, and the moment residual that allows for them.

A joint at its limit ±θ_max is held there by the stop when its moment M_i pushes into it,
so that moment is not out of balance: the equilibrium condition is M_i = 0 for the free
joints and M_i·sign(θ_i) >= 0 for the held ones.
"""

from __future__ import annotations

import numpy as np

#: a joint closer than this to its limit counts as resting on it (rad).
LIMIT_SLACK = 1e-9


def moment_residual(moments: np.ndarray, theta: np.ndarray, limit: float) -> float:
    """max |M_i| over joints (N·m), where a moment pushing a joint into its stop counts as zero."""
    if np.abs(theta).max() < limit - LIMIT_SLACK:
        return float(np.abs(moments).max())
    at_upper = theta >= limit - LIMIT_SLACK
    at_lower = theta <= -limit + LIMIT_SLACK
    m = np.where(at_upper, np.minimum(moments, 0.0), moments)
    m = np.where(at_lower, np.maximum(m, 0.0), m)
    return float(np.max(np.abs(m)))


def joints_on_stops(moments: np.ndarray, theta: np.ndarray, limit: float) -> np.ndarray:
    """Mask of the joints resting on a stop with their moment pushing into it."""
    upper = (theta >= limit - LIMIT_SLACK) & (moments > 0)
    return upper | ((theta <= -limit + LIMIT_SLACK) & (moments < 0))
