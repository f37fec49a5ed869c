"""Shared by the statics and effect-unit tests: random inputs around a configuration, and the
central differences their derivatives are checked against."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from solver.cables import cable_lengths
from solver.params import RobotParams

#: central-difference step (rad)
H = 1e-6


def inputs_near(p: RobotParams, theta: np.ndarray, rng: np.random.Generator,
                slack: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(θ, L, F): the cable lengths of θ plus 50 µm noise (m), cable 1 slack by 1 mm (far more
    than T_pre/k) if `slack`, and a random tip force of 0.5 N spread (N)."""
    L = cable_lengths(p, theta) + rng.normal(0, 5e-5, 4)
    if slack:
        L[1] += 1e-3
    return theta, L, rng.normal(0, 0.5, 3)


def fd_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, h: float = H) -> np.ndarray:
    """∂fun/∂x (m, n) by central differences of step h."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.column_stack(cols)
