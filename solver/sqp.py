"""Equilibrium by a warm-started sequential QP on the linearised moment balance.

Each SQP iteration linearises M(θ + δ) ≈ M + K·δ and solves

    min_δ  ½ δᵀ H δ - Mᵀ δ     s.t.  max(-θ_max - θ, -Δ) <= δ <= min(θ_max - θ, Δ)

with H = -½(K + Kᵀ) (the Hessian of the potential energy U), joints held by their
stops decoupled, shifted to be positive definite, so every step descends U.  Joint
limits are bounds, Δ a trust region (steps that do not halve the residual must earn a
fair share of the promised energy decrease); slack cables enter through their zero
tension and stiffness.  Under a load an equilibrium can be a saddle of U (buckling): it
is left along its unstable mode, so the iteration settles on a stable equilibrium.

The QP is solved in O(n) (`StructuredStep`: K and H in generator form, an LDLᵀ
active-set solve, `structured.py`); `DenseStep` is the dense OSQP reference (set up once
per robot, then only updated and warm-started), the default without numba.

`Estimator.update` is one control tick (a bounded number of iterations from a predicted
start); `solve_equilibrium` iterates to max |M| < 1e-9 N·m.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg.lapack import dpotrf

from . import kernels
from .cables import span_terms
from .effects import NOMINAL, Effects
from .geometry import Geometry, configuration_terms
from .kinematics import is_pan, tip_quaternion
from .model import Model, State
from .params import RobotParams
from .statics import (
    StaticsTerms,
    check_frame,
    check_vector,
    combine_terms,
    diagonal,
    potential_at,
    spring_tensions,
    tension_switch,
    with_stiffness_terms,
)
from .structured import Factor, Hessian, NotDefinite, Stiffness, box_qp, warm_up

#: max |M| (N·m) below which `solve_equilibrium` stops.
EQUILIBRIUM_TOLERANCE = 1e-9
#: max |M| (N·m) below which a real-time tick reports status "ok".
TICK_TOLERANCE = 1e-6
#: the tip error a tick stops at, relative to the robot's length (`Estimator.tip_tolerance`)
TIP_TOLERANCE = 2e-7
#: a joint closer than this to its limit counts as resting on it (rad).
LIMIT_SLACK = 1e-9
#: largest joint move (rad) of the step that leaves an unstable equilibrium (buckling).
ESCAPE_STEP = 0.02
#: QP solves per SQP step at most, re-modelling the cables that the step takes across the
#: slack/taut kink of their tension (an active-set iteration on max(0, ·)).
ACTIVE_SET_ROUNDS = 3
#: chord steps at most when a tick's budget is spent before its tip test passes (each one
#: configuration, residual and solve with the last factorisation: no K, no LDLᵀ).
CHORD_STEPS = 3


@dataclass(frozen=True)
class Estimate:
    """An equilibrium estimate: angles (rad), tip (m), markers (m), tensions (N), residual (N·m)."""

    joint_angles: np.ndarray
    tip: np.ndarray
    tip_rotation: np.ndarray
    markers: np.ndarray
    tensions: np.ndarray
    moments: np.ndarray
    moment_residual: float
    iterations: int
    status: str
    solve_time: float
    #: step QPs solved in this update (up to ACTIVE_SET_ROUNDS per SQP iteration)
    qp_solves: int = 0
    #: their iterations in all: active-set rounds (one O(n) factorisation each) of the
    #: structured step, ADMM iterations of the dense reference
    qp_iterations: int = 0
    #: factorisations of H in this update in all (the step's `factorisations`): the QPs'
    #: rounds and any test, shift or saddle check beyond them
    factorisations: int = 0

    @property
    def tip_quaternion(self) -> np.ndarray:
        """Tip orientation as a unit quaternion (x, y, z, w)."""
        return tip_quaternion(self.tip_rotation)

    @property
    def converged(self) -> bool:
        """True when the residual met the tolerance the estimate was solved to."""
        return self.status == "ok"


def moment_residual(moments: np.ndarray, theta: np.ndarray, limit: float) -> float:
    """max |M_i| over joints, where a moment pushing a joint into its stop counts as zero."""
    if np.abs(theta).max() < limit - LIMIT_SLACK:
        return float(np.abs(moments).max())
    at_upper = theta >= limit - LIMIT_SLACK
    at_lower = theta <= -limit + LIMIT_SLACK
    m = np.where(at_upper, np.minimum(moments, 0.0), moments)
    m = np.where(at_lower, np.maximum(m, 0.0), m)
    return float(np.max(np.abs(m)))


#: the cable length differences (l_1 - l_3, l_2 - l_0) that the kinematic guess matches
_DIFFERENCES = np.array([[0.0, 1.0, 0.0, -1.0], [-1.0, 0.0, 1.0, 0.0]])


def kinematic_guess(p: RobotParams, L: np.ndarray) -> np.ndarray:
    """Equal-angle configuration whose cable length differences match command L (rad).

    Solves l_1 - l_3 = L_1 - L_3 and l_2 - l_0 = L_2 - L_0 for the paper's kinematic
    model (all pan joints a, all tilt joints b) by Newton steps with the exact Jacobian:
    the continuation start when nothing better is known.
    """
    pan = is_pan(p.n_joints)
    target = np.array([L[1] - L[3], L[2] - L[0]])
    ab = np.zeros(2)
    for _ in range(8):
        theta = np.where(pan, ab[0], ab[1])
        g, dg, _ = span_terms(p, theta)
        r = _DIFFERENCES @ g.sum(axis=0) - target
        J = np.column_stack([_DIFFERENCES @ dg[pan].sum(axis=0), _DIFFERENCES @ dg[~pan].sum(axis=0)])
        step = np.linalg.solve(J, r)
        ab = np.clip(ab - step, -np.pi, np.pi)
        if np.abs(step).max() < 1e-13:
            break
    return np.clip(np.where(pan, ab[0], ab[1]), -p.joint_limit, p.joint_limit)


def joints_on_stops(moments: np.ndarray, theta: np.ndarray, limit: float) -> np.ndarray:
    """Mask of the joints resting on a stop with their moment pushing into it."""
    upper = (theta >= limit - LIMIT_SLACK) & (moments > 0)
    return upper | ((theta <= -limit + LIMIT_SLACK) & (moments < 0))


def _continuing(v: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Of the two equivalent ways ±v off a saddle, the one that continues the current bend
    (or bends +)."""
    return -v if (v @ theta < 0 or (v @ theta == 0 and v[np.argmax(np.abs(v))] < 0)) else v


def decoupled_hessian(H: Hessian, held: np.ndarray) -> tuple[Hessian, float]:
    """H = -sym(K) with the joints `held` by their stops decoupled (their step is zero, so
    only the free block shapes the step), and the floor, 1e-6 of the mean diagonal, that
    its smallest eigenvalue must reach."""
    floor = 1e-6 * max(float(H.d.sum()) / H.n, 1e-9)
    if held.any():
        H = H.decoupled(held, max(float(H.d[~held].sum()) / max(1, int((~held).sum())), floor))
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


def unstable_direction(
    K: Stiffness, theta: np.ndarray, limit: float, count: np.ndarray | None = None
) -> np.ndarray | None:
    """The direction of steepest energy descent at an equilibrium that is not a minimum of U
    (eigenvector of -sym(K)'s most negative eigenvalue over the joints off their stops, by
    `structured.Hessian.lowest_eigenpair`, its factorisations added to count[0]), or None
    when the equilibrium is stable."""
    free = np.abs(theta) < limit - LIMIT_SLACK
    pair = K.hessian().lowest_eigenpair(free, count)
    return None if pair is None else _continuing(pair[1], theta)


def _held_sides(held: np.ndarray, hi: np.ndarray) -> np.ndarray:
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
    ) -> tuple[np.ndarray, Hessian, float, bool, int] | None:
        """(δ, the convexified H, δᵀHδ, whether H needed a shift, rounds) for the QP of K, M
        on [lo, hi] with the joints `held` by their stops fixed; None on a numerical
        failure.  The QP's first factorisation is the test of H (`box_qp`'s floor: every
        LDLᵀ pivot above 1e-6 of the mean diagonal); only when it fails is H shifted
        (`shifted_to_floor`) and the QP solved again."""
        H, floor = decoupled_hessian(K.hessian(), held)
        shifted = False
        try:
            try:
                step, rounds, _, factor = box_qp(H, M, lo, hi, _held_sides(held, hi), self.MAX_ROUNDS,
                                                 floor)
            except NotDefinite:
                self.factorisations[0] += 1
                H, shifted = shifted_to_floor(H, floor, self.factorisations), True
                step, rounds, _, factor = box_qp(H, M, lo, hi, _held_sides(held, hi), self.MAX_ROUNDS)
        except np.linalg.LinAlgError:
            return None
        self.factorisations[0] += rounds
        if not np.isfinite(step).all():
            return None
        self._factor = factor
        return step, H, float(step @ H.matvec(step)), shifted, rounds

    def last_factor(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """b ↦ H⁻¹b by the last QP's last factorisation (on the joints free there), detached
        from the workspace its H came from: what the next tick's predictor solves with."""
        return None if self._factor is None else self._factor.detached().solve

    def newton_step(self, H: Hessian, M: np.ndarray, held: np.ndarray) -> np.ndarray:
        """H⁻¹M on the joints off their stops (zero on the `held` ones): the next step's
        prediction, O(n); with the last QP's H, by its last factorisation (on the joints
        free there)."""
        if self._factor is not None and self._factor.H is H:
            return self._factor.solve(M)
        self.factorisations[0] += 1
        return H.solve(M, ~held)

    def unstable_direction(self, K: Stiffness, theta: np.ndarray, limit: float) -> np.ndarray | None:
        """`unstable_direction`, its factorisations counted."""
        return unstable_direction(K, theta, limit, self.factorisations)


#: OSQP outcomes whose iterate is a usable step: ADMM stopped at its iteration cap still
#: holds a feasible-box, descent-direction iterate that the energy test then judges.
_USABLE = (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
)


class DenseStep:
    """The reference step: the dense H (n×n) on OSQP (dense upper-triangular P, A = I), set
    up once and afterwards only updated and warm-started; O(n³) per factorisation.  The
    structured step is checked against it."""

    def __init__(self, n: int) -> None:
        P = sp.csc_matrix(np.triu(np.ones((n, n))))
        # flat indices into H of P's values in CSC order (row P.indices, column by indptr)
        self._entries = P.indices + n * np.repeat(np.arange(n), np.diff(P.indptr))
        self.solver = osqp.OSQP()
        self.solver.setup(
            P, np.zeros(n), sp.identity(n, format="csc"), -np.ones(n), np.ones(n),
            verbose=False, warm_starting=True, polishing=False, eps_abs=1e-12, eps_rel=1e-7,
            max_iter=400, check_termination=5, adaptive_rho=False, rho=1.0, scaling=0,
        )
        # Calls go to the OSQP 1.x extension object directly: the Python wrapper's `update`
        # and `solve` rebuild dictionaries on every call and cost 3x the solve itself here.
        self._native = self.solver._solver
        #: dense factorisations so far, count[0]: the Cholesky test of H, OSQP's KKT
        #: factorisation per QP, a shift's eigendecomposition, the Newton solves
        self.factorisations = np.zeros(1, dtype=np.int64)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # the last QP's H and held joints

    @staticmethod
    def hessian(K: Stiffness, held: np.ndarray) -> tuple[np.ndarray, bool]:
        """As `StructuredStep.hessian`, dense."""
        Kd = K.dense()
        H = -0.5 * (Kd + Kd.T)
        floor = 1e-6 * max(float(H.trace()) / H.shape[0], 1e-9)
        if held.any():
            H[held, :] = 0.0
            H[:, held] = 0.0
            H[held, held] = max(float(H.trace()) / max(1, int((~held).sum())), floor)
        trial = H.copy()
        diagonal(trial)[:] -= floor
        shifted = dpotrf(trial, overwrite_a=1, clean=0)[1] != 0  # no Cholesky of H - floor·I
        if shifted:
            diagonal(H)[:] += floor - np.linalg.eigvalsh(H)[0]
        return H, shifted

    def newton_step(self, H: np.ndarray, M: np.ndarray, held: np.ndarray) -> np.ndarray:
        """As `StructuredStep.newton_step`, dense."""
        self.factorisations[0] += 1
        free = ~held
        out = np.zeros_like(M)
        out[free] = np.linalg.solve(H[np.ix_(free, free)], M[free])
        return out

    def last_factor(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """As `StructuredStep.last_factor`, dense (a solve per call)."""
        if self._last is None:
            return None
        H, held = self._last
        return lambda b: self.newton_step(H, b, held)

    def solve(
        self, K: Stiffness, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, bool, int] | None:
        """As `StructuredStep.solve`, the iterations being OSQP's ADMM iterations."""
        H, shifted = self.hessian(K, held)
        self.factorisations[0] += 3 if shifted else 2
        self._last = (H, held.copy())
        scale = max(float(H.trace()) / H.shape[0], 1e-12)
        native = self._native
        native.update_data_mat(P_x=H.take(self._entries) / scale, P_i=None, A_x=None, A_i=None)
        native.update_data_vec(q=-M / scale, l=lo, u=hi)
        native.solve()
        if native.info.status_val not in _USABLE:
            return None
        x = native.solution.x
        if not np.isfinite(x).all():
            return None
        x = np.minimum(np.maximum(x, lo), hi)
        return x, H, float(x @ H @ x), shifted, int(native.info.iter)

    @staticmethod
    def unstable_direction(K: Stiffness, theta: np.ndarray, limit: float) -> np.ndarray | None:
        """See `unstable_direction`, by a dense eigendecomposition."""
        free = np.abs(theta) < limit - LIMIT_SLACK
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
        return _continuing(v, theta)


def _lifted_step(n: int) -> StructuredStep:
    """`lifted.LiftedStep` (imported here: it builds on this module's StructuredStep)."""
    from .lifted import LiftedStep

    return LiftedStep(n)


#: the step QP solvers by name: "structured" (O(n), the default), "dense" (the reference)
#: and "lifted" (O(n) on OSQP, `lifted.py`)
STEPS = {"structured": StructuredStep, "dense": DenseStep, "lifted": _lifted_step}


#: the predictor's last change of the inputs when there is none to extrapolate
_NO_MOTION = np.zeros(7)


class Estimator:
    """Real-time equilibrium tracker: warm-started SQP with a per-tick iteration budget.

    It runs a `Model` (robot and effects, fixed) and keeps the previous estimate θ (the
    warm start), the trust radius (shrunk by a rejected step, doubled by an accepted one up
    to `trust_radius`, and carried to the next tick, so that a budget of one step per tick
    still converges), the step QP solver's workspace (`step`: "structured", O(n), the
    default with numba; "dense", the OSQP reference, the default without; "lifted", O(n)
    on OSQP, `lifted.py`) and the effects'
    `State` (friction's slide history), which the statics read and the effect units update.
    A tick starts from the predictor (`_predicted`), always takes one Newton step, and stops
    when max |M| <= `tolerance` and the next step would move the tip by at most
    `tip_tolerance` (default 2e-7 of the robot's length), or when its budget is spent (then
    with that next step as a chord step, up to `CHORD_STEPS` times while it lowers the
    residual).  With an infinite
    `tip_tolerance` the start itself can be the estimate (no step when it meets `tolerance`).
    """

    def __init__(
        self,
        params: RobotParams,
        effects: Effects = NOMINAL,
        theta0: np.ndarray | None = None,
        max_iterations: int = 2,
        tolerance: float = TICK_TOLERANCE,
        ok_tolerance: float = TICK_TOLERANCE,
        trust_radius: float = 0.15,
        compiled: bool | None = None,
        step: str | None = None,
        tip_tolerance: float | None = None,
        predict: bool = True,
    ) -> None:
        if max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")
        self.model = Model(params, effects)
        if compiled is None:
            compiled = kernels.available() and kernels.supports(self.model)
        if compiled and not kernels.available():
            raise ValueError("compiled=True needs numba, and HRM_NO_JIT unset")
        if step is None:
            step = "structured" if kernels.available() else "dense"
        if step not in STEPS:
            raise ValueError(f"step must be one of {sorted(STEPS)}, got {step!r}")
        if compiled and not kernels.supports(self.model):
            raise ValueError(f"the compiled tick does not cover the effects {effects!r}")
        self.params = params
        self.effects = effects
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.ok_tolerance = float(ok_tolerance)
        self.trust_radius = float(trust_radius)
        #: a tick goes on past `tolerance` while the next step would move the tip by more (m)
        self.tip_tolerance = float(
            TIP_TOLERANCE * params.straight_tip_z if tip_tolerance is None else tip_tolerance)
        #: whether a tick starts from the secant predictor (`_predicted`) or the last estimate
        self.predict = bool(predict)
        self._qp = STEPS[step](params.n_joints)
        self._qp_solves = self._qp_iterations = 0
        #: b ↦ H⁻¹b at the last estimate (the last QP's factorisation), for the predictor
        self._tangent: Callable[[np.ndarray], np.ndarray] | None = None
        self._last_terms: StaticsTerms | None = None  # the statics of the last estimate
        self._frame = "base"  # the force frame of the last tick
        #: the compiled kernels' data, or None: the numpy reference tick
        self._workspace = kernels.TickWorkspace(params, effects) if compiled else None
        #: the model's equilibrium without the units that follow it (friction's per-hole slides
        #: follow the friction-free path), tracked tick by tick beside this one
        self._free = None if self.model.free_effects is None else Estimator(
            params, self.model.free_effects, theta0, max_iterations, tolerance, ok_tolerance,
            trust_radius, compiled=None, step=step, tip_tolerance=tip_tolerance, predict=predict)
        self._theta: np.ndarray | None = None
        self._geometry: Geometry | None = None
        #: True when the last tick ended on an equilibrium that is not a minimum of U
        self.unstable = False
        self.reset(theta0)

    @property
    def compiled(self) -> bool:
        """True when ticks run on the compiled kernels (`solver.kernels`), False on numpy."""
        return self._workspace is not None

    @property
    def joint_angles(self) -> np.ndarray | None:
        """Current warm start θ (rad), None before the first update after a reset."""
        return None if self._theta is None else self._theta.copy()

    @property
    def slide(self) -> np.ndarray:
        """Current sliding directions for friction, +1 hauled in, -1 paid out: (4,) per cable
        ("command" rule) or (2n-1, 4) per hole ("holes" rule)."""
        return self.state.get("slide").copy()

    def reset(self, theta0: np.ndarray | None = None) -> None:
        """Forget the warm start and the effects' state; the next update starts from
        `theta0` or the kinematic guess."""
        if theta0 is not None:
            theta0 = check_vector("theta0", theta0, self.params.n_joints)
            lim = self.params.joint_limit
            theta0 = np.clip(theta0, -lim, lim)
        self._theta = theta0
        self._geometry = None
        self._inputs: np.ndarray | None = None  # (L, F/k) of the last tick
        self._motion: tuple[np.ndarray, np.ndarray] | None = None  # its change of θ and of the inputs
        self._tangent = None
        self._last_terms = None
        #: this tick's two predictions (tangent, parabola), when both were made
        self._predictions: tuple[np.ndarray, np.ndarray] | None = None
        self._parabola_won = False  # whether the parabola was the closer one at the last tick
        self._radius = self.trust_radius
        self.state = State(self.model)
        if self._free is not None:
            self._free.reset(theta0)

    def linearisation(
        self, L: np.ndarray, F: np.ndarray | None = None, frame: str = "base"
    ) -> tuple[Geometry, StaticsTerms]:
        """Configuration terms and statics (with K = ∂M/∂θ) at the current estimate for the
        recorded inputs L, F: what a sensitivity analysis of the equilibrium needs
        (dθ*/dπ = -K⁻¹ ∂M/∂π)."""
        if self._theta is None:
            raise ValueError("no estimate yet: call update first")
        F = np.zeros(3) if F is None else np.asarray(F, dtype=float)
        L, F = self.model.inputs(np.asarray(L, dtype=float), F)
        geo = self._geometry
        if geo is None or geo.theta is not self._theta:
            geo = self._configuration(self._theta)
        return geo, self._terms(geo, np.ascontiguousarray(L), np.ascontiguousarray(F), frame)

    def _configuration(self, theta: np.ndarray, keep: Geometry | None = None) -> Geometry:
        """Configuration terms at θ; on the compiled path they fill the workspace slot that
        does not hold `keep` (the geometry that must stay valid)."""
        if self._workspace is None:
            return configuration_terms(self.params, theta)
        return self._workspace.configuration(theta, keep)

    def _terms(
        self, geo: Geometry, L: np.ndarray, F: np.ndarray, frame: str, with_stiffness: bool = True
    ) -> StaticsTerms:
        """Statics of the model this estimator runs, at the configuration of `geo`."""
        if self._workspace is None:
            return combine_terms(self.model, geo, L, F, frame, self.state, with_stiffness)
        terms = self._workspace.terms(geo, L, F, frame, self.state)
        return self._stiffened(geo, terms, F, frame) if with_stiffness else terms

    def _stiffened(self, geo: Geometry, terms: StaticsTerms, F: np.ndarray, frame: str) -> StaticsTerms:
        """`terms` at `geo` with the stiffness K added (when not there yet)."""
        if terms.jacobian is not None:
            return terms
        if self._workspace is None:
            return with_stiffness_terms(self.model, geo, terms, F, frame, self.state)
        return self._workspace.stiffened(geo, terms, F, frame, self.state)

    def _held(self, moments: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """`joints_on_stops` at the joint limit of this robot (compiled: valid until the next call)."""
        if self._workspace is None:
            return joints_on_stops(moments, theta, self.params.joint_limit)
        return self._workspace.held(moments, theta, LIMIT_SLACK)

    def _step_frame(
        self, geo: Geometry, terms: StaticsTerms, L: np.ndarray, theta: np.ndarray, radius: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The step's box lo <= δ <= hi (joint limits, trust radius), the springs' law
        T_pre + k(l - L) before the clamp and the mask of taut cables."""
        if self._workspace is not None:
            return self._workspace.step_frame(geo, terms, L, theta, radius)
        lim = self.params.joint_limit
        lo = np.maximum(-lim - theta, -radius)
        hi = np.minimum(lim - theta, radius)
        return lo, hi, spring_tensions(self.params, geo, L), terms.tensions > 0

    def _cables_crossing(
        self, T_lin: np.ndarray, step: np.ndarray, geo: Geometry, taut: np.ndarray
    ) -> tuple[bool, np.ndarray]:
        """Whether step δ takes a cable across the kink of max(0, ·) by its linearised
        tension T_lin + k·Gᵀδ, and the mask of the cables taut after it."""
        if self._workspace is not None:
            return self._workspace.cables_crossing(T_lin, step, geo, taut)
        ends_taut = T_lin + self.params.k * (step @ geo.dg) > 0
        return not np.array_equal(ends_taut, taut), ends_taut

    def _residual(self, moments: np.ndarray, theta: np.ndarray) -> float:
        """`moment_residual` at the joint limit of this robot."""
        if self._workspace is None:
            return moment_residual(moments, theta, self.params.joint_limit)
        return kernels.moment_residual_kernel(moments, theta, self.params.joint_limit, LIMIT_SLACK)

    def update(
        self,
        L: np.ndarray,
        F: np.ndarray | None = None,
        frame: str = "base",
        max_iterations: int | None = None,
        tolerance: float | None = None,
        slide: np.ndarray | None = None,
    ) -> Estimate:
        """One tick: at most `max_iterations` SQP steps from the previous estimate.

        L: cable commands (4,) m; F: tip force (3,) N in `frame`, as recorded (the model's
        input-side effects turn them into what the robot gets); `slide` ((4,) or (2n-1, 4)):
        the sliding directions for friction, when the caller knows them better than the
        estimator's own inference from the command stream.  Returns the best estimate
        reached; on a numerical failure the last good state is kept and the status says
        "degraded".  Invalid input raises ValueError and changes nothing.
        """
        t0 = time.perf_counter()
        p = self.params
        L = np.ascontiguousarray(check_vector("cable lengths", L, 4))
        F = np.zeros(3) if F is None else np.ascontiguousarray(check_vector("tip force", F, 3))
        check_frame(frame)
        budget = self.max_iterations if max_iterations is None else int(max_iterations)
        tol = self.tolerance if tolerance is None else float(tolerance)
        saved = self.state.copy() if (self.model.stateful or slide is not None) else None
        if slide is not None:
            self.state.set(slide=slide)
        elif self._free is None:
            self.state.advance(L)
        else:
            free = self._free.update(L, F, frame)
            self.state.advance(L, (free.joint_angles, free.tensions))
        L, F = self.model.inputs(L, F)
        inputs = np.concatenate([L, F / p.k])  # a force F acts like a cable length change F/k
        # a copy: on the compiled path θ is a view on a workspace slot that this tick refills
        last = None if self._theta is None else self._theta.copy()
        if last is None:
            theta = kinematic_guess(p, L)
        else:
            theta = self._predicted(last, inputs, frame) if self.predict else last
        self._qp_solves = self._qp_iterations = 0
        factorisations = int(self._qp.factorisations[0])
        try:
            theta, terms, res, it, degraded = self._iterate(theta, L, F, frame, budget, tol)
        except ValueError:
            if saved is not None:
                self.state = saved
            raise
        if last is not None and self._inputs is not None and not degraded:
            self._motion = (theta - last, inputs - self._inputs)
        else:  # no motion to extrapolate after a first or failed tick
            self._motion = None
        self._judge_predictions(theta)
        self._theta, self._inputs, self._frame = theta, inputs, frame
        self._last_terms = terms
        self._tangent = (self._qp.last_factor() if self.predict and self._qp_solves and not degraded
                         else None)
        self.state.settle(self._geometry, terms.tensions)
        converged = res <= self.ok_tolerance and not self.unstable
        status = "degraded" if degraded else ("ok" if converged else "not_converged")
        fk = terms.frames
        return Estimate(
            theta.copy(), fk.tip.copy(), fk.tip_rotation.copy(), fk.markers.copy(),
            terms.tensions.copy(), terms.moments.copy(), res, it, status, time.perf_counter() - t0,
            self._qp_solves, self._qp_iterations, int(self._qp.factorisations[0]) - factorisations,
        )

    def _predicted(self, theta: np.ndarray, inputs: np.ndarray, frame: str) -> np.ndarray:
        """The tick's start: the last estimate θ_k moved along the equilibrium path to the new
        inputs u (L, F/k) by its tangent, dθ = H⁻¹ ∂M/∂u du, plus the last estimate's own
        residual H⁻¹M_k, solved with the last tick's factorisation (no new one).  When u
        moves along the same line as in the last tick (du = s·du_k), the path can be taken
        as the parabola through θ_(k-1) with that tangent at θ_k
        (`kernels.predictor_rhs_kernel`):

            θ = θ_k + H⁻¹(M_k (1 - s²) + ∂M/∂u (du + s² du_k)) - s² (θ_k - θ_(k-1)),

        O(du³) from the equilibrium where the path is smooth; it is the start when it came
        closer than the tangent to the last tick's estimate (not so on the first ticks from
        rest of a long robot, where the path is far from any parabola).  (A secant, O(du²),
        left a 200-joint robot on a 0.2 s sweep 2e-6 of its length off after two iterations.)"""
        self._predictions = None
        if self._tangent is None or self._inputs is None or frame != self._frame:
            return theta
        geo, terms = self._geometry, self._last_terms
        d_theta, d_last = (None, _NO_MOTION) if self._motion is None else self._motion
        n = theta.shape[0]
        rhs_tangent, rhs_parabola = np.empty(n), np.empty(n)
        s2 = kernels.predictor_rhs_kernel(
            inputs - self._inputs, d_last, np.ascontiguousarray(geo.dg),
            np.ascontiguousarray(geo.tip_jacobian), np.ascontiguousarray(geo.frames.tip_rotation),
            terms.tensions, terms.moments, self.params.k, frame == "tip", rhs_tangent, rhs_parabola)
        predicted = theta + self._tangent(rhs_tangent)
        if s2:
            parabola = theta + self._tangent(rhs_parabola) - s2 * d_theta
            self._predictions = (predicted, parabola)
            if self._parabola_won:
                predicted = parabola
        if not np.isfinite(predicted).all():
            return theta
        lim = self.params.joint_limit
        return np.minimum(np.maximum(predicted, -lim), lim)  # np.clip, cheaper

    def _judge_predictions(self, theta: np.ndarray) -> None:
        """Remember whether the parabola came closer to this tick's estimate θ than the
        tangent (max |Δθ|): the next tick starts from the parabola only then."""
        if self._predictions is None:
            self._parabola_won = False
            return
        tangent, parabola = self._predictions
        self._parabola_won = bool(kernels.closer_kernel(parabola, tangent, np.ascontiguousarray(theta)))

    def _iterate(
        self, theta: np.ndarray, L: np.ndarray, F: np.ndarray, frame: str, budget: int, tol: float
    ) -> tuple[np.ndarray, StaticsTerms, float, int, bool]:
        p = self.params
        lim = p.joint_limit
        geo = self._geometry
        if geo is None or geo.theta is not theta:
            geo = self._configuration(theta)
            theta = geo.theta
        terms = self._terms(geo, L, F, frame, with_stiffness=False)
        res = self._residual(terms.moments, theta)
        if not np.isfinite(res):
            raise ValueError("the model is not finite at the warm start")
        conservative = frame == "base" and self.model.conservative
        energy = None  # U at θ, computed when a step first needs it
        radius = self._radius
        loaded = bool(F.any() or p.has_gravity)
        it, degraded, shifted = 0, False, False
        last_H = None  # the Hessian of the last QP (at θ, or where its accepted step began)
        # every tick takes a Newton step first (the same work every tick, and the predicted
        # start is never the estimate); only without a tip test can the start be one
        settle_at_start = math.isinf(self.tip_tolerance)
        self.unstable = False
        settled = False
        while it < budget:
            if (res <= tol and (it > 0 or settle_at_start)
                    and self._tip_settled(geo, terms, F, frame, theta, last_H)):
                settled = True
                # converged: a load can make this a saddle of U (buckling); the last QP's
                # Hessian vouches for stability unless it needed a shift or there was none
                if not loaded or (last_H is not None and not shifted):
                    break
                terms = self._stiffened(geo, terms, F, frame)
                v = self._qp.unstable_direction(terms.jacobian, theta, lim)
                if v is None:
                    break
                it += 1
                self.unstable = True
                geo = self._configuration(np.clip(theta + ESCAPE_STEP * v / np.abs(v).max(), -lim, lim), geo)
                theta = geo.theta
                terms = self._terms(geo, L, F, frame, with_stiffness=False)
                res = self._residual(terms.moments, theta)
                energy = None
                last_H = None  # its factorisation was of the slot the escape refilled
                settled = False
                continue
            it += 1
            terms = self._stiffened(geo, terms, F, frame)
            found = self._step(geo, terms, L, theta, radius)
            if found is None:
                degraded = True
                break
            step, model_moments, H, curvature, shifted = found
            last_H = H
            trial_geo = self._configuration(theta + step, keep=geo)
            trial = trial_geo.theta
            trial_terms = self._terms(trial_geo, L, F, frame, with_stiffness=False)
            trial_res = self._residual(trial_terms.moments, trial)
            if not np.isfinite(trial_res):
                degraded = True
                break
            # a step from a start within the tolerance to a point within it needs no energy
            # test (round-off can keep it from halving the residual)
            polish = res <= tol and trial_res <= tol
            if conservative and trial_res > 0.5 * res and not polish:
                # a step that did not halve the residual faces a trust-region test on the
                # energy: keep it if it achieved a fair share of the decrease the quadratic
                # model promised, shrink the region otherwise
                if energy is None:
                    energy = potential_at(self.model, geo, L, F)
                trial_energy = potential_at(self.model, trial_geo, L, F)
                promised = float(model_moments @ step) - 0.5 * curvature
                noise = 1e-13 * (abs(energy) + 1e-12)  # round-off in U
                if energy - trial_energy < 0.1 * promised - noise:
                    radius = max(float(np.abs(step).max()) / 4, 1e-6)
                    continue
                energy = trial_energy
            theta, geo, terms, res = trial, trial_geo, trial_terms, trial_res
            radius = min(2 * radius, self.trust_radius)
            self.unstable = False
        for _ in range(0 if settled or degraded or shifted or last_H is None else CHORD_STEPS):
            # the budget is spent: the check's Newton correction, by the last factorisation
            # (a chord step: no new K, no factorisation), taken while it lowers the residual
            # and the tip is not yet within its tolerance
            correction = self._newton_correction(terms, theta, last_H)
            if res <= tol and self._tip_moved(geo, correction) <= self.tip_tolerance:
                break
            chord_geo = self._configuration(np.clip(theta + correction, -lim, lim), keep=geo)
            chord_terms = self._terms(chord_geo, L, F, frame, with_stiffness=False)
            chord_res = self._residual(chord_terms.moments, chord_geo.theta)
            if chord_res > res:
                break
            theta, geo, terms, res = chord_geo.theta, chord_geo, chord_terms, chord_res
        self._geometry = geo
        self._radius = radius
        return theta, terms, res, it, degraded

    @staticmethod
    def _tip_moved(geo: Geometry, step: np.ndarray) -> float:
        """|Jᵀδ| (m): how far step δ moves the tip, to first order."""
        moved = geo.tip_jacobian.T @ step
        return math.sqrt(float(moved @ moved))  # = np.linalg.norm, faster

    def _tip_settled(
        self, geo: Geometry, terms: StaticsTerms, F: np.ndarray, frame: str, theta: np.ndarray,
        H: Hessian | np.ndarray | None,
    ) -> bool:
        """Whether the tip the next Newton step would move, |Jᵀ H⁻¹ M|, is within
        `tip_tolerance`: a residual within the tolerance leaves a long, compliant robot's tip
        further from its equilibrium than a short one's.  H is the last QP's Hessian (solved
        with its factorisation, no new one), or (none this tick) the current one."""
        if math.isinf(self.tip_tolerance):
            return True
        if H is None:
            held = self._held(terms.moments, theta)
            H = self._qp.hessian(self._stiffened(geo, terms, F, frame).jacobian, held)[0]
        return self._tip_moved(geo, self._newton_correction(terms, theta, H)) <= self.tip_tolerance

    def _newton_correction(
        self, terms: StaticsTerms, theta: np.ndarray, H: Hessian | np.ndarray
    ) -> np.ndarray:
        """The next Newton step H⁻¹M (rad) with the joints on their stops held, solved with
        H's factorisation (no new one)."""
        return self._qp.newton_step(H, terms.moments, self._held(terms.moments, theta))

    def _step(
        self, geo: Geometry, terms: StaticsTerms, L: np.ndarray, theta: np.ndarray, radius: float
    ) -> tuple[np.ndarray, np.ndarray, Hessian | np.ndarray, float, bool] | None:
        """The QP step δ from θ and the model it minimised: (δ, model M, the convexified H,
        δᵀHδ, whether H needed a shift), or None if the QP failed.

        A cable whose linearised tension T_pre + k(l + Gᵀδ - L) changes sign over the step
        is re-modelled on the side of the kink it ends on (`tension_switch`) and the QP
        solved again, at most ACTIVE_SET_ROUNDS times: otherwise a slack cable that the step
        makes taut is missing from H, the step overshoots and the energy test rejects it.
        """
        lo, hi, T_lin, taut = self._step_frame(geo, terms, L, theta, radius)
        M, K = terms.moments, terms.jacobian
        for _ in range(ACTIVE_SET_ROUNDS):
            found = self._qp.solve(K, M, lo, hi, self._held(M, theta))
            if found is None:
                return None
            step, H, curvature, shifted, iterations = found
            self._qp_solves += 1
            self._qp_iterations += iterations
            crossing, ends_taut = self._cables_crossing(T_lin, step, geo, taut)
            if not crossing:
                break
            taut = ends_taut
            dM, dK = tension_switch(self.model, geo, terms, L, taut, self.state)
            M, K = terms.moments + dM, terms.jacobian + dK
        return step, M, H, curvature, shifted


def solve_equilibrium(
    p: RobotParams,
    L: np.ndarray,
    F: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    frame: str = "base",
    effects: Effects = NOMINAL,
    tolerance: float = EQUILIBRIUM_TOLERANCE,
    max_iterations: int = 200,
    slide: np.ndarray | None = None,
    step: str | None = None,
) -> Estimate:
    """The stable equilibrium reached from `theta0` (default: the kinematic guess).

    Iterates the SQP until max |M| < `tolerance` N·m; status "ok", else
    "not_converged" (or "degraded" on a numerical failure).  `step` names the QP solver
    (`STEPS`; by default the structured one, the dense one without numba).
    """
    est = Estimator(p, effects, theta0, max_iterations, tolerance, tolerance, step=step)
    return est.update(L, F, frame, slide=slide)
