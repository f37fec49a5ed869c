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

The rest of the diagnosis (noise, outliers, registration, fits, selection, location)
is `solver.diagnosis`, one module per step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .cables import span_lengths
from .effects import Effects, hole_paths, hole_slides, slide_after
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
