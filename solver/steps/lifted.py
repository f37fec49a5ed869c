"""The step QP on OSQP in O(n): a lifted sparse QP with auxiliary variables.

The step's Hessian H = -sym(K) is symmetric semiseparable (`structured.Hessian`), so dense
it has n² entries and OSQP's factorisation of it costs O(n³) (`steps.dense.DenseStep`).  OSQP needs
P positive semidefinite, so the lifting is of a factor of H, not of H: the convexified H =
L D Lᵀ with L unit lower triangular, L_ba = Y_b·W_a (b > a), from one O(n r²) scan
(`structured.Hessian.factorised`).  With z = Lᵀδ the objective is ½ zᵀDz - Mᵀδ, and

    z_a = δ_a + W_a·s_a,    s_a = Σ_{b>a} Y_b δ_b = s_{a+1} + Y_{a+1} δ_{a+1},   s_{n-1} = 0,

so with the auxiliary r-vectors s_a (the suffix sums) every constraint row couples a joint
only with its neighbour:

    variables  x = (δ ∈ Rⁿ, z ∈ Rⁿ, s ∈ R^{(n-1) r}),   P = diag(0, D, 0) (PSD),
    rows       z_a - δ_a - W_a·s_a = 0                          (n rows, r + 2 entries)
               s_a - s_{a+1} - Y_{a+1} δ_{a+1} = 0               ((n-1) r rows, <= 3 entries)
               lo_a <= δ_a <= hi_a                               (n rows, 1 entry).

P and A have O(n r) nonzeros, and the KKT matrix of OSQP's linear system is banded in the
joint order (every row and column of joint a touches joints a and a + 1 only), so its
banded LDLᵀ has O(n r²) entries (OSQP orders it by AMD; its cost per ADMM iteration grows
linearly in n, `hrm bench solver --step lifted`).  The sparsity pattern depends only on n
and r, so OSQP is set up once per pattern (the symbolic factorisation), afterwards only
updated (P's D, A's W and Y, q, l, u) and warm-started from the last QP.  ADMM finds the
active set of the box; the step is then the direct solve on that active set,
H[free, free] δ_free = (M - H δ_fixed)_free, by an O(n r²) LDLᵀ of H[free, free] (the
lifting's own when no bound is active): exact to round-off, not to ADMM's tolerance, and
checked against the KKT conditions; only when the check fails does OSQP polish (its own
direct solve of the reduced KKT system, which factorises it anew each time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from ..structured import Factor, Hessian, Stiffness
from .base import StepResult, decoupled_hessian, shifted_to_floor
from .osqp_native import USABLE, last_iterate, native
from .structured import StructuredStep

#: OSQP settings: ADMM (ρ = `admm_rho` on the unit-scaled objective; no Ruiz scaling,
#: which undid the column scaling of `lifted_values`; no adaptive ρ: each change of ρ is
#: a numeric refactorisation, and it tripled the iterations at n = 500) to a tolerance
#: that finds the active set (1e-5/1e-3, tested every 2nd iteration: half the iterations
#: of 1e-7/1e-5 and no more fallbacks on the sweeps of `hrm bench solver`); polishing (a
#: new KKT factorisation every time: 5-10x the ADMM iterations of a tick) only when the
#: direct solve on that active set fails (`active_set_step`)
OSQP_SETTINGS = dict(
    verbose=False, warm_starting=True, polishing=False, polish_refine_iter=5,
    eps_abs=1e-5, eps_rel=1e-3, max_iter=400, check_termination=2, adaptive_rho=False,
    scaling=0,
)


def admm_rho(n: int) -> float:
    """ADMM's ρ for n joints: 1 up to n = 50, then n/50.  H's stiffest modes (the cables'
    stretch) grow with n; measured ADMM iterations per tick on the 0.2 s sweep of `hrm bench
    solver`: n = 500, ρ = 1/3/10: 16/10/8; n = 1000, ρ = 1/3/10/30: 98/55/28/21; n <= 200
    the same for ρ = 1 and 3, and on the QPs of `tests/test_lifted.py` ρ = 1 was best."""
    return max(1.0, n / 50.0)


#: the equality rows' weight (`lifted_values`): 1 let ADMM drift off them, 100 slowed
#: the box's convergence
EQ_SCALE = 10.0


@dataclass(frozen=True)
class LiftedPattern:
    """The lifted QP's sparsity for n joints and r generators: P (upper triangle) and A in
    CSC order, and where the per-tick values go.  `a_template` holds A's constant entries
    (±1); W's and Y's entries land at `w_slots`, `y_slots` (negated); `eq_slots` are the
    entries of the equality rows."""

    n: int
    r: int
    P: sp.csc_matrix
    A: sp.csc_matrix
    a_template: np.ndarray
    w_slots: np.ndarray
    y_slots: np.ndarray
    eq_slots: np.ndarray

    @property
    def variables(self) -> int:
        return 2 * self.n + (self.n - 1) * self.r

    @property
    def rows(self) -> int:
        return 2 * self.n + (self.n - 1) * self.r

    @property
    def nonzeros(self) -> int:
        """Nonzeros of P's upper triangle and of A."""
        return int(self.P.nnz + self.A.nnz)

    def kkt(self) -> sp.csc_matrix:
        """OSQP's KKT pattern [[P, Aᵀ], [A, -I]] (full, symmetric), for inspecting its band."""
        P = self.P + sp.triu(self.P, 1).T
        return sp.bmat([[P + sp.identity(self.variables), self.A.T],
                        [self.A, -sp.identity(self.rows)]], format="csc")

    def joint_of_variable(self) -> np.ndarray:
        """The joint each variable belongs to (δ_a, z_a, s_a: joint a)."""
        n, r = self.n, self.r
        return np.concatenate([np.arange(n), np.arange(n), np.repeat(np.arange(n - 1), r)])

    def joint_of_row(self) -> np.ndarray:
        """The joint each constraint row belongs to (z_a's row, s_a's rows, δ_a's box: a)."""
        n, r = self.n, self.r
        return np.concatenate([np.arange(n), np.repeat(np.arange(n - 1), r), np.arange(n)])


def lifted_pattern(n: int, r: int) -> LiftedPattern:
    """The sparsity of the lifted step QP (module docstring) for n joints, r generators."""
    s = 2 * n + np.arange((n - 1) * r).reshape(n - 1, r)  # s_a's variables (n-1, r)
    joints = np.arange(n)
    # rows z_a - δ_a - W_a·s_a = 0
    z_rows = np.concatenate([joints, joints, np.repeat(joints[:-1], r)])
    z_cols = np.concatenate([n + joints, joints, s.ravel()])
    z_vals = np.concatenate([np.ones(n), -np.ones(n), np.zeros((n - 1) * r)])
    w_entries = 2 * n + np.arange((n - 1) * r)  # their positions in the entry list
    # rows s_a - s_{a+1} - Y_{a+1} δ_{a+1} = 0, numbered n + a r + k
    s_rows = n + np.arange((n - 1) * r).reshape(n - 1, r)
    y_rows = s_rows.ravel()
    y_cols = np.repeat(joints[1:], r)
    next_rows, next_cols = s_rows[:-1].ravel(), s[1:].ravel()
    rows = np.concatenate([z_rows, s_rows.ravel(), next_rows, y_rows, n + (n - 1) * r + joints])
    cols = np.concatenate([z_cols, s.ravel(), next_cols, y_cols, joints])
    vals = np.concatenate([z_vals, np.ones((n - 1) * r), -np.ones(next_rows.size),
                           np.zeros(y_rows.size), np.ones(n)])
    first_y = z_rows.size + (n - 1) * r + next_rows.size
    y_entries = first_y + np.arange(y_rows.size)
    m, nv = 2 * n + (n - 1) * r, 2 * n + (n - 1) * r
    # entry k carries the value k + 1 through the CSC conversion: where each entry went
    order = sp.csc_matrix((np.arange(1.0, rows.size + 1), (rows, cols)), shape=(m, nv))
    order.sort_indices()
    entry_at = order.data.astype(np.int64) - 1  # CSC slot -> entry
    slot_of = np.empty_like(entry_at)
    slot_of[entry_at] = np.arange(entry_at.size)
    A = sp.csc_matrix((np.ones(rows.size), order.indices.copy(), order.indptr.copy()), shape=(m, nv))
    P = sp.csc_matrix((np.ones(n), (n + joints, n + joints)), shape=(nv, nv))
    eq_slots = np.flatnonzero(order.indices < m - n)
    return LiftedPattern(n, r, P, A, vals[entry_at], slot_of[w_entries], slot_of[y_entries], eq_slots)


def lifted_values(
    pat: LiftedPattern, H: Hessian, factor: Factor, M: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    eq_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The lifted QP's data (P's and A's values in `pat`'s CSC order, q, l, u) for the step
    min ½δᵀHδ - Mᵀδ on lo <= δ <= hi, from H's LDLᵀ `factor` (over all joints).

    Scaled for ADMM: the objective by the mean pivot (P ≈ I); s_a = c ∘ s̃_a with
    c_k = Σ_b |Y_bk| (1 for a zero generator), so that |s̃_a| <= max |δ| (the raw suffix
    sums of a long robot are 10³-10⁴ times δ, and OSQP's proximal term σ‖s - s_k‖² then
    stalls ADMM); the equality rows times `eq_scale` (OSQP weights them by 10³ ρ, this by
    eq_scale² more)."""
    n = pat.n
    scale = max(float(factor.D.mean()), 1e-300)
    c = np.abs(H.Y).sum(axis=0)
    # a generator that is zero (no tip force yet) keeps c_k = 1: a tiny c_k made W·c
    # subnormal, and ADMM on subnormal numbers ran 25x slower
    c[c <= 1e-12 * max(float(c.max(initial=0.0)), 1e-300)] = 1.0
    Ax = pat.a_template.copy()
    Ax[pat.w_slots] = -(factor.W[:-1] * c).ravel()
    Ax[pat.y_slots] = -(H.Y[1:] / c).ravel()
    Ax[pat.eq_slots] *= eq_scale
    q = np.zeros(pat.variables)
    q[:n] = -M / scale
    lower, upper = np.zeros(pat.rows), np.zeros(pat.rows)
    lower[-n:], upper[-n:] = lo, hi
    return factor.D / scale, Ax, q, lower, upper


class LiftedStep(StructuredStep):
    """The step QP on OSQP with O(n r) nonzeros (module docstring): the convexified H and
    its LDLᵀ as in `StructuredStep`, the box QP by OSQP's ADMM on the lifted form, warm
    started from the last QP, then polished (a direct solve on the active set); the
    iterations it reports are ADMM's.  The Newton prediction and the saddle escape are
    `StructuredStep`'s, on the same factorisation."""

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self._solvers: dict[int, tuple[LiftedPattern, osqp.OSQP]] = {}

    def solver(self, r: int) -> tuple[LiftedPattern, osqp.OSQP]:
        """The pattern for r generators and OSQP set up on it: once per r (r is fixed by the
        robot, its effects and the force's frame)."""
        if r not in self._solvers:
            pat = lifted_pattern(self.n, r)
            m = pat.rows
            solver = osqp.OSQP()
            solver.setup(pat.P, np.zeros(pat.variables), pat.A, -np.ones(m), np.ones(m),
                         **{**OSQP_SETTINGS, "rho": admm_rho(self.n)})
            self._solvers[r] = (pat, solver)
        return self._solvers[r]

    def warm_start(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """OSQP's last iterate (x, y) for every pattern set up (by its number of generators)."""
        return {r: last_iterate(solver) for r, (_, solver) in self._solvers.items()}

    def resume(self, start: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Warm-start OSQP from `start`, pattern by pattern."""
        for r, (x, y) in start.items():
            self.solver(r)[1].warm_start(x=x, y=y)

    def solve(
        self, K: Stiffness, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray
    ) -> StepResult | None:
        """As `StructuredStep.solve`, the iterations being OSQP's ADMM iterations: ADMM on
        the lifted QP, then the direct solve on the active set it found
        (`active_set_step`), or, when that fails the KKT conditions, OSQP's polishing.
        The lifting's LDLᵀ is the test of H (every pivot above the floor, as the structured
        step's first factorisation); only when it fails is H shifted and factorised again.
        Counted factorisations: those of H, OSQP's KKT refactorisation on the update, the
        direct solve's when a bound is active, and a polish's."""
        H, floor = decoupled_hessian(K.hessian(), held)
        # the decoupled H's held rows have X = Y = 0, so its LDLᵀ over all joints is the
        # one over the free joints (D = the decoupled value, W = 0 on the held ones)
        factor = H.factorised()
        shifted = not factor.D.min() > floor
        if shifted:
            H = shifted_to_floor(H, floor, self.factorisations)
            factor = H.factorised()
            self.factorisations[0] += 1
        self.factorisations[0] += 2  # H's LDLᵀ, OSQP's KKT
        if not (np.isfinite(factor.D).all() and np.isfinite(factor.W).all()) or not factor.D.min() > 0:
            return None
        pat, solver = self.solver(H.Y.shape[1])
        osqp_native = native(solver)
        Px, Ax, q, lower, upper = lifted_values(pat, H, factor, M, lo, hi, EQ_SCALE)
        osqp_native.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
        osqp_native.update_data_vec(q=q, l=lower, u=upper)
        osqp_native.solve()
        if osqp_native.info.status_val not in USABLE:
            return None
        n = self.n
        iterations = int(osqp_native.info.iter)
        x = osqp_native.solution.x[:n]
        if not np.isfinite(x).all():
            return None
        step = active_set_step(H, factor, M, lo, hi, x, osqp_native.solution.y[-n:], self.factorisations)
        if step is None:  # ADMM's active set is not the optimum's yet: OSQP polishes
            solver.update_settings(polishing=True)
            osqp_native.solve()
            solver.update_settings(polishing=False)
            iterations += int(osqp_native.info.iter)
            self.factorisations[0] += 1
            polished = osqp_native.solution.x[:n]
            if osqp_native.info.status_val not in USABLE or not np.isfinite(polished).all():
                return None
            step = np.minimum(np.maximum(polished, lo), hi)
        self._factor = Factor(H, ~held, factor.D, factor.W)
        return StepResult(step, H, float(step @ H.matvec(step)), shifted, iterations)


def active_set_step(
    H: Hessian, factor: Factor, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, x: np.ndarray,
    y: np.ndarray, count: np.ndarray | None = None,
) -> np.ndarray | None:
    """The box QP's optimum on the active set of ADMM's iterate x with the box rows' duals y
    (OSQP's rule: δ_a at lo_a when x_a - lo_a < -y_a, at hi_a when hi_a - x_a < y_a), by a
    direct solve of H[free, free] δ_free = (M - H δ_fixed)_free, O(n r²) (`factor`, H's
    LDLᵀ over all joints, when no bound is active); None when it is not the optimum: a
    free joint off its box, or a bound's multiplier of the wrong sign.  A factorisation of
    H[free, free] is added to count[0]."""
    at_lo, at_hi = x - lo < -y, hi - x < y
    at_lo &= ~at_hi
    fixed = at_lo | at_hi
    if fixed.any():
        step = np.where(at_hi, hi, np.where(at_lo, lo, 0.0))
        step += H.solve(M - H.matvec(step), ~fixed)
        if count is not None:
            count[0] += 1
    else:
        step = factor.solve(M)
    slack = 1e-12 * max(float(np.abs(lo).max()), float(np.abs(hi).max()), 1e-300)
    if (step < lo - slack).any() or (step > hi + slack).any():
        return None
    gradient = H.matvec(step) - M  # >= 0 at a lower bound, <= 0 at an upper one
    tol = 1e-9 * max(float(np.abs(M).max()), 1e-300)
    if (gradient[at_lo] < -tol).any() or (gradient[at_hi] > tol).any():
        return None
    return np.minimum(np.maximum(step, lo), hi)
