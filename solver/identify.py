"""Fitting physical effects to a recording and choosing among them (SPEC §7 names).

A *model* is the robot file plus a set of effects, each a real term of the statics
with a few parameters π (SI units).  For one value of π the recording is replayed by
continuation: every sample's equilibrium M(θ; L, F, π) = 0 is solved by a projected
Newton iteration warm-started from the previous sample.  At the equilibrium the
implicit function theorem gives the parameter sensitivity

    dθ*/dπ = -K_ff⁻¹ · ∂M_f/∂π      (free joints f; joints resting on a limit stay put)

and the predicted measurements follow by the chain rule (tip J_tip·dθ*/dπ, markers,
tensions k·∂l/∂θ·dθ*/dπ + ∂T/∂π), so one replay gives the residual and its
Jacobian and a Levenberg-Marquardt step on π costs one pass.  ∂M/∂π and ∂T/∂π come
from finite differences of the cheap per-input part of the statics
(`statics.combine_terms`), never from a second copy of the physics.

Residuals are normalised by the noise level of each channel (tip, markers,
tensions), estimated from the data itself (robust second differences of the
nominal residual).  Effects are added greedily by a Bayesian information criterion
scored on training blocks of the recording and checked on held-out blocks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from .cables import span_lengths
from .effects import SLIDE_RULES, Effects, hole_paths, hole_slides, slide_after
from .kinematics import cross
from .params import RobotParams
from .recording import Recording
from .sqp import Estimator, joints_on_stops
from .statics import Geometry, combine_terms, configuration_terms

#: standard gravity (m/s²): the magnitude of the unknown gravity vector.
G0 = 9.81
#: moment tolerance of the continuation solves (N·m).
MOMENT_TOLERANCE = 1e-10
#: SQP iterations allowed per sample of a replay
REPLAY_ITERATIONS = 40
#: smallest tension error (N) the fit trusts: the tension change of the path change
#: that moves the tip by about 0.1 mm (k·Δl ≈ 22.5e3 N/m · 4 µm).
TENSION_MODEL_FLOOR = 0.1
#: ΔBIC below which two explanations count as equally good.
BIC_TIE = 10.0

EFFECT_NAMES = (
    "cable_friction", "gravity", "cable_stiffness", "pretension", "hole_radius",
    "joint_stiffness", "force_bias", "time_delay",
)


def slide_directions(
    L: np.ndarray, p: RobotParams | None = None, theta: np.ndarray | None = None,
    tensions: np.ndarray | None = None, threshold: float = 1e-9,
) -> np.ndarray:
    """Sliding directions at every sample, +1 hauled in, -1 paid out, the last direction held
    while a cable stands still, 0 before it first moves (`effects.SLIDE_RULES`):

    - "command" rule, without `theta`: one per cable from the command change, (N,4);
    - "holes" rule, with the model's equilibria θ (N,n) and tensions (N,4) of robot `p`:
      one per hole and cable from `effects.hole_slides`, (N,2n-1,4).
    """
    dL = np.diff(L, axis=0, prepend=L[:1])
    if theta is None:
        haul = -dL
    else:
        x = np.array([hole_paths(span_lengths(p, th)) for th in theta])
        dx = np.diff(x, axis=0, prepend=x[:1])
        dT = np.diff(tensions, axis=0, prepend=tensions[:1])
        haul = hole_slides(p, dL, x, dx, dT)
    out = np.empty_like(haul)
    last = np.zeros(haul.shape[1:])
    for k in range(haul.shape[0]):
        last = out[k] = slide_after(last, haul[k], threshold)
    return out


# ---------------------------------------------------------------------------------------
# effects as parameterised changes of (robot, effects, inputs)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EffectSpec:
    """One effect of the library: parameter labels, finite-difference steps, bounds."""

    name: str
    labels: tuple[str, ...]
    steps: tuple[float, ...]
    lower: tuple[float, ...]

    @property
    def size(self) -> int:
        """Number of parameters."""
        return len(self.labels)


SPECS: dict[str, EffectSpec] = {
    s.name: s
    for s in (
        EffectSpec("cable_friction", ("mu",), (1e-4,), (0.0,)),
        # weights (N): tip mass × g and segment mass × g, base frame
        EffectSpec("gravity", ("w_tip_x", "w_tip_y", "w_tip_z", "w_seg_x", "w_seg_y", "w_seg_z"),
                   (1e-4,) * 6, (-np.inf,) * 6),
        EffectSpec("cable_stiffness", ("stiffness_factor",), (1e-5,), (0.05,)),
        EffectSpec("pretension", ("pretension",), (1e-4,), (0.0,)),
        EffectSpec("hole_radius", ("hole_radius",), (1e-8,), (1e-5,)),
        EffectSpec("joint_stiffness", ("joint_stiffness",), (1e-6,), (0.0,)),
        EffectSpec("force_bias", ("force_bias_x", "force_bias_y", "force_bias_z"), (1e-4,) * 3,
                   (-np.inf,) * 3),
        EffectSpec("time_delay", ("time_delay",), (1e-4,), (0.0,)),
    )
}


def nominal_values(p: RobotParams, names: Sequence[str]) -> np.ndarray:
    """Parameter vector π of effects `names` at which the model is the robot file `p`."""
    vals: list[float] = []
    for name in names:
        vals += {
            "cable_stiffness": [1.0], "pretension": [p.pretension], "hole_radius": [p.hole_radius],
        }.get(name, [0.0] * SPECS[name].size)
    return np.asarray(vals)


@dataclass(frozen=True)
class Variant:
    """A concrete model: robot p, effects, extra base-frame tip force (N), delay τ (s)."""

    p: RobotParams
    effects: Effects
    extra_force: np.ndarray
    delay: float


def build(p: RobotParams, names: Sequence[str], values: np.ndarray) -> Variant:
    """The model of robot `p` with effects `names` at parameters `values`."""
    changes: dict[str, object] = {}
    eff: dict[str, object] = {}
    extra = np.zeros(3)
    delay = 0.0
    i = 0
    for name in names:
        v = values[i:i + SPECS[name].size]
        i += SPECS[name].size
        if name == "cable_friction":
            eff["cable_friction"] = max(v[0], 0.0)
        elif name == "gravity":
            extra = extra + v[:3]  # a tip mass's weight is a tip force
            if np.any(v[3:]):
                changes.update(gravity=tuple(v[3:]), segment_mass=1.0, tip_mass=0.0)
        elif name == "cable_stiffness":
            changes["cable_youngs_modulus"] = p.cable_youngs_modulus * v[0]
        elif name == "pretension":
            changes["pretension"] = min(max(v[0], 0.0), 0.99 * p.cable_rated_tension)
        elif name == "hole_radius":
            changes["hole_radius"] = min(v[0], 0.95 * p.rolling_radius)
        elif name == "joint_stiffness":
            eff["joint_stiffness"] = max(v[0], 0.0)
        elif name == "force_bias":
            extra = extra - v  # the model uses F_read - b
        elif name == "time_delay":
            delay = max(v[0], 0.0)
    return Variant(p.replace(**changes) if changes else p, Effects(**eff), extra, delay)


def gravity_from_weights(values: np.ndarray) -> dict[str, object]:
    """SPEC §7 gravity parameters from fitted weights (w_tip, w_seg) (N): the direction of
    the total weight, |g| = G0, and the masses (kg) as projections on it."""
    w_tip, w_seg = values[:3], values[3:6]
    total = w_tip + w_seg
    norm = float(np.linalg.norm(total))
    u = total / norm if norm > 0 else np.array([0.0, 0.0, -1.0])
    return {
        "gravity": (G0 * u).tolist(),
        "tip_mass": max(float(w_tip @ u), 0.0) / G0,
        "segment_mass": max(float(w_seg @ u), 0.0) / G0,
    }


def physical_model(p: RobotParams, names: Sequence[str], values: np.ndarray) -> tuple[RobotParams, Effects]:
    """The fitted model as a robot file and `Effects` (what `hrm serve --model` runs).

    Gravity becomes SPEC §1 gravity and masses; a time delay is kept in `Effects` (the
    live estimator cannot undo it, a replay can).
    """
    var = build(p, names, values)
    q, eff = var.p, dict(var.effects.to_dict())
    if "gravity" in names:
        g = gravity_from_weights(values_of(names, values, "gravity"))
        q = q.replace(gravity=tuple(g["gravity"]), tip_mass=g["tip_mass"], segment_mass=g["segment_mass"])
    if "force_bias" in names:
        eff["force_bias"] = tuple(values_of(names, values, "force_bias"))
    if var.delay:
        eff["time_delay"] = var.delay
    return q, Effects.from_dict(eff)


def values_of(names: Sequence[str], values: np.ndarray, name: str) -> np.ndarray:
    """The slice of π that belongs to effect `name`."""
    i = 0
    for n in names:
        if n == name:
            return values[i:i + SPECS[n].size]
        i += SPECS[n].size
    raise KeyError(name)


def _variant_geometry(base: Variant, geo: Geometry, var: Variant) -> Geometry:
    """`geo` (computed for `base.p`) or, when `var.p` changes the geometry-dependent
    terms (hole radius, masses, gravity), the configuration terms of `var.p`."""
    q, p0 = var.p, base.p
    same = (q.hole_radius, q.gravity, q.segment_mass, q.tip_mass) == (
        p0.hole_radius, p0.gravity, p0.segment_mass, p0.tip_mass)
    return geo if same else configuration_terms(q, geo.theta)


# ---------------------------------------------------------------------------------------
# one replay of the recording
# ---------------------------------------------------------------------------------------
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
    With `jacobian`, the derivatives of tip, markers and tensions with respect to π.
    `theta_start` (len(idx), n): per-sample starting points (a previous replay's
    equilibria, so a parameter change is tracked on the same branch); default: the
    previous sample's equilibrium.
    """
    var = build(p, names, values)
    q = var.p
    n, N, P = q.n_joints, idx.shape[0], values.shape[0]
    L_all, F_all = inputs_at(data, idx, var.delay)
    F_all = F_all + var.extra_force
    bumped: list[tuple[Variant, np.ndarray, np.ndarray, float]] = []
    if jacobian:
        steps = np.concatenate([SPECS[nm].steps for nm in names])
        for a in range(P):
            v2 = values.copy()
            v2[a] += steps[a]
            var2 = build(p, names, v2)
            L2, F2 = inputs_at(data, idx, var2.delay)
            bumped.append((var2, L2, F2 + var2.extra_force, steps[a]))
    tip = np.empty((N, 3))
    tens = np.empty((N, 4))
    thetas = np.empty((N, n))
    marks = np.empty((N, n, 3)) if want_markers else np.empty((0, n, 3))
    d_tip = np.zeros((N, 3, P)) if jacobian else None
    d_tens = np.zeros((N, 4, P)) if jacobian else None
    d_marks = np.zeros((N, n, 3, P)) if jacobian and want_markers else None
    # the real-time estimator's solver, iterated to convergence: continuation from sample to sample
    est = Estimator(q, var.effects, max_iterations=REPLAY_ITERATIONS, tolerance=MOMENT_TOLERANCE,
                    ok_tolerance=MOMENT_TOLERANCE)
    lower_tri = np.tril(np.ones((n, n), dtype=bool))  # [s, b]: marker s moves with joint b <= s
    for k in range(N):
        L, F, s = L_all[k], F_all[k], slide[idx[k]]
        if theta_start is not None:
            est.reset(theta_start[k])
        est.update(L, F, slide=s)
        geo, terms = est.linearisation(L, F)
        theta = geo.theta
        free = ~joints_on_stops(terms.moments, theta, q.joint_limit)
        fk = geo.frames
        thetas[k], tip[k], tens[k] = theta, fk.tip, terms.tensions
        if want_markers:
            marks[k] = fk.markers
        if jacobian:
            dM = np.empty((n, P))
            dT = np.empty((4, P))
            for a, (var2, L2, F2, h) in enumerate(bumped):
                geo2 = _variant_geometry(var, geo, var2)
                t2 = combine_terms(var2.p, geo2, L2[k], F2[k], "base", var2.effects, s)
                dM[:, a] = (t2.moments - terms.moments) / h
                dT[:, a] = (t2.tensions - terms.tensions) / h
            dth = np.zeros((n, P))
            Kf = terms.stiffness[np.ix_(free, free)]
            try:
                dth[free] = -np.linalg.solve(Kf, dM[free])
            except np.linalg.LinAlgError:  # a marginally stable joint: least squares
                dth[free] = -np.linalg.lstsq(Kf, dM[free], rcond=None)[0]
            d_tip[k] = geo.tip_jacobian.T @ dth
            taut = terms.tensions > 0
            d_tens[k] = dT + (q.k * taut)[:, None] * (geo.dg.T @ dth)
            if want_markers:
                # ∂m_s/∂θ_b = ω_b × (m_s - c_b) for b <= s
                Jm = cross(fk.axes[None, :, :], fk.markers[:, None, :] - fk.contacts[None, :, :])
                Jm = np.where(lower_tri[:, :, None], Jm, 0.0)  # (s, b, 3)
                d_marks[k] = np.einsum("sbx,bp->sxp", Jm, dth)
        if progress is not None:
            progress(1)
    return Replay(Channels(tip, marks, tens, thetas), d_tip, d_marks, d_tens)


# ---------------------------------------------------------------------------------------
# residuals, noise, fitting
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Noise:
    """Noise standard deviation per coordinate: tip (m), markers (m), tensions (N)."""

    tip: float
    markers: float | None
    tensions: float | None

    @property
    def tip_floor(self) -> float:
        """Expected mean 3-D tip error of pure noise, σ·2·√(2/π) (m)."""
        return self.tip * 2 * np.sqrt(2 / np.pi)


def robust_sigma(residual: np.ndarray) -> float:
    """σ of white noise on a slowly varying signal: median |Δ²r| / (0.6745·√6) (axis 0)."""
    d2 = np.diff(residual, n=2, axis=0).ravel()
    return float(np.median(np.abs(d2)) / (0.6745 * np.sqrt(6.0))) if d2.size else 0.0


def estimate_noise(data: Recording, pred: Channels, use_markers: bool, use_tensions: bool) -> Noise:
    """Noise levels from the data: robust second differences of measured - nominal.

    Tensions are floored at `TENSION_MODEL_FLOOR`: a load cell resolves path lengths
    far finer than any model of the friction along a cable is right, and without the
    floor the tension channel alone would decide every fit.
    """
    floor_pos, floor_T = 1e-7, TENSION_MODEL_FLOOR
    tip = max(robust_sigma(data.tip - pred.tip), floor_pos)
    mk = None
    if use_markers:
        mk = max(robust_sigma((data.markers - pred.markers).reshape(len(data), -1)), floor_pos)
    tn = max(robust_sigma(data.T - pred.tensions), floor_T) if use_tensions else None
    return Noise(tip, mk, tn)


def residual_vector(
    data: Recording, idx: np.ndarray, rep: Replay, noise: Noise
) -> tuple[np.ndarray, np.ndarray | None]:
    """Normalised residuals (measured - predicted)/σ per sample (N, m) and ∂r/∂π (N, m, P)."""
    ch = rep.channels
    parts = [(data.tip[idx] - ch.tip) / noise.tip]
    jac = [-rep.d_tip / noise.tip] if rep.d_tip is not None else []
    if noise.markers is not None:
        parts.append(((data.markers[idx] - ch.markers) / noise.markers).reshape(len(idx), -1))
        if rep.d_markers is not None:
            jac.append(-rep.d_markers.reshape(len(idx), -1, rep.d_markers.shape[-1]) / noise.markers)
    if noise.tensions is not None:
        parts.append((data.T[idx] - ch.tensions) / noise.tensions)
        if rep.d_tensions is not None:
            jac.append(-rep.d_tensions / noise.tensions)
    r = np.concatenate(parts, axis=1)
    return r, (np.concatenate(jac, axis=1) if jac else None)


@dataclass
class Fit:
    """A fitted model: effects, parameters π, their std, scores on training/held-out."""

    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    sse_train: float
    n_train: int
    sse_held: float
    n_held: int
    heldout_tip_error: float
    iterations: int
    channels: Channels | None = field(default=None, repr=False)

    @property
    def n_params(self) -> int:
        """Number of physical degrees of freedom (gravity: direction and two masses)."""
        return sum(4 if n == "gravity" else SPECS[n].size for n in self.names)

    @property
    def bic(self) -> float:
        """n·ln(SSE/n) + P·ln(n) on the training residuals."""
        n = max(self.n_train, 1)
        return n * np.log(max(self.sse_train, 1e-300) / n) + self.n_params * np.log(n)

    @property
    def held_rms(self) -> float:
        """RMS of the normalised held-out residuals (1 = noise)."""
        return float(np.sqrt(self.sse_held / max(self.n_held, 1)))


def fit(
    p: RobotParams,
    names: Sequence[str],
    data: Recording,
    idx: np.ndarray,
    train: np.ndarray,
    slide: np.ndarray,
    noise: Noise,
    start: np.ndarray | None = None,
    max_iter: int = 8,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Fit:
    """Levenberg-Marquardt on π of effects `names`, residuals of training samples `idx[train]`.

    Every iteration is one replay (residual and IFT Jacobian).  The std of π is
    √diag((JᵀJ)⁻¹·SSE/(n-P)) at the optimum.
    """
    names = tuple(names)
    want_m = noise.markers is not None
    x = nominal_values(p, names) if start is None else np.asarray(start, dtype=float).copy()
    lower = np.concatenate([SPECS[n].lower for n in names]) if names else np.zeros(0)
    lam = 1e-3
    rep = replay(p, names, x, data, idx, slide, bool(names), want_m, progress, theta_start)
    r, J = residual_vector(data, idx, rep, noise)
    cost = float(np.sum(r[train] ** 2))
    iterations = 0
    for it in range(1, max_iter + 1 if names else 1):
        iterations = it
        Jt = J[train].reshape(-1, x.size)
        rt = r[train].ravel()
        A = Jt.T @ Jt
        g = Jt.T @ rt
        D = np.diag(np.diag(A)) + 1e-12 * np.eye(x.size)
        improved = False
        for _ in range(6):
            dx = np.linalg.solve(A + lam * D, -g)
            xn = np.maximum(x + dx, lower)
            rep_n = replay(p, names, xn, data, idx, slide, True, want_m, progress,
                           rep.channels.theta)
            rn, Jn = residual_vector(data, idx, rep_n, noise)
            cn = float(np.sum(rn[train] ** 2))
            if cn < cost:
                rel = (cost - cn) / cost
                x, rep, r, J, cost = xn, rep_n, rn, Jn, cn
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-4:
            break
    held = ~train
    n_tr = int(r[train].size)
    if names:
        Jt = J[train].reshape(-1, x.size)
        cov = np.linalg.pinv(Jt.T @ Jt) * cost / max(n_tr - x.size, 1)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    else:
        std = np.zeros(0)
    tip_err = np.linalg.norm(data.tip[idx] - rep.channels.tip, axis=1)
    return Fit(
        names, x, std, cost, n_tr, float(np.sum(r[held] ** 2)), int(r[held].size),
        float(tip_err[held].mean()) if held.any() else float("nan"), iterations, rep.channels,
    )


# ---------------------------------------------------------------------------------------
# choosing the effects
# ---------------------------------------------------------------------------------------
@dataclass
class Selection:
    """Outcome of the search: the accepted fits in order, each round's candidates."""

    baseline: Fit
    steps: list[Fit]
    rounds: list[list[Fit]]
    alternatives: list[list[str]]

    @property
    def final(self) -> Fit:
        """The accepted model (the baseline when nothing was accepted)."""
        return self.steps[-1] if self.steps else self.baseline


def select_effects(
    p: RobotParams,
    data: Recording,
    idx: np.ndarray,
    train: np.ndarray,
    slide: np.ndarray,
    noise: Noise,
    candidates: Sequence[str] = EFFECT_NAMES,
    max_effects: int = 3,
    explained_rms: float = 1.03,
    shortlist: int = 7,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Selection:
    """Greedy forward selection of effects by BIC, confirmed on held-out samples.

    Each round fits every remaining candidate together with the effects accepted so
    far (after the first round only the `shortlist` best of the previous round).  The
    winner is the simplest fit whose held-out SSE is within 2 % of the lowest and whose
    BIC is within `BIC_TIE` of the lowest; it is accepted when it lowers the BIC by
    more than `BIC_TIE` and the held-out normalised SSE by more than 5 %.  The search
    stops when the held-out RMS falls below `explained_rms` (explained down to the
    noise).  Rivals within `BIC_TIE` or 2 % held-out SSE are recorded as equally good
    alternatives of that round.
    """
    current = fit(p, (), data, idx, train, slide, noise, progress=progress, theta_start=theta_start)
    baseline = current
    steps: list[Fit] = []
    rounds: list[list[Fit]] = []
    alternatives: list[list[str]] = []
    pool = list(candidates)
    while len(steps) < max_effects and current.held_rms > explained_rms:
        trials = []
        for name in pool:
            if name in current.names:
                continue
            start = np.concatenate([current.values, nominal_values(p, [name])])
            trials.append(fit(p, (*current.names, name), data, idx, train, slide, noise, start,
                              progress=progress, theta_start=current.channels.theta))
        if not trials:
            break
        trials.sort(key=lambda f: f.bic)
        rounds.append(trials)
        lowest_bic, lowest_sse = trials[0].bic, min(f.sse_held for f in trials)
        tied = [f for f in trials if f.bic < lowest_bic + BIC_TIE or f.sse_held <= 1.02 * lowest_sse]
        best = min(tied, key=lambda f: (f.n_params, f.bic))
        if not (best.bic < current.bic - BIC_TIE and best.sse_held < 0.95 * current.sse_held):
            break
        alternatives.append([f.names[-1] for f in tied if f is not best])
        steps.append(best)
        current = best
        pool = [f.names[-1] for f in trials if f is not best][:shortlist]
    if len(steps) >= 2:
        steps, alternatives = _prune(p, data, idx, train, slide, noise, steps, alternatives, progress)
        runners_up = [f.names[-1] for f in rounds[0][:4]]
        steps, alternatives = _swap(p, data, idx, train, slide, noise, steps, alternatives,
                                    runners_up, progress)
    return Selection(baseline, steps, rounds, alternatives)


def _chain(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, final: Fit, progress: Callable[[int], None] | None,
) -> list[Fit]:
    """The nested fits names[:1], names[:2], ... ending in `final` (for the evidence)."""
    chain = []
    for i in range(1, len(final.names)):
        names = final.names[:i]
        start = np.concatenate([values_of(final.names, final.values, n) for n in names])
        chain.append(fit(p, names, data, idx, train, slide, noise, start, progress=progress,
                         theta_start=final.channels.theta))
    return [*chain, final]


def _prune(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, steps: list[Fit], alternatives: list[list[str]],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Drop an effect that the others made redundant: refit without it and keep the
    smaller model when its BIC is no more than `BIC_TIE` worse."""
    final = steps[-1]
    for k, name in enumerate(final.names):
        keep = tuple(n for n in final.names if n != name)
        start = np.concatenate([values_of(final.names, final.values, n) for n in keep])
        smaller = fit(p, keep, data, idx, train, slide, noise, start, progress=progress,
                      theta_start=final.channels.theta)
        if smaller.bic <= final.bic + BIC_TIE:
            alts = [a for i, a in enumerate(alternatives) if i != k]
            return _chain(p, data, idx, train, slide, noise, smaller, progress), alts
    return steps, alternatives


def _swap(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, steps: list[Fit], alternatives: list[list[str]], rivals: list[str],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Replace an accepted effect by a simpler rival (one of the first round's best) when
    the model with the rival is no more than `BIC_TIE` worse: the simplest explanation."""
    final = steps[-1]
    for k, name in enumerate(final.names):
        for rival in rivals:
            if rival in final.names or SPECS[rival].size >= SPECS[name].size:
                continue
            names = tuple(rival if n == name else n for n in final.names)
            start = np.concatenate([
                nominal_values(p, [n]) if n == rival else values_of(final.names, final.values, n)
                for n in names])
            other = fit(p, names, data, idx, train, slide, noise, start, progress=progress,
                        theta_start=final.channels.theta)
            if other.bic <= final.bic + BIC_TIE:
                alts = [list(a) for a in alternatives]
                alts[k] = sorted({*alts[k], name} - {rival})
                return _chain(p, data, idx, train, slide, noise, other, progress), alts
    return steps, alternatives


# ---------------------------------------------------------------------------------------
# the whole search on a recording
# ---------------------------------------------------------------------------------------
def split(
    n_samples: int, max_fit_samples: int, block: int = 8, every: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Fitting subset and its training mask.

    The fit replays every s-th sample (s chosen so at most `max_fit_samples` remain);
    contiguous blocks of `block` replayed samples alternate, every `every`-th block
    being held out.  Returns (idx, train) with idx into the recording.
    """
    s = max(1, int(np.ceil(n_samples / max_fit_samples)))
    idx = np.arange(0, n_samples, s)
    train = (np.arange(idx.size) // block) % every != every - 1
    return idx, train


def heldout_mask(n_samples: int, idx: np.ndarray, train: np.ndarray) -> np.ndarray:
    """Held-out mask over every recorded sample: each belongs to the block of the
    replayed sample at or before it."""
    owner = np.searchsorted(idx, np.arange(n_samples), side="right") - 1
    return ~train[owner]


def bend_of(p: RobotParams, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bending angle |(Θ_x, Θ_y)| (rad) and bending direction atan2(Θ_y, Θ_x) (rad) of
    configurations θ (N,n): Θ_x the sum of the pan joints, Θ_y of the tilt joints."""
    bx, by = theta[:, 0::2].sum(axis=1), theta[:, 1::2].sum(axis=1)
    return np.hypot(bx, by), np.arctan2(by, bx)


def locate(
    p: RobotParams, data: Recording, nominal: Channels, slide: np.ndarray
) -> dict[str, object]:
    """Where the nominal model's mismatch lives, as numbers (SPEC §7 `location`).

    Mean tip error (m) by bending angle (deg bins), bending direction (45° sectors),
    tip load (N bins), and while the bend grows (cables hauled in) or shrinks (paid
    out); the mean radial error (m, negative: the robot bends less than the model);
    per-segment marker errors and per-cable tension errors where recorded.
    """
    err = np.linalg.norm(data.tip - nominal.tip, axis=1)
    bend, direction = bend_of(p, nominal.theta)
    deg = np.rad2deg(bend)
    out: dict[str, object] = {}

    def binned(values: np.ndarray, edges: np.ndarray, fmt: str) -> dict[str, float]:
        k = np.digitize(values, edges[1:-1])
        return {fmt.format(edges[i], edges[i + 1]): float(err[k == i].mean())
                for i in range(len(edges) - 1) if np.any(k == i)}

    out["by_bend_deg"] = binned(deg, np.array([0, 15, 30, 45, 60, 75, 180.0]), "{:.0f}-{:.0f}")
    sector = np.rad2deg(direction) % 360
    out["by_direction_deg"] = binned(sector, np.r_[0, np.arange(22.5, 360, 45.0), 360], "{:.1f}-{:.1f}")
    load = np.linalg.norm(data.F, axis=1)
    out["by_load_N"] = binned(load, np.array([0, 0.05, 0.3, 0.6, 0.9, 10.0]), "{:.2f}-{:.2f}")
    growing = np.diff(bend, prepend=bend[:1]) > 1e-5
    shrinking = np.diff(bend, prepend=bend[:1]) < -1e-5
    out["bend_growing_mean_error"] = float(err[growing].mean()) if growing.any() else None
    out["bend_shrinking_mean_error"] = float(err[shrinking].mean()) if shrinking.any() else None
    # radial error: (measured - model) lateral tip displacement along the model's lateral direction
    lat_model = nominal.tip[:, :2]
    r_model = np.linalg.norm(lat_model, axis=1)
    bent = r_model > 1e-3
    unit = lat_model[bent] / r_model[bent, None]
    radial = np.einsum("ij,ij->i", data.tip[bent, :2] - lat_model[bent], unit)
    out["mean_radial_error"] = float(radial.mean()) if bent.any() else 0.0

    def mean_or_none(mask: np.ndarray) -> float | None:
        return float(radial[mask].mean()) if mask.any() else None

    out["radial_error_growing"] = mean_or_none(growing[bent])
    out["radial_error_shrinking"] = mean_or_none(shrinking[bent])
    if data.markers is not None:
        seg = np.linalg.norm(data.markers - nominal.markers, axis=2).mean(axis=0)
        out["marker_error_by_segment"] = seg.tolist()
        growth = np.diff(seg, prepend=0.0)
        out["segment_with_largest_error_growth"] = int(np.argmax(growth)) + 1
    if data.T is not None:
        dT = data.T - nominal.tensions
        out["tension_error_mean_by_cable"] = dT.mean(axis=0).tolist()
        out["tension_error_rms"] = float(np.sqrt(np.mean(dT**2)))
    return out


@dataclass
class Diagnosis:
    """Everything `hrm diagnose` reports: noise, nominal and fitted predictions on every
    sample, the held-out mask, the search and the fitted physical model."""

    noise: Noise
    nominal: Channels
    fitted: Channels
    heldout: np.ndarray
    selection: Selection
    location: dict[str, object]
    robot: RobotParams
    effects: Effects


def _friction_slide_rule(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, noise: Noise,
    sel: Selection, holes: np.ndarray, command: np.ndarray,
    progress: Callable[[int], None] | None,
) -> tuple[Selection, np.ndarray, str]:
    """Which slide rule the friction follows: the chosen model refitted with the cables'
    slides from the command alone replaces the per-hole fit when it explains the
    training data better by more than `BIC_TIE` (same parameters, so the BIC compares SSE)."""
    final = sel.final
    other = fit(p, final.names, data, idx, train, command, noise, final.values,
                progress=progress, theta_start=final.channels.theta)
    if other.bic < final.bic - BIC_TIE:
        steps = _chain(p, data, idx, train, command, noise, other, progress)
        return replace(sel, steps=steps), command, SLIDE_RULES[1]
    return sel, holes, SLIDE_RULES[0]


def diagnose(
    p: RobotParams,
    data: Recording,
    max_fit_samples: int = 140,
    progress: Callable[[int], None] | None = None,
) -> Diagnosis:
    """Baseline, location, attribution and the fitted model for recording `data`.

    The nominal model is replayed on every sample; the noise is estimated from its
    residual; effects are fitted on a subsample (`split`) and the chosen model is
    replayed on every sample again for the final errors.
    """
    N = len(data)
    every = np.arange(N)
    use_m, use_T = data.markers is not None, data.T is not None
    slide0 = slide_directions(data.L)
    nominal = replay(p, (), np.zeros(0), data, every, slide0, False, use_m, progress).channels
    slide = slide_directions(data.L, p, nominal.theta, nominal.tensions)
    noise = estimate_noise(data, nominal, use_m, use_T)
    idx, train = split(N, max_fit_samples)
    sel = select_effects(p, data, idx, train, slide, noise, progress=progress,
                         theta_start=nominal.theta[idx])
    rule = SLIDE_RULES[0]
    if "cable_friction" in sel.final.names:
        sel, slide, rule = _friction_slide_rule(p, data, idx, train, noise, sel, slide, slide0,
                                                progress)
    final = sel.final
    robot, effects = physical_model(p, final.names, final.values)
    if "cable_friction" in final.names:
        effects = replace(effects, cable_friction_slide=rule)
    if final.names:
        fitted = replay(p, final.names, final.values, data, every, slide, False, use_m, progress,
                        nominal.theta).channels
    else:
        fitted = nominal
    return Diagnosis(noise, nominal, fitted, heldout_mask(N, idx, train), sel,
                     locate(p, data, nominal, slide), robot, effects)
