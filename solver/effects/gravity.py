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

from ..params import RobotParams
from .base import Candidate, Change, Effect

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

    def candidates(self) -> tuple[Candidate, ...]:
        def realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
            change.add("force_bias", -v[:3])  # the tip weight is a tip force: F_read - b
            if np.any(v[3:]):
                change.robot.update(gravity=tuple(v[3:]), segment_mass=1.0, tip_mass=0.0)

        def physical(v: np.ndarray, p: RobotParams, change: Change) -> None:
            g = gravity_from_weights(v)
            change.robot.update(gravity=tuple(g["gravity"]), tip_mass=g["tip_mass"],
                                segment_mass=g["segment_mass"])

        def report(v: np.ndarray, s: np.ndarray) -> dict[str, object]:
            return gravity_from_weights(v) | {"weights_std": s.tolist()}

        return (Candidate("gravity", self.name,
                          ("w_tip_x", "w_tip_y", "w_tip_z", "w_seg_x", "w_seg_y", "w_seg_z"),
                          (1e-4,) * 6, (-np.inf,) * 6, "segment and tip masses under gravity",
                          realise, report=report, physical=physical, dof=4),)


GRAVITY = Gravity()
