"""What a simulated robot's tracker sees: the true robot (`solver.generate.TrueRobot`,
hidden effects and all) along a trajectory, optionally with its effects switched on only
from a time on (friction appearing mid-run), plus seeded tracker noise.

`hrm sim --measure` publishes these tip and marker positions on `sensor/markers` with
each command, for the live health monitor; tests use `measured_cycle` directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.generate import TrueRobot, truth_from_effects
from solver.measurement import IDENTITY, Registration
from solver.params import RobotParams


@dataclass(frozen=True)
class Measured:
    """Tracker readings along a trajectory: tip (N,3) and markers (N,n,3), m, tracker frame."""

    tip: np.ndarray
    markers: np.ndarray


def measured_run(p: RobotParams, L: np.ndarray, F: np.ndarray, effects: dict[str, object],
                 on_from: int = 0, noise: float = 5e-5, seed: int = 0,
                 registration: Registration = IDENTITY,
                 theta0: np.ndarray | None = None) -> tuple[Measured, np.ndarray]:
    """The true robot's tip and markers for commands L (N,4) m and forces F (N,3) N: the
    nominal robot before sample `on_from`, the one with `effects` (SPEC §7 names, as
    `hrm generate`) from it on; Gaussian noise of std `noise` (m) per coordinate, then
    seen through `registration`.  Returns the readings and the final joint angles."""
    nominal = TrueRobot(p, truth_from_effects({}))
    effected = TrueRobot(p, truth_from_effects(effects)) if effects else nominal
    n = p.n_joints
    theta = np.zeros(n) if theta0 is None else theta0.copy()
    tip, markers = np.empty((len(L), 3)), np.empty((len(L), n, 3))
    for k in range(len(L)):
        robot = effected if k >= on_from else nominal
        theta, _, fk = robot.step(theta, L[k], F[k])
        tip[k], markers[k] = fk.tip, fk.markers
    rng = np.random.default_rng(seed)
    tip = registration.to_tracker(tip + rng.normal(0.0, noise, tip.shape))
    markers = registration.to_tracker(markers + rng.normal(0.0, noise, markers.shape))
    return Measured(tip, markers), theta
