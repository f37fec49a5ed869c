"""One real-time tick: free functions over a `Model`, a `Workspace` and a `TickState`.

The split is Pinocchio's: the `Model` (robot and effect units) is immutable, the
`Workspace` (statics and step QP solver, `solver.workspace`) is preallocated data the
algorithms write into, and the `TickState` is everything one tick hands to the next:

    TickState: θ (the warm start), the last inputs, the motion and the two predictions of
               the predictor, the last factorisation (its solve), the trust radius, each
               effect unit's own state (friction's slides), the friction-free model's state

    tick(model, ws, state, settings, L, F)  ->  Estimate        (`state` updated in place)
      1. the effect units follow the command (`State.advance`; friction's "holes" rule
         first ticks the friction-free model, `Model.free`, beside this one)
      2. the start: the last estimate moved along the equilibrium path (`predicted_start`)
      3. SQP iterations (`sqp_iterations`): each a step QP (`qp_step`, `steps`; rounds on the
         cables' kink), a trust-region energy test, a tip test; then chord steps
      4. the units take in the equilibrium (`State.settle`); the Estimate

`snapshot` and `restored` take and put it back exactly (with the step QP solvers' warm
starts): after a restore the next tick computes what it would have computed had the ticks
in between never happened.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import kernels
from .cables import span_terms
from .geometry import Geometry
from .kinematics import is_pan, tip_quaternion
from .model import Model, State
from .params import RobotParams
from .statics import StaticsTerms, check_frame, check_vector, potential_at, tension_switch
from .steps import StepResult
from .structured import Hessian
from .workspace import Workspace

#: max |M| (N·m) below which `solve_equilibrium` stops.
EQUILIBRIUM_TOLERANCE = 1e-9
#: max |M| (N·m) below which a real-time tick reports status "ok".
TICK_TOLERANCE = 1e-6
#: the tip error a tick stops at, relative to the robot's length (`TickSettings.tip_tolerance`)
TIP_TOLERANCE = 2e-7
#: the trust radius Δ (rad) at the start and at most (`TickSettings.trust_radius`)
TRUST_RADIUS = 0.15
#: the trust radius (rad) a rejected step shrinks it to at least
SMALLEST_RADIUS = 1e-6
#: largest joint move (rad) of the step that leaves an unstable equilibrium (buckling).
ESCAPE_STEP = 0.02
#: QP solves per SQP step at most, re-modelling the cables that the step takes across the
#: slack/taut kink of their tension (an active-set iteration on max(0, ·)).
ACTIVE_SET_ROUNDS = 3
#: chord steps at most when a tick's budget is spent before its tip test passes (each one
#: configuration, residual and solve with the last factorisation: no K, no LDLᵀ).
CHORD_STEPS = 3
#: the share of the quadratic model's promised energy decrease a step must achieve
FAIR_SHARE = 0.1
#: the relative round-off of the potential energy U that the energy test allows for
ENERGY_ROUND_OFF = 1e-13

#: the predictor's last change of the inputs when there is none to extrapolate
_NO_MOTION = np.zeros(7)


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


@dataclass(frozen=True)
class TickSettings:
    """How far a tick goes: at most `max_iterations` SQP steps; it stops when max |M| <=
    `tolerance` (N·m) and the next Newton step would move the tip by at most
    `tip_tolerance` (m); status "ok" when max |M| <= `ok_tolerance`; the trust radius
    `trust_radius` (rad) at most."""

    max_iterations: int = 2
    tolerance: float = TICK_TOLERANCE
    ok_tolerance: float = TICK_TOLERANCE
    trust_radius: float = TRUST_RADIUS
    tip_tolerance: float = TIP_TOLERANCE

    @classmethod
    def of(cls, p: RobotParams, max_iterations: int = 2, tolerance: float = TICK_TOLERANCE,
           ok_tolerance: float = TICK_TOLERANCE, trust_radius: float = TRUST_RADIUS,
           tip_tolerance: float | None = None) -> TickSettings:
        """Settings for robot `p`; `tip_tolerance` None: `TIP_TOLERANCE` of its length.
        ValueError unless `max_iterations` >= 1."""
        if max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")
        tip = TIP_TOLERANCE * p.straight_tip_z if tip_tolerance is None else tip_tolerance
        return cls(int(max_iterations), float(tolerance), float(ok_tolerance), float(trust_radius),
                   float(tip))


@dataclass
class TickState:
    """What one tick hands to the next (module docstring).  The arrays it holds are never
    changed in place (a tick replaces them), so `copy` shares them; the effect units' state
    is copied.  `geometry` and `terms` are the workspace's data at θ for the last inputs
    (views on it on the compiled path): a copy leaves them out and `restored` rebuilds them."""

    #: the effect units' state (`model.State`)
    units: State
    #: the trust radius Δ (rad): shrunk by a rejected step, doubled by an accepted one
    radius: float
    #: the last estimate θ (rad), the warm start; None before the first tick
    theta: np.ndarray | None = None
    #: the last tick's inputs as the robot got them: cable lengths L (4,) m, tip force F (3,) N
    L: np.ndarray | None = None
    F: np.ndarray | None = None
    #: u = (L, F/k) of the last tick, the predictor's coordinates of the inputs
    inputs: np.ndarray | None = None
    #: the force frame of the last tick
    frame: str = "base"
    #: the last tick's change of θ and of u (None: no motion to extrapolate)
    motion: tuple[np.ndarray, np.ndarray] | None = None
    #: this tick's two predictions (tangent, parabola), when both were made
    predictions: tuple[np.ndarray, np.ndarray] | None = None
    #: whether the parabola came closer than the tangent at the last tick
    parabola_won: bool = False
    #: b ↦ H⁻¹b by the last QP's factorisation at the last estimate (the predictor's solve)
    tangent: Callable[[np.ndarray], np.ndarray] | None = None
    #: True when the last tick ended on an equilibrium that is not a minimum of U
    unstable: bool = False
    #: the state of the friction-free model's tick (`Model.free`), None without one
    free: TickState | None = None
    #: the configuration terms and statics at θ for the last inputs (workspace data)
    geometry: Geometry | None = None
    terms: StaticsTerms | None = None

    @classmethod
    def new(cls, model: Model, settings: TickSettings, theta0: np.ndarray | None = None) -> TickState:
        """The state before the first tick: start from `theta0` (clipped to the joint
        limits) or, when None, the kinematic guess of the first command."""
        p = model.params
        if theta0 is not None:
            theta0 = np.clip(check_vector("theta0", theta0, p.n_joints), -p.joint_limit, p.joint_limit)
        free = None if model.free is None else cls.new(model.free, settings, theta0)
        return cls(State(model), settings.trust_radius, theta0, free=free)

    def copy(self) -> TickState:
        """An independent copy (the workspace data left out: `relinked` rebuilds it)."""
        out = object.__new__(TickState)  # dataclasses.replace costs 3x this, on every snapshot
        out.__dict__.update(self.__dict__)
        out.units = self.units.copy()
        out.free = None if self.free is None else self.free.copy()
        out.geometry = out.terms = None
        return out


def relinked(ws: Workspace, saved: TickState) -> TickState:
    """A state to tick on from `saved` (a `TickState.copy`; it stays usable), with its
    workspace data rebuilt at θ for the last inputs: the statics are deterministic, so they
    are those the last tick ended with (for units whose `settle` leaves their statics as
    they were, as every unit's does now)."""
    state = saved.copy()
    if state.theta is not None and state.L is not None:
        geo = ws.statics.configuration(state.theta)
        state.geometry = geo
        state.terms = ws.statics.terms(geo, state.L, state.F, state.frame, state.units)
    if state.free is not None:
        state.free = relinked(ws.free, state.free)
    return state


@dataclass(frozen=True)
class Snapshot:
    """A tick's state (`TickState.copy`) and where the step QP solvers of its workspace and
    of the friction-free one start their next QP (`Step.warm_start`)."""

    state: TickState
    qp_starts: tuple[Any, ...]


def _workspaces(ws: Workspace | None) -> list[Workspace]:
    return [] if ws is None else [ws, *_workspaces(ws.free)]


def snapshot(ws: Workspace, state: TickState) -> Snapshot:
    """An independent copy of everything the next tick on (`ws`, `state`) depends on."""
    return Snapshot(state.copy(), tuple(w.step.warm_start() for w in _workspaces(ws)))


def restored(ws: Workspace, snap: Snapshot) -> TickState:
    """The state to tick on after putting back `snap` (a `snapshot` on `ws`; it stays
    usable): the next ticks are those that would have followed it."""
    for w, start in zip(_workspaces(ws), snap.qp_starts, strict=True):
        w.step.resume(start)
    return relinked(ws, snap.state)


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


class TickCount:
    """A tick's step QPs and their iterations (`Estimate.qp_solves`, `qp_iterations`)."""

    __slots__ = ("qp_iterations", "qp_solves")

    def __init__(self) -> None:
        self.qp_solves = self.qp_iterations = 0


def tick(
    model: Model, ws: Workspace, state: TickState, settings: TickSettings, L: np.ndarray,
    F: np.ndarray | None = None, frame: str = "base", slide: np.ndarray | None = None,
) -> Estimate:
    """One control tick: at most `settings.max_iterations` SQP steps from the predicted
    start, `state` updated in place.

    L: cable commands (4,) m; F: tip force (3,) N in `frame`, as recorded (the model's
    input-side effects turn them into what the robot gets); `slide` ((4,) or (2n-1, 4)):
    friction's sliding directions, when the caller knows them better than the units'
    own inference from the command stream.  Returns the best estimate reached; on a
    numerical failure the last good state is kept and the status says "degraded".
    Invalid input raises ValueError and leaves `state` as it was.
    """
    t0 = time.perf_counter()
    p = model.params
    L = np.ascontiguousarray(check_vector("cable lengths", L, 4))
    F = np.zeros(3) if F is None else np.ascontiguousarray(check_vector("tip force", F, 3)).copy()
    check_frame(frame)
    saved = state.copy() if (model.stateful or slide is not None) else None
    try:
        if slide is not None:
            state.units.set(slide=slide)
        elif state.free is None:
            state.units.advance(L)
        else:
            free = tick(model.free, ws.free, state.free, settings, L, F, frame)
            state.units.advance(L, (free.joint_angles, free.tensions))
        L, F = model.inputs(L, F)
        inputs = np.concatenate([L, F / p.k])  # a force F acts like a cable length change F/k
        last = state.theta
        theta = kinematic_guess(p, L) if last is None else predicted_start(p, state, last, inputs, frame)
        count = TickCount()
        factorisations = int(ws.step.factorisations[0])
        theta, geo, terms, res, it, degraded = sqp_iterations(
            model, ws, state, settings, theta, L, F, frame, count)
    except ValueError:
        _put_back(ws, state, saved)
        raise
    if last is not None and state.inputs is not None and not degraded:
        state.motion = (theta - last, inputs - state.inputs)
    else:  # no motion to extrapolate after a first or failed tick
        state.motion = None
    _judge_predictions(state, theta)
    state.theta, state.L, state.F, state.inputs, state.frame = theta.copy(), inputs[:4], F, inputs, frame
    state.geometry, state.terms = geo, terms
    state.tangent = ws.step.last_factor() if count.qp_solves and not degraded else None
    state.units.settle(geo, terms.tensions)
    converged = res <= settings.ok_tolerance and not state.unstable
    status = "degraded" if degraded else ("ok" if converged else "not_converged")
    fk = terms.frames
    return Estimate(
        theta.copy(), fk.tip.copy(), fk.tip_rotation.copy(), fk.markers.copy(),
        terms.tensions.copy(), terms.moments.copy(), res, it, status, time.perf_counter() - t0,
        count.qp_solves, count.qp_iterations, int(ws.step.factorisations[0]) - factorisations,
    )


def _put_back(ws: Workspace, state: TickState, saved: TickState | None) -> None:
    """After a failed tick: `state` as it was before (`saved`, or, when nothing but the
    workspace changed, with its workspace data rebuilt)."""
    fresh = relinked(ws, state if saved is None else saved)
    for field in dataclasses.fields(TickState):
        setattr(state, field.name, getattr(fresh, field.name))


def predicted_start(
    p: RobotParams, state: TickState, theta: np.ndarray, inputs: np.ndarray, frame: str
) -> np.ndarray:
    """The tick's start: the last estimate θ_k moved along the equilibrium path to the new
    inputs u (L, F/k) by its tangent, dθ = H⁻¹ ∂M/∂u du, plus the last estimate's own
    residual H⁻¹M_k, solved with the last tick's factorisation (no new one).  When u
    moves along the same line as in the last tick (du = s·du_k), the path can be taken
    as the parabola through θ_(k-1) with that tangent at θ_k
    (`kernels.predictor_rhs_kernel`):

        θ = θ_k + H⁻¹(M_k (1 - s²) + ∂M/∂u (du + s² du_k)) - s² (θ_k - θ_(k-1)),

    O(du³) from the equilibrium where the path is smooth; it is the start when it came
    closer than the tangent to the last tick's estimate (not so on the first ticks from
    rest of a long robot, where the path is far from any parabola); the tangent alone is
    O(du²).  Sets `state.predictions` for `_judge_predictions`."""
    state.predictions = None
    if state.tangent is None or state.inputs is None or frame != state.frame:
        return theta
    geo, terms = state.geometry, state.terms
    d_theta, d_last = (None, _NO_MOTION) if state.motion is None else state.motion
    n = theta.shape[0]
    rhs_tangent, rhs_parabola = np.empty(n), np.empty(n)
    s2 = kernels.predictor_rhs_kernel(
        inputs - state.inputs, d_last, np.ascontiguousarray(geo.dg),
        np.ascontiguousarray(geo.tip_jacobian), np.ascontiguousarray(geo.frames.tip_rotation),
        terms.tensions, terms.moments, p.k, frame == "tip", rhs_tangent, rhs_parabola)
    predicted = theta + state.tangent(rhs_tangent)
    if s2:
        parabola = theta + state.tangent(rhs_parabola) - s2 * d_theta
        state.predictions = (predicted, parabola)
        if state.parabola_won:
            predicted = parabola
    if not np.isfinite(predicted).all():
        return theta
    lim = p.joint_limit
    return np.minimum(np.maximum(predicted, -lim), lim)  # np.clip, cheaper


def _judge_predictions(state: TickState, theta: np.ndarray) -> None:
    """Remember whether the parabola came closer to this tick's estimate θ than the
    tangent (max |Δθ|): the next tick starts from the parabola only then."""
    if state.predictions is None:
        state.parabola_won = False
        return
    tangent, parabola = state.predictions
    state.parabola_won = bool(kernels.closer_kernel(parabola, tangent, np.ascontiguousarray(theta)))


def sqp_iterations(
    model: Model, ws: Workspace, state: TickState, settings: TickSettings, theta: np.ndarray,
    L: np.ndarray, F: np.ndarray, frame: str, count: TickCount,
) -> tuple[np.ndarray, Geometry, StaticsTerms, float, int, bool]:
    """The SQP from θ for the inputs the robot gets, L (m) and F (N) in `frame`: (θ, its
    configuration terms and statics, max |M|, iterations, whether a numerical failure
    stopped it).  Reads and updates `state.radius` and `state.unstable`.

    Every tick takes a Newton step first (the same work every tick, and the predicted start
    is never the estimate).  A step that does not halve the residual faces a trust-region
    test on the energy (conservative models); a converged point under a load is checked
    for a saddle of U (buckling) and left along its unstable mode; a budget spent before
    the tip test passes ends with up to `CHORD_STEPS` chord steps."""
    statics, step = ws.statics, ws.step
    p, units = model.params, state.units
    lim, tol = p.joint_limit, settings.tolerance
    geo = statics.configuration(theta)
    theta = geo.theta
    terms = statics.terms(geo, L, F, frame, units)
    res = statics.residual(terms.moments, theta)
    if not np.isfinite(res):
        raise ValueError("the model is not finite at the warm start")
    conservative = frame == "base" and model.conservative
    energy = None  # U at θ, computed when a step first needs it
    radius = state.radius
    loaded = bool(F.any() or p.has_gravity)
    it, degraded, shifted = 0, False, False
    last_H = None  # the Hessian of the last QP (at θ, or where its accepted step began)
    state.unstable = False
    settled = False
    while it < settings.max_iterations:
        if res <= tol and it > 0 and _tip_settled(ws, settings, geo, terms, F, frame, theta, last_H,
                                                 units):
            settled = True
            # converged: a load can make this a saddle of U (buckling); the last QP's
            # Hessian vouches for stability unless it needed a shift or there was none
            if not loaded or (last_H is not None and not shifted):
                break
            terms = statics.stiffened(geo, terms, F, frame, units)
            v = step.unstable_direction(terms.stiffness, theta, lim)
            if v is None:
                break
            it += 1
            state.unstable = True
            geo = statics.configuration(np.clip(theta + ESCAPE_STEP * v / np.abs(v).max(), -lim, lim), geo)
            theta = geo.theta
            terms = statics.terms(geo, L, F, frame, units)
            res = statics.residual(terms.moments, theta)
            energy = None
            last_H = None  # its factorisation was of the slot the escape refilled
            settled = False
            continue
        it += 1
        terms = statics.stiffened(geo, terms, F, frame, units)
        found = qp_step(model, ws, geo, terms, L, theta, radius, units, count)
        if found is None:
            degraded = True
            break
        qp, model_moments = found
        shifted = qp.shifted
        last_H = qp.hessian
        trial_geo = statics.configuration(theta + qp.step, keep=geo)
        trial = trial_geo.theta
        trial_terms = statics.terms(trial_geo, L, F, frame, units)
        trial_res = statics.residual(trial_terms.moments, trial)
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
                energy = potential_at(model, geo, L, F)
            trial_energy = potential_at(model, trial_geo, L, F)
            promised = float(model_moments @ qp.step) - 0.5 * qp.curvature
            noise = ENERGY_ROUND_OFF * (abs(energy) + 1e-12)
            if energy - trial_energy < FAIR_SHARE * promised - noise:
                radius = max(float(np.abs(qp.step).max()) / 4, SMALLEST_RADIUS)
                continue
            energy = trial_energy
        theta, geo, terms, res = trial, trial_geo, trial_terms, trial_res
        radius = min(2 * radius, settings.trust_radius)
        state.unstable = False
    for _ in range(0 if settled or degraded or shifted or last_H is None else CHORD_STEPS):
        # the budget is spent: the check's Newton correction, by the last factorisation
        # (a chord step: no new K, no factorisation), taken while it lowers the residual
        # and the tip is not yet within its tolerance
        correction = _newton_correction(ws, terms, theta, last_H)
        if res <= tol and _tip_moved(geo, correction) <= settings.tip_tolerance:
            break
        chord_geo = statics.configuration(np.clip(theta + correction, -lim, lim), keep=geo)
        chord_terms = statics.terms(chord_geo, L, F, frame, units)
        chord_res = statics.residual(chord_terms.moments, chord_geo.theta)
        if chord_res > res:
            break
        theta, geo, terms, res = chord_geo.theta, chord_geo, chord_terms, chord_res
    state.radius = radius
    return theta, geo, terms, res, it, degraded


def _tip_moved(geo: Geometry, step: np.ndarray) -> float:
    """|Jᵀδ| (m): how far step δ moves the tip, to first order."""
    moved = geo.tip_jacobian.T @ step
    return math.sqrt(float(moved @ moved))  # = np.linalg.norm, faster


def _tip_settled(
    ws: Workspace, settings: TickSettings, geo: Geometry, terms: StaticsTerms, F: np.ndarray,
    frame: str, theta: np.ndarray, H: Hessian | None, units: State,
) -> bool:
    """Whether the tip the next Newton step would move, |Jᵀ H⁻¹ M|, is within the tip
    tolerance: a residual within the tolerance leaves a long, compliant robot's tip
    further from its equilibrium than a short one's.  H is the last QP's Hessian (solved
    with its factorisation, no new one), or (none this tick) the current one."""
    if H is None:
        held = ws.statics.held(terms.moments, theta)
        H = ws.step.hessian(ws.statics.stiffened(geo, terms, F, frame, units).stiffness, held)[0]
    return _tip_moved(geo, _newton_correction(ws, terms, theta, H)) <= settings.tip_tolerance


def _newton_correction(ws: Workspace, terms: StaticsTerms, theta: np.ndarray, H: Hessian) -> np.ndarray:
    """The next Newton step H⁻¹M (rad) with the joints on their stops held, solved with
    H's factorisation (no new one)."""
    return ws.step.newton_step(H, terms.moments, ws.statics.held(terms.moments, theta))


def qp_step(
    model: Model, ws: Workspace, geo: Geometry, terms: StaticsTerms, L: np.ndarray,
    theta: np.ndarray, radius: float, units: State, count: TickCount | None = None,
) -> tuple[StepResult, np.ndarray] | None:
    """The QP step from θ and the moments of the model it minimised, or None if the QP
    failed.

    A cable whose linearised tension T_pre + k(l + Gᵀδ - L) changes sign over the step
    is re-modelled on the side of the kink it ends on (`tension_switch`) and the QP
    solved again, at most ACTIVE_SET_ROUNDS times: otherwise a slack cable that the step
    makes taut is missing from H, the step overshoots and the energy test rejects it.
    """
    statics = ws.statics
    count = TickCount() if count is None else count
    lo, hi, T_lin, taut = statics.step_frame(geo, terms, L, theta, radius)
    M, K = terms.moments, terms.stiffness
    for _ in range(ACTIVE_SET_ROUNDS):
        qp = ws.step.solve(K, M, lo, hi, statics.held(M, theta))
        if qp is None:
            return None
        count.qp_solves += 1
        count.qp_iterations += qp.iterations
        crossing, ends_taut = statics.cables_crossing(T_lin, qp.step, geo, taut)
        if not crossing:
            break
        taut = ends_taut
        dM, dK = tension_switch(model, geo, terms, L, taut, units)
        M, K = terms.moments + dM, terms.stiffness + dK
    return qp, M
