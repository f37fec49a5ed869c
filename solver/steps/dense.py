"""The reference step: the dense H (n×n) on OSQP, O(n³) per factorisation.

The structured and lifted steps are checked against it (`tests/test_sqp.py`); it is the
default when numba is off, as the structured step's factorisations are compiled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg.lapack import dpotrf

from ..statics import diagonal
from ..structured import Hessian, Stiffness
from .base import StepResult, continuing, held_diagonal, hessian_floor, off_stops
from .osqp_native import USABLE, last_iterate, native

#: OSQP settings of the dense QP: tight tolerances (it is the reference), no scaling, fixed ρ
OSQP_SETTINGS = dict(
    verbose=False, warm_starting=True, polishing=False, eps_abs=1e-12, eps_rel=1e-7,
    max_iter=400, check_termination=5, adaptive_rho=False, rho=1.0, scaling=0,
)


@dataclass(frozen=True)
class DenseHessian(Hessian):
    """A Hessian kept as its dense matrix (the reference step's): the generators X = I,
    Y = H (H_ab = X_a·Y_b), with `dense()` and `matvec` by the matrix itself."""

    matrix: np.ndarray | None = None

    @staticmethod
    def of(H: np.ndarray) -> DenseHessian:
        """The symmetric matrix H (n,n) as a Hessian."""
        return DenseHessian(np.diag(H).copy(), np.eye(H.shape[0]), H, matrix=H)

    def dense(self) -> np.ndarray:
        return self.matrix

    def matvec(self, x: np.ndarray) -> np.ndarray:
        return self.matrix @ x


class DenseStep:
    """The reference step: the dense H (n×n) on OSQP (dense upper-triangular P, A = I), set
    up once and afterwards only updated and warm-started; O(n³) per factorisation."""

    def __init__(self, n: int) -> None:
        P = sp.csc_matrix(np.triu(np.ones((n, n))))
        # flat indices into H of P's values in CSC order (row P.indices, column by indptr)
        self._entries = P.indices + n * np.repeat(np.arange(n), np.diff(P.indptr))
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(n), sp.identity(n, format="csc"), -np.ones(n), np.ones(n),
                          **OSQP_SETTINGS)
        self._native = native(self.solver)
        #: dense factorisations so far, count[0]: the Cholesky test of H, OSQP's KKT
        #: factorisation per QP, a shift's eigendecomposition, the Newton solves
        self.factorisations = np.zeros(1, dtype=np.int64)
        self._last: tuple[DenseHessian, np.ndarray] | None = None  # the last QP's H and held joints

    @staticmethod
    def hessian(K: Stiffness, held: np.ndarray) -> tuple[DenseHessian, bool]:
        """As `StructuredStep.hessian`, dense: H = -sym(K), the held joints decoupled, shifted
        to the floor when a Cholesky factorisation of H - floor·I fails."""
        Kd = K.dense()
        H = -0.5 * (Kd + Kd.T)
        floor = hessian_floor(diagonal(H))
        if held.any():
            value = held_diagonal(diagonal(H), held, floor)
            H[held, :] = 0.0
            H[:, held] = 0.0
            H[held, held] = value
        trial = H.copy()
        diagonal(trial)[:] -= floor
        shifted = dpotrf(trial, overwrite_a=1, clean=0)[1] != 0  # no Cholesky of H - floor·I
        if shifted:
            diagonal(H)[:] += floor - np.linalg.eigvalsh(H)[0]
        return DenseHessian.of(H), shifted

    def newton_step(self, H: Hessian, M: np.ndarray, held: np.ndarray) -> np.ndarray:
        """As `StructuredStep.newton_step`, dense."""
        self.factorisations[0] += 1
        free = ~held
        out = np.zeros_like(M)
        out[free] = np.linalg.solve(H.dense()[np.ix_(free, free)], M[free])
        return out

    def last_factor(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """As `StructuredStep.last_factor`, dense (a solve per call)."""
        if self._last is None:
            return None
        H, held = self._last
        return lambda b: self.newton_step(H, b, held)

    def solve(
        self, K: Stiffness, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray
    ) -> StepResult | None:
        """As `StructuredStep.solve`, the iterations being OSQP's ADMM iterations."""
        H, shifted = self.hessian(K, held)
        self.factorisations[0] += 3 if shifted else 2
        self._last = (H, held.copy())
        Hd = H.matrix
        scale = max(float(Hd.trace()) / Hd.shape[0], 1e-12)
        self._native.update_data_mat(P_x=Hd.take(self._entries) / scale, P_i=None, A_x=None, A_i=None)
        self._native.update_data_vec(q=-M / scale, l=lo, u=hi)
        self._native.solve()
        if self._native.info.status_val not in USABLE:
            return None
        x = self._native.solution.x
        if not np.isfinite(x).all():
            return None
        x = np.minimum(np.maximum(x, lo), hi)
        return StepResult(x, H, float(x @ Hd @ x), shifted, int(self._native.info.iter))

    def warm_start(self) -> tuple[np.ndarray, np.ndarray]:
        """OSQP's last iterate (x, y)."""
        return last_iterate(self.solver)

    def resume(self, start: tuple[np.ndarray, np.ndarray]) -> None:
        """Warm-start OSQP from `start`."""
        self.solver.warm_start(x=start[0], y=start[1])

    @staticmethod
    def unstable_direction(K: Stiffness, theta: np.ndarray, limit: float) -> np.ndarray | None:
        """See `base.unstable_direction`, by a dense eigendecomposition."""
        free = off_stops(theta, limit)
        if not free.any():
            return None
        Kd = K.dense()
        H = -0.5 * (Kd + Kd.T)[np.ix_(free, free)]
        try:
            np.linalg.cholesky(H)
            return None
        except np.linalg.LinAlgError:
            vec = np.linalg.eigh(H)[1]
        v = np.zeros_like(theta)
        v[free] = vec[:, 0]
        return continuing(v, theta)
