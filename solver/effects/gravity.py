"""Gravity (SPEC §7 `gravity`): segment and tip masses in an unknown direction.

The statics of gravity is the robot's own (SPEC §1 `gravity`, `segment_mass`,
`tip_mass`, in `statics.gravity_loads`).  The fit does not know the direction, so it fits
the two weights linearly, w_tip and w_seg (N, base frame): the segment weight as
gravity = w_seg on a unit segment mass, the tip weight as a tip force (a negative force
bias).  The served model has the direction of the total weight, |g| = G0, and the masses
as the weights' projections on it (`gravity_from_weights`).
"""

from __future__ import annotations

import numpy as np

from .base import Effect

#: standard gravity (m/s²): the magnitude of the unknown gravity vector.
G0 = 9.81


def gravity_from_weights(values: np.ndarray) -> dict[str, object]:
    """SPEC §7 gravity parameters from fitted weights (w_tip, w_seg) (N): the direction of
    the total weight, |g| = G0, and the masses (kg) as projections on it."""
    w_tip, w_seg = values[:3], values[3:6]
    total = w_tip + w_seg
    norm = float(np.linalg.norm(total))
    u = total / norm if norm > 0 else np.array([0.0, 0.0, -1.0])
    return {
        "gravity": (G0 * u).tolist(),
        "tip_mass": max(float(w_tip @ u), 0.0) / G0,
        "segment_mass": max(float(w_seg @ u), 0.0) / G0,
    }


class Gravity(Effect):
    """Masses under gravity, direction unknown."""

    name = "gravity"


GRAVITY = Gravity()
