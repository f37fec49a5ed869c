"""What a step QP solver is, and the convexification of its Hessian that all of them share.

Each SQP iteration solves the step QP

    min_δ  ½ δᵀ H δ - Mᵀ δ     s.t.  lo <= δ <= hi

with H = -½(K + Kᵀ) (the Hessian of the potential energy U) for the stiffness K = ∂M/∂θ,
the joints held by their stops decoupled and H shifted to be positive definite, so that
every step descends U.  A `Step` solves it (`solve`, a `StepResult`), solves Newton steps
with the last QP's factorisation (`newton_step`, `last_factor`: the tip test, the chord
steps and the next tick's predictor), and finds the way off a saddle (`unstable_direction`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..stops import LIMIT_SLACK
from ..structured import Hessian, Stiffness

#: H's smallest eigenvalue must reach this fraction of its mean diagonal (the QP's floor).
FLOOR_FRACTION = 1e-6
#: the mean diagonal taken when it is smaller than this (N·m/rad), so the floor stays positive.
SMALLEST_MEAN_DIAGONAL = 1e-9


@dataclass(frozen=True)
class StepResult:
    """A solved step QP: the step δ (n,) rad, the convexified H it minimised, its curvature
    δᵀHδ (N·m), whether H needed a shift to be positive definite, and the QP's iterations
    (active-set rounds, or ADMM iterations on OSQP)."""

    step: np.ndarray
    hessian: Hessian
    curvature: float
    shifted: bool
    iterations: int


class Step(Protocol):
    """A step QP solver with its workspace (set up once per robot, reused every tick)."""

    #: factorisations of H so far, count[0] (`Estimate.factorisations` differences it)
    factorisations: np.ndarray

    def hessian(self, K: Stiffness, held: np.ndarray) -> tuple[Hessian, bool]:
        """The convexified QP Hessian of K with the `held` joints decoupled, and whether it
        was shifted."""

    def solve(self, K: Stiffness, M: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              held: np.ndarray) -> StepResult | None:
        """The step QP of K, M on [lo, hi] with the `held` joints fixed; None on a numerical
        failure."""

    def newton_step(self, H: Hessian, M: np.ndarray, held: np.ndarray) -> np.ndarray:
        """H⁻¹M on the joints off their stops (zero on the `held` ones), by the last QP's
        factorisation when H is its Hessian."""

    def last_factor(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """b ↦ H⁻¹b by the last QP's factorisation, independent of the workspace (what the
        next tick's predictor solves with); None before the first QP."""

    def unstable_direction(self, K: Stiffness, theta: np.ndarray, limit: float) -> np.ndarray | None:
        """The direction of steepest energy descent at an equilibrium that is not a minimum of
        U, or None when it is stable (`unstable_direction`)."""

    def warm_start(self) -> Any:
        """What the next QP starts from (OSQP's last iterate x, y; None for a step without
        one), an independent copy, for `resume`."""

    def resume(self, start: Any) -> None:
        """Start the next QP from `start` (a `warm_start` of this step).  OSQP takes x and y
        and sets its z = A x: ADMM may take other iterations than from its own z, to the
        same step where the step is the direct solve on the active set (the lifted step)."""


def hessian_floor(diagonal: np.ndarray) -> float:
    """The floor H's smallest eigenvalue must reach: `FLOOR_FRACTION` of the mean of its
    `diagonal` (N·m/rad)."""
    return FLOOR_FRACTION * max(float(diagonal.sum()) / diagonal.shape[0], SMALLEST_MEAN_DIAGONAL)


def held_diagonal(diagonal: np.ndarray, held: np.ndarray, floor: float) -> float:
    """The diagonal given to the joints `held` by their stops once decoupled: the mean of the
    free joints' (at least `floor`), so the decoupled H keeps its scale."""
    return max(float(diagonal[~held].sum()) / max(1, int((~held).sum())), floor)


def decoupled_hessian(H: Hessian, held: np.ndarray) -> tuple[Hessian, float]:
    """H = -sym(K) with the joints `held` by their stops decoupled (their step is zero, so
    only the free block shapes the step), and its floor (`hessian_floor`)."""
    floor = hessian_floor(H.d)
    if held.any():
        H = H.decoupled(held, held_diagonal(H.d, held, floor))
    return H, floor


def shifted_to_floor(H: Hessian, floor: float, count: np.ndarray | None = None) -> Hessian:
    """H plus the multiple of I that lifts its smallest eigenvalue (bracketed by the LDLᵀ
    inertia, `Hessian.lowest_eigenvalue_below`, its factorisations added to count[0]) to at
    least `floor`."""
    return H.shifted(floor - H.lowest_eigenvalue_below(count=count))


def convexified_hessian(
    H: Hessian, held: np.ndarray, count: np.ndarray | None = None
) -> tuple[Hessian, bool]:
    """The QP Hessian from H = -sym(K): `decoupled_hessian`, then `shifted_to_floor` unless
    it is safely positive definite already; also whether that shift was needed."""
    H, floor = decoupled_hessian(H, held)
    if count is not None:
        count[0] += 1
    if H.is_positive_definite(floor):
        return H, False
    return shifted_to_floor(H, floor, count), True


def continuing(v: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Of the two equivalent ways ±v off a saddle, the one that continues the current bend
    (or bends +)."""
    return -v if (v @ theta < 0 or (v @ theta == 0 and v[np.argmax(np.abs(v))] < 0)) else v


def off_stops(theta: np.ndarray, limit: float) -> np.ndarray:
    """Mask of the joints away from their stops (where a saddle's unstable mode may move)."""
    return np.abs(theta) < limit - LIMIT_SLACK


def unstable_direction(
    K: Stiffness, theta: np.ndarray, limit: float, count: np.ndarray | None = None
) -> np.ndarray | None:
    """The direction of steepest energy descent at an equilibrium that is not a minimum of U
    (eigenvector of -sym(K)'s most negative eigenvalue over the joints off their stops, by
    `structured.Hessian.lowest_eigenpair`, its factorisations added to count[0]), or None
    when the equilibrium is stable."""
    pair = K.hessian().lowest_eigenpair(off_stops(theta, limit), count)
    return None if pair is None else continuing(pair[1], theta)
