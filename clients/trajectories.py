"""Named command trajectories shared by the simulator, the demo and the benchmarks.

A trajectory maps time to a kinematic bending command (Θ_x, Θ_y) in rad and a tip
force (N, base frame); `command_at` turns it into cable commands L (m).
"""

from __future__ import annotations

import numpy as np

from solver import RobotParams, cable_lengths, kinematic_angles

G = 9.81  # m/s^2, for loads given in grams


def sweep_and_load(t: np.ndarray, period: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 0 -> 90° -> 0 pan sweep with a 30° tilt component while a 0 -> 100 g load ramps in +y.

    Returns Θ_x, Θ_y (rad) and F (N, (len(t), 3)); smooth (cosine) in time, `period` in s.
    """
    s = 0.5 - 0.5 * np.cos(2 * np.pi * np.asarray(t) / period)
    F = np.zeros((len(s), 3))
    F[:, 1] = 0.1 * G * s
    return np.deg2rad(90) * s, np.deg2rad(30) * s, F


def command_at(p: RobotParams, bend_x: float, bend_y: float) -> np.ndarray:
    """Kinematic cable command L_j = l_j(θ_kin(Θ_x, Θ_y)) (m)."""
    return cable_lengths(p, kinematic_angles(p, bend_x, bend_y))
