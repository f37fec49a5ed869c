"""The step QP in O(n): H in generator form and an LDLᵀ active-set solve (the default).

H = -sym(K) is symmetric semiseparable (`structured.Hessian`); its convexification is
tested and, when needed, shifted by LDLᵀ inertia, and `structured.box_qp` solves the box
QP by a primal active-set method, every round of which is one O(n r²) factorisation.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..structured import Factor, Hessian, NotDefinite, Stiffness, box_qp, warm_up
from .base import StepResult, convexified_hessian, decoupled_hessian, shifted_to_floor, unstable_direction


def held_sides(held: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """`box_qp`'s start: -1 / +1 for the joints `held` at their lower / upper stop, 0 free."""
    side = np.zeros(held.shape[0], dtype=np.int8)
    if held.any():
        side[held] = np.where(hi[held] <= 0.0, 1, -1)
    return side


class StructuredStep:
    """The step QP in O(n): H = -sym(K) in generator form (`structured.Hessian`), its
    convexification by LDLᵀ inertia, and `structured.box_qp`'s active-set solve, every
    round of which is one O(n r²) factorisation."""

    #: active-set rounds per QP at most (each one factorisation); a QP cut short still
    #: returns a feasible descent step, which the energy test then judges
    MAX_ROUNDS = 24

    def __init__(self, n: int) -> None:
        self.n = n
        self._factor: Factor | None = None  # the last QP's last factorisation
        #: LDLᵀ factorisations of H so far, count[0]: the QPs' active-set rounds, the tests
        #: of H that failed, the inertia bisections of a shift or a saddle test
        self.factorisations = np.zeros(1, dtype=np.int64)
        warm_up()

    def hessian(self, K: Stiffness, held: np.ndarray) -> tuple[Hessian, bool]:
        """The convexified QP Hessian of K (`convexified_hessian`) and whether it was shifted."""
        return convexified_hessian(K.hessian(), held, self.factorisations)

    def solve(
        self, K: Stiffness, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray
    ) -> StepResult | None:
        """The QP of K, M on [lo, hi] with the joints `held` by their stops fixed; None on a
        numerical failure.  The QP's first factorisation is the test of H (`box_qp`'s floor:
        every LDLᵀ pivot above the floor, `base.hessian_floor`); only when it fails is H
        shifted (`shifted_to_floor`) and the QP solved again."""
        H, floor = decoupled_hessian(K.hessian(), held)
        shifted = False
        try:
            try:
                step, rounds, _, factor = box_qp(H, M, lo, hi, held_sides(held, hi), self.MAX_ROUNDS,
                                                 floor)
            except NotDefinite:
                self.factorisations[0] += 1
                H, shifted = shifted_to_floor(H, floor, self.factorisations), True
                step, rounds, _, factor = box_qp(H, M, lo, hi, held_sides(held, hi), self.MAX_ROUNDS)
        except np.linalg.LinAlgError:
            return None
        self.factorisations[0] += rounds
        if not np.isfinite(step).all():
            return None
        self._factor = factor
        return StepResult(step, H, float(step @ H.matvec(step)), shifted, rounds)

    def last_factor(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """b ↦ H⁻¹b by the last QP's last factorisation (on the joints free there), detached
        from the workspace its H came from: what the next tick's predictor solves with."""
        return None if self._factor is None else self._factor.detached().solve

    def newton_step(self, H: Hessian, M: np.ndarray, held: np.ndarray) -> np.ndarray:
        """H⁻¹M on the joints off their stops (zero on the `held` ones), O(n); with the last
        QP's H, by its last factorisation (on the joints free there)."""
        if self._factor is not None and self._factor.H is H:
            return self._factor.solve(M)
        self.factorisations[0] += 1
        return H.solve(M, ~held)

    def unstable_direction(self, K: Stiffness, theta: np.ndarray, limit: float) -> np.ndarray | None:
        """`base.unstable_direction`, its factorisations counted."""
        return unstable_direction(K, theta, limit, self.factorisations)

    def warm_start(self) -> None:
        """None: every QP starts from δ = 0 with the held joints on their stops."""
        return None

    def resume(self, start: None) -> None:
        """Nothing to resume (`warm_start`)."""
