"""One replay of a recording through a model with fitted effects, and its parameter
sensitivities.

A *model* is the robot file plus a set of effects, each a real term of the statics
with a few parameters π (SI units; `parameters`).  For one value of π the recording is
replayed by continuation: every sample's equilibrium M(θ; L, F, π) = 0 is solved by a
projected Newton iteration warm-started from the previous sample.  At the equilibrium
the implicit function theorem gives the parameter sensitivity

    dθ*/dπ = -K_ff⁻¹ · ∂M_f/∂π      (free joints f; joints resting on a limit stay put)

and the predicted measurements follow by the chain rule (tip J_tip·dθ*/dπ, markers,
tensions k·∂l/∂θ·dθ*/dπ + ∂T/∂π), so one replay gives the residual and its
Jacobian and a Levenberg-Marquardt step on π costs one pass.  ∂M/∂π and ∂T/∂π come
from finite differences of the cheap per-input part of the statics
(`statics.combine_terms`), never from a second copy of the physics.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..effects import SLIDE_RULES, SLIP_LENGTH, advance_slide, new_slide_state, unit_of_key
from ..kinematics import cross
from ..model import Model, State
from ..params import RobotParams
from ..recording import Recording
from ..sqp import Estimator, joints_on_stops, moment_residual
from ..statics import (
    Geometry,
    StaticsTerms,
    combine_terms,
    configuration_terms,
    joint_unit_moments,
    shares_geometry,
    with_stiffness_terms,
)
from .parameters import CANDIDATES, build

#: moment tolerance of the continuation solves (N·m).
MOMENT_TOLERANCE = 1e-10
#: SQP iterations allowed per sample of a replay
REPLAY_ITERATIONS = 40
#: Newton steps allowed per sample of a non-conservative model's replay, and the largest
#: joint step (rad) one may take (the SQP's trust radius), before the SQP takes over
NEWTON_STEPS = 8
NEWTON_RADIUS = 0.15


def slide_directions(
    L: np.ndarray, p: RobotParams | None = None, theta: np.ndarray | None = None,
    tensions: np.ndarray | None = None, slip: float = SLIP_LENGTH,
) -> np.ndarray:
    """Sliding directions at every sample of commands L (N,4) m, +1 hauled in, -1 paid
    out, 0 before a cable first moves, by the rule the live estimator follows
    (`effects.advance_slide`, slip length `slip` m):

    - "command" rule, without `theta`: one per cable from the command change, (N,4);
    - "holes" rule, with the friction-free equilibria θ (N,n) and tensions (N,4) of robot
      `p` (the nominal model's replay): one per hole and cable, (N,2n-1,4).
    """
    rule = SLIDE_RULES[1] if theta is None else SLIDE_RULES[0]
    state = new_slide_state(0 if p is None else p.n_joints, rule)
    out = np.empty((L.shape[0], *state.slide.shape))
    for k in range(L.shape[0]):
        free = None if theta is None else (theta[k], tensions[k])
        advance_slide(p, state, L[k], rule, slip, free)
        out[k] = state.slide
    return out




def configurations(p: RobotParams) -> Callable[[np.ndarray], Geometry]:
    """`statics.configuration_terms` of robot `p` at θ, compiled where the kernels run (the
    result is then valid until the next call)."""
    if kernels.available():
        return kernels.CompiledWorkspace(Model(p)).configuration
    return lambda theta: configuration_terms(p, theta)


def newton_equilibrium(
    model: Model, state: State, L: np.ndarray, F: np.ndarray, theta: np.ndarray,
    configuration: Callable[[np.ndarray], Geometry], tolerance: float = MOMENT_TOLERANCE,
) -> tuple[Geometry, StaticsTerms] | None:
    """The equilibrium M(θ*) = 0 (max |M| <= `tolerance` N·m, joints pushed into a stop held
    there) by Newton's method on the full K = ∂M/∂θ from a warm start θ (rad), for the
    inputs the robot gets L (m), F (N, base frame) in `state`; its configuration terms
    (`configuration`, from `configurations`) and statics with K.  None when a step does not
    lower the residual, is longer than `NEWTON_RADIUS`, or ends on a loaded equilibrium that
    is not a minimum of the energy's symmetric part (the SQP decides those).

    Why: the SQP's step minimises a quadratic with H = -sym(K), which is Newton's step only
    for a conservative model.  With friction K is not symmetric and the SQP converges
    linearly (about 30× per step, 5-7 steps to 1e-10 N·m); Newton converges quadratically
    to the same equilibrium from the nearby start a replay has.
    """
    p = model.params
    lim = p.joint_limit
    last = np.inf
    for _ in range(NEWTON_STEPS + 1):
        geo = configuration(theta)
        terms = combine_terms(model, geo, L, F, "base", state, with_stiffness=False)
        res = moment_residual(terms.moments, theta, lim)
        if not res < last:
            return None
        terms = with_stiffness_terms(model, geo, terms, F, "base", state)
        free = ~joints_on_stops(terms.moments, theta, lim)
        Kf = terms.stiffness.dense()[np.ix_(free, free)]
        if res <= tolerance:
            if F.any() or p.has_gravity:  # a load can make it a saddle (buckling)
                H = -0.5 * (Kf + Kf.T)
                floor = 1e-6 * max(float(np.trace(H)) / max(H.shape[0], 1), 1e-9)
                try:
                    np.linalg.cholesky(H - floor * np.eye(H.shape[0]))
                except np.linalg.LinAlgError:
                    return None
            return geo, terms
        last = res
        step = np.zeros_like(theta)
        try:
            step[free] = -np.linalg.solve(Kf, terms.moments[free])
        except np.linalg.LinAlgError:
            return None
        if not np.abs(step).max() <= NEWTON_RADIUS:
            return None
        theta = np.clip(theta + step, -lim, lim)
    return None


def joint_terms_only(model: Model, other: Model) -> bool:
    """True when `other` differs from `model` only in values of effect units that add a
    moment at each joint and touch neither the inputs, the cables nor a state (a joint
    stiffness): M changes by their joint terms alone and the tensions not at all."""
    if other.params != model.params:
        return False
    a, b = model.effects.values, other.effects.values
    for key in a.keys() | b.keys():
        if a.get(key) != b.get(key):
            unit = unit_of_key(key)
            if not unit.has_joint_terms or unit.transforms_inputs or unit.has_span_law or unit.stateful:
                return False
    return True


def warm_starts(theta: np.ndarray, idx: np.ndarray, theta_idx: np.ndarray) -> np.ndarray:
    """Starting points (N,n) rad for replaying on every sample a model whose equilibria at
    samples `idx` are `theta_idx`: the equilibria `theta` (N,n) of another model (the
    nominal one) moved by the change at those samples, interpolated linearly between them
    (so the replay follows the other model's branch from closer than its equilibria)."""
    k = np.arange(theta.shape[0])
    change = theta_idx - theta[idx]
    return theta + np.column_stack([np.interp(k, idx, change[:, j]) for j in range(theta.shape[1])])


@dataclass
class Channels:
    """What the model predicts per sample: tip (N,3), markers (N,n,3), tensions (N,4), θ (N,n)."""

    tip: np.ndarray
    markers: np.ndarray
    tensions: np.ndarray
    theta: np.ndarray


def inputs_at(data: Recording, idx: np.ndarray, delay: float) -> tuple[np.ndarray, np.ndarray]:
    """Commands L (m) and forces F (N) at times t[idx] - τ, linear in the recording."""
    if delay <= 0:
        return data.L[idx], data.F[idx]
    tq = data.t[idx] - delay
    L = np.column_stack([np.interp(tq, data.t, data.L[:, j]) for j in range(4)])
    F = np.column_stack([np.interp(tq, data.t, data.F[:, j]) for j in range(3)])
    return L, F


@dataclass
class Replay:
    """Predictions and, when asked, their derivatives d(prediction)/dπ."""

    channels: Channels
    d_tip: np.ndarray | None = None  # (N,3,P)
    d_markers: np.ndarray | None = None  # (N,n,3,P)
    d_tensions: np.ndarray | None = None  # (N,4,P)


def replay(
    p: RobotParams,
    names: Sequence[str],
    values: np.ndarray,
    data: Recording,
    idx: np.ndarray,
    slide: np.ndarray,
    jacobian: bool = False,
    want_markers: bool = False,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Replay:
    """Replay samples `idx` (in order) of `data` through the model by continuation.

    slide (N_all,4): sliding directions of every recorded sample (`slide_directions`).
    With `jacobian`, the derivatives of tip, markers and tensions (what the load cells read,
    `Model.tension_reading`) with respect to π.  The time since the recording's start is
    every sample's `elapsed` state (the discovered drifts).
    `theta_start` (len(idx), n): per-sample starting points (a previous replay's
    equilibria, so a parameter change is tracked on the same branch); default: the
    previous sample's equilibrium.
    """
    var = build(p, names, values)
    q = var.params
    n, N, P = q.n_joints, idx.shape[0], values.shape[0]
    L_all, F_all = inputs_at(data, idx, var.effects.time_delay)
    elapsed = data.t[idx] - data.t[0]
    # the bumped models for ∂M/∂π, ∂T/∂π by finite differences: model, its state, recorded
    # inputs, step, whether it shares the configuration terms of `var`, whether it differs
    # in joint terms alone (then only those are differenced)
    bumped: list[tuple[Model, State, np.ndarray, np.ndarray, float, bool, bool]] = []
    if jacobian:
        steps = np.concatenate([CANDIDATES[nm].steps_for(p.n_joints) for nm in names])
        for a in range(P):
            v2 = values.copy()
            v2[a] += steps[a]
            var2 = build(p, names, v2)
            L2, F2 = inputs_at(data, idx, var2.effects.time_delay)
            bumped.append((var2, State(var2), L2, F2, steps[a], shares_geometry(q, var2.params),
                           joint_terms_only(var, var2)))
    tip = np.empty((N, 3))
    tens = np.empty((N, 4))
    thetas = np.empty((N, n))
    marks = np.empty((N, n, 3)) if want_markers else np.empty((0, n, 3))
    d_tip = np.zeros((N, 3, P)) if jacobian else None
    d_tens = np.zeros((N, 4, P)) if jacobian else None
    d_marks = np.zeros((N, n, 3, P)) if jacobian and want_markers else None
    # the real-time estimator's solver, iterated to convergence: continuation from sample to sample
    # on its default step (the friction fits are those of the dense reference step and no
    # predictor since live and replay follow one slide rule: tests/test_effects.py)
    est: Estimator | None = None  # made when first needed
    # a non-conservative model (friction) is solved by Newton from the warm start, and by the
    # SQP where Newton gives up (`newton_equilibrium`)
    newton_state = None if var.conservative else State(var)
    configuration = None if var.conservative else configurations(q)
    theta = None  # the last sample's equilibrium
    lower_tri = np.tril(np.ones((n, n), dtype=bool))  # [s, b]: marker s moves with joint b <= s
    for k in range(N):
        L, F, s, now = L_all[k], F_all[k], slide[idx[k]], elapsed[k]
        start = theta_start[k] if theta_start is not None else theta
        found, solved = None, newton_state
        if newton_state is not None and start is not None:
            newton_state.set(slide=s, elapsed=now)
            found = newton_equilibrium(var, newton_state, *var.inputs(L, F), start, configuration)
        if found is None:
            if est is None:
                est = Estimator(q, var.effects, max_iterations=REPLAY_ITERATIONS,
                                tolerance=MOMENT_TOLERANCE, ok_tolerance=MOMENT_TOLERANCE)
            if start is not None and (theta_start is not None or newton_state is not None):
                est.reset(start)
            est.state.units.set(elapsed=now)
            est.update(L, F, slide=s)
            found, solved = est.linearisation(L, F), est.state.units
        geo, terms = found
        theta = geo.theta.copy()
        free = ~joints_on_stops(terms.moments, theta, q.joint_limit)
        fk = geo.frames
        reading, gain = var.tension_reading(terms.tensions, solved)
        thetas[k], tip[k], tens[k] = theta, fk.tip, reading
        if want_markers:
            marks[k] = fk.markers
        if jacobian:
            dM = np.empty((n, P))
            dT = np.empty((4, P))
            base_joint = None
            for a, (var2, state2, L2, F2, h, same, joint_only) in enumerate(bumped):
                if joint_only:
                    if base_joint is None:
                        base_joint = joint_unit_moments(var, geo)
                    dM[:, a] = (joint_unit_moments(var2, geo) - base_joint) / h
                    dT[:, a] = 0.0
                    continue
                geo2 = geo if same else configuration_terms(var2.params, theta)
                state2.set(slide=s, elapsed=now)
                t2 = combine_terms(var2, geo2, *var2.inputs(L2[k], F2[k]), "base", state2,
                                   with_stiffness=False)
                dM[:, a] = (t2.moments - terms.moments) / h
                dT[:, a] = (var2.tension_reading(t2.tensions, state2)[0] - reading) / h
            dth = np.zeros((n, P))
            Kf = terms.stiffness.dense()[np.ix_(free, free)]
            try:
                dth[free] = -np.linalg.solve(Kf, dM[free])
            except np.linalg.LinAlgError:  # a marginally stable joint: least squares
                dth[free] = -np.linalg.lstsq(Kf, dM[free], rcond=None)[0]
            d_tip[k] = geo.tip_jacobian.T @ dth
            taut = terms.tensions > 0
            d_tens[k] = dT + (gain * q.k * taut)[:, None] * (geo.dg.T @ dth)
            if want_markers:
                # ∂m_s/∂θ_b = ω_b × (m_s - c_b) for b <= s
                Jm = cross(fk.axes[None, :, :], fk.markers[:, None, :] - fk.contacts[None, :, :])
                Jm = np.where(lower_tri[:, :, None], Jm, 0.0)  # (s, b, 3)
                d_marks[k] = np.einsum("sbx,bp->sxp", Jm, dth)
        if progress is not None:
            progress(1)
    return Replay(Channels(tip, marks, tens, thetas), d_tip, d_marks, d_tens)
