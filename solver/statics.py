"""Statics of the cable-driven chain (SPEC §4, paper eqs. 10-13).

Cables are tension-only linear springs with pretension,

    T_j = max(0, T_pre + k·(l_j(θ) - L_j)),

a tip force F acts at the tip point (base frame, or the tip frame as a follower
force), masses hang in `gravity`.  The potential energy is

    U(θ) = Σ_j (k/2)·max(0, l_j - L_j + T_pre/k)² - F·p_tip - Σ m·g·p_com (+ κ/2·|θ|²)

and the joint moment is M_i = -∂U/∂θ_i: the moment about joint i's contact line of
every force on the sub-chain distal to joint i.  `moments_and_stiffness` returns M
and its exact Jacobian K = ∂M/∂θ (N·m/rad) from analytic derivatives: the
equilibrium solver's linearisation.  The effect units of a `Model` (solver.effects)
enter as their hooks say: inputs changed before (`Model.inputs`), the tension along
each cable (`SpanLaw`: span i of cable j carries T_j·factor_ij - shift_ij), extra joint
moments with diagonal stiffness, energies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cables import cable_lengths
from .effects import NOMINAL, Effects, SpanLaw
from .geometry import Geometry, configuration_terms
from .kinematics import Frames, cross
from .model import Model, State
from .params import RobotParams
from .structured import Stiffness

FRAMES = ("base", "tip")


def check_vector(name: str, value: object, size: int) -> np.ndarray:
    """`value` as a finite float vector of `size` entries, or a ValueError saying why not."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def check_frame(frame: str) -> str:
    """Validate a force frame name ("base" or "tip")."""
    if frame not in FRAMES:
        raise ValueError(f"force frame must be 'base' or 'tip', got {frame!r}")
    return frame


def cable_tensions(p: RobotParams, theta: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Actuator-side cable tensions T_j = max(0, T_pre + k(l_j - L_j)) (4,), N."""
    L = check_vector("cable lengths", L, 4)
    return np.maximum(0.0, p.pretension + p.k * (cable_lengths(p, theta) - L))


def diagonal(K: np.ndarray) -> np.ndarray:
    """Writable view of the diagonal of a square C-contiguous matrix."""
    return K.reshape(-1)[:: K.shape[0] + 1]


def tip_force_stiffness(geo: Geometry, F: np.ndarray) -> Stiffness:
    """F·∂²p_tip/∂θ_a∂θ_b, N·m/rad, for a base-frame force F fixed in direction.

    For a <= b the Hessian is ω_a × J_b, so the contraction is ω_a·(J_b × F): semiseparable
    on the generators (ω, J × F); the diagonal adds -F·(ω_a × ∂c_a/∂θ_a), the rolling of
    the contact point.
    """
    w, v = geo.frames.axes, cross(geo.tip_jacobian, F)
    return Stiffness.symmetric(np.einsum("ni,ni->n", w, v) - geo.contact_roll @ F, w, v)


def follower_force_stiffness(geo: Geometry, F_base: np.ndarray) -> Stiffness:
    """J_a·∂F/∂θ_b = (F × J_a)·ω_b (N·m/rad) of a tip-frame force (F_base its base-frame
    value), which turns with the tip: the rank-3 product (F × J) ωᵀ."""
    return Stiffness.low_rank(cross(F_base, geo.tip_jacobian), geo.frames.axes)


@dataclass(frozen=True)
class StaticsTerms:
    """Moments M (n,) N·m, the stiffness K = ∂M/∂θ N·m/rad in O(n) generator form
    (`structured.Stiffness`, `.dense()` for the matrix; None when not asked for),
    actuator-side tensions (4,) N, frames."""

    moments: np.ndarray
    stiffness: Stiffness | None
    tensions: np.ndarray
    frames: Frames


def spring_tensions(p: RobotParams, geo: Geometry, L: np.ndarray) -> np.ndarray:
    """T_pre + k(l_j - L_j) (4,) N: the cables' spring law before the tension-only clamp
    (negative while a cable is slack)."""
    return p.pretension + p.k * (geo.lengths - L)


#: robot parameters that `configuration_terms` does not read (the cables' spring law)
_SPRING_KEYS = ("cable_youngs_modulus", "cable_diameter", "cable_length", "pretension",
                "cable_rated_tension")


def shares_geometry(p: RobotParams, q: RobotParams) -> bool:
    """True when robots p and q have the same configuration terms at every θ (they differ
    at most in the cables' spring law)."""
    if p is q:
        return True
    changes = {k: getattr(q, k) for k in _SPRING_KEYS}
    return p.replace(**changes) == q


def span_tensions(T: np.ndarray, law: SpanLaw | None) -> np.ndarray:
    """Tension of every span (n,4) N from the actuator-side tensions T (4,) and the law
    along the cables (T_ij = T_j·factor_ij - shift_ij)."""
    if law is None:
        return T[None, :]
    out = T * law.factor if law.factor is not None else np.broadcast_to(T, law.shift.shape)
    return out - law.shift if law.shift is not None else out


def tension_gains(law: SpanLaw, shape: tuple[int, int]) -> np.ndarray:
    """∂T_ij/∂T_j (n,4): how a span's tension follows its cable's actuator tension."""
    gain = np.ones(shape) if law.factor is None else law.factor
    return gain - law.dshift if law.dshift is not None else gain


def joint_unit_moments(model: Model, geo: Geometry, state: State | None = None) -> np.ndarray:
    """The moments (n,) N·m of the model's joint-term units (e.g. joint stiffness) at the
    configuration `geo`."""
    return model.joint_terms(geo, state, False)[0]


def combine_terms(
    model: Model,
    geo: Geometry,
    L: np.ndarray,
    F: np.ndarray,
    frame: str = "base",
    state: State | None = None,
    with_stiffness: bool = True,
) -> StaticsTerms:
    """M (and K unless `with_stiffness` is False) at `geo` for the inputs the robot gets,
    cable lengths L (m) and tip force F (N) in `frame` (`Model.inputs` of the recorded
    ones), in `state`: the cheap, per-input part of the statics."""
    p, G = model.params, geo.dg
    T = np.maximum(0.0, spring_tensions(p, geo, L))
    law = model.span_law(geo, state, T, False)
    M = -G @ T if law is None else -(span_tensions(T, law) * G).sum(axis=1)
    fk = geo.frames
    M += geo.tip_jacobian @ (fk.tip_rotation @ F if frame == "tip" else F)
    if geo.gravity is not None:
        M += geo.gravity[0]
    if model.joint_units:
        M += joint_unit_moments(model, geo, state)
    terms = StaticsTerms(M, None, T, fk)
    return with_stiffness_terms(model, geo, terms, F, frame, state) if with_stiffness else terms


def with_stiffness_terms(
    model: Model,
    geo: Geometry,
    terms: StaticsTerms,
    F: np.ndarray,
    frame: str = "base",
    state: State | None = None,
) -> StaticsTerms:
    """`terms` (from `combine_terms` at `geo` for the same inputs) with K = ∂M/∂θ added, in
    O(n) generator form (`structured.Stiffness`, `.dense()` for the matrix)."""
    p, T, fk = model.params, terms.tensions, geo.frames
    law = model.span_law(geo, state, T, True)
    K = cable_stiffness(geo, law, T, p.k * (T > 0))
    F_base = fk.tip_rotation @ F if frame == "tip" else F
    loads = None
    if F_base.any():
        loads = tip_force_stiffness(geo, F_base)
        if frame == "tip":
            K = K + follower_force_stiffness(geo, F_base)
    if geo.gravity is not None:
        loads = geo.gravity[1] if loads is None else loads + geo.gravity[1]
    if loads is not None:
        K = K + loads
    if model.joint_units:
        K = K.plus_diagonal(model.joint_terms(geo, state, True)[1])
    return StaticsTerms(terms.moments, K, T, fk)


def cable_stiffness(
    geo: Geometry,
    law: SpanLaw | None,
    T: np.ndarray,
    dT: np.ndarray,
    span: np.ndarray | None = None,
) -> Stiffness:
    """∂M/∂θ of the cable moments M = -Σ_j T_ij·g'_ij, span tensions T_ij = T_j·a_ij - b_ij(T_j)
    (`law`; T_ij = T_j without one) of actuator tensions T (4,) with ∂T_j/∂l_j = dT (4,):

    - the rank-4 part -Σ_j dT_j·(∂T_ij/∂T_j·g'_ij)·g_jᵀ (g_j = ∂l_j/∂θ),
    - the diagonal -Σ_j T_ij·g''_ij (`span`, default the law's T_ij),
    - the factor's own derivative -Σ_j T_j a_ij g'_ij ∂ln a_ij/∂θ_m, strictly lower
      triangular on the law's generators (`SpanLaw.dlog`) plus its diagonal."""
    G = geo.dg
    if law is None:
        return Stiffness.symmetric(-(G * G) @ dT - geo.d2g @ T, G, -G * dT)
    span = span_tensions(T, law) if span is None else span
    d = -(span * geo.d2g).sum(axis=1)
    K = Stiffness.low_rank(-tension_gains(law, G.shape) * G * dT, G)
    if law.dlog is None:
        return K.plus_diagonal(d)
    lower, own = law.dlog
    C = T * law.factor * G
    return K + Stiffness.strictly_lower(d - np.einsum("ij,ij->i", C, own), -C, lower)


def tension_switch(
    model: Model,
    geo: Geometry,
    terms: StaticsTerms,
    L: np.ndarray,
    taut: np.ndarray,
    state: State | None = None,
) -> tuple[np.ndarray, Stiffness]:
    """(ΔM, ΔK) (n,) N·m and N·m/rad (generator form) that turn `terms` at `geo` into the
    moments and Jacobian of the springs taken on the other side of their kink: cables in
    the mask `taut` (4,) carry T = T_pre + k(l - L) (negative while slack), the others none.

    The tension max(0, ·) is piecewise linear; a step that makes a slack cable taut (or a
    taut one slack) is modelled on the piece it ends on (an active-set step), with the
    span law linearised in the tensions at the current ones."""
    p = model.params
    T_model = np.where(taut, spring_tensions(p, geo, L), 0.0)
    dT = T_model - terms.tensions
    switched = p.k * (taut.astype(float) - (terms.tensions > 0))
    law = model.span_law(geo, state, terms.tensions, True)
    if law is None:
        return -geo.dg @ dT, cable_stiffness(geo, None, dT, switched)
    gain = tension_gains(law, geo.dg.shape)
    return -(gain * geo.dg) @ dT, cable_stiffness(geo, law, dT, switched, gain * dT)


def moments_and_stiffness(
    p: RobotParams,
    theta: np.ndarray,
    L: np.ndarray,
    F: np.ndarray,
    frame: str = "base",
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
) -> StaticsTerms:
    """Joint moments M(θ) and K = ∂M/∂θ for recorded commands L (m) and tip force F (N)
    in `frame`, with `effects` (their input side applied first).

    `slide` gives the cables' sliding directions for friction (+1 hauled in, -1 paid out,
    0 stuck): (4,) one per cable, or (2n-1, 4) one per hole (`effects.friction_factors`);
    it is ignored when friction is off.
    """
    model = Model(p, effects)
    state = State(model) if slide is None else State(model, slide=slide)
    geo = configuration_terms(p, np.asarray(theta, dtype=float))
    L, F = model.inputs(np.asarray(L, dtype=float), np.asarray(F, dtype=float))
    return combine_terms(model, geo, L, F, frame, state)


def potential_at(model: Model, geo: Geometry, L: np.ndarray, F: np.ndarray) -> float:
    """U(θ) (J) from already computed geometry, for the inputs the robot gets (base-frame
    tip force); the energies of conservative effect units included."""
    p = model.params
    stretch = np.maximum(0.0, geo.lengths - L + p.pretension / p.k)
    fk = geo.frames
    U = 0.5 * p.k * float(stretch @ stretch) - float(F @ fk.tip)
    if p.has_gravity:
        g = np.asarray(p.gravity)
        U -= p.tip_mass * float(g @ fk.tip) + p.segment_mass * float(fk.com.sum(axis=0) @ g)
    return U + model.energy(geo)


def joint_moments(
    p: RobotParams,
    theta: np.ndarray,
    L: np.ndarray,
    F: np.ndarray,
    frame: str = "base",
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
) -> np.ndarray:
    """Joint moments M_i = -∂U/∂θ_i (n,), N·m, with inputs validated."""
    theta = check_vector("joint angles", theta, p.n_joints)
    L = check_vector("cable lengths", L, 4)
    F = check_vector("tip force", F, 3)
    return moments_and_stiffness(p, theta, L, F, check_frame(frame), effects, slide).moments


def potential_energy(
    p: RobotParams,
    theta: np.ndarray,
    L: np.ndarray,
    F: np.ndarray,
    effects: Effects = NOMINAL,
) -> float:
    """U(θ) of SPEC §4 (J) for a recorded base-frame tip force; friction is not conservative."""
    theta = check_vector("joint angles", theta, p.n_joints)
    L = check_vector("cable lengths", L, 4)
    F = check_vector("tip force", F, 3)
    model = Model(p, effects)
    L, F = model.inputs(L, F)
    return potential_at(model, configuration_terms(p, theta), L, F)
