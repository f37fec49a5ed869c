"""Statics of the cable-driven chain (SPEC §4, paper eqs. 10-13).

Cables are tension-only linear springs with pretension,

    T_j = max(0, T_pre + k·(l_j(θ) - L_j)),

a tip force F acts at the tip point (base frame, or the tip frame as a follower
force), masses hang in `gravity`.  The potential energy is

    U(θ) = Σ_j (k/2)·max(0, l_j - L_j + T_pre/k)² - F·p_tip - Σ m·g·p_com (+ κ/2·|θ|²)

and the joint moment is M_i = -∂U/∂θ_i: the moment about joint i's contact line of
every force on the sub-chain distal to joint i.  `moments_and_stiffness` returns M
and its exact Jacobian K = ∂M/∂θ (N·m/rad) from analytic derivatives: the
equilibrium solver's linearisation.  Effects of `effects.py` (friction, joint
stiffness) enter as extra terms here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cables import cable_lengths, span_terms
from .effects import NOMINAL, Effects, friction_factors
from .kinematics import Frames, cross, forward_kinematics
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


def gravity_loads(p: RobotParams, fk: Frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights per segment s = 1..n: Σf (n,3) N, Σ p×f (n,3) N·m, Σ p fᵀ (n,3,3) N·m.

    Segment i's mass sits at its centre D_i·(0,0,h/2-r); the tip mass at the tip point.
    """
    g = np.asarray(p.gravity)
    n = p.n_joints
    F_seg = np.broadcast_to(p.segment_mass * g, (n, 3)).copy()
    PxF = cross(fk.com, F_seg)
    PF = fk.com[:, :, None] * F_seg[:, None, :]
    f_tip = p.tip_mass * g
    F_seg[-1] += f_tip
    PxF[-1] += cross(fk.tip, f_tip)
    PF[-1] += np.outer(fk.tip, f_tip)
    return F_seg, PxF, PF


def _suffix_sum(per_segment: np.ndarray) -> np.ndarray:
    """Σ over segments s >= b of per-segment values, for b = 1..n (axis 0)."""
    return np.cumsum(per_segment[::-1], axis=0)[::-1]


def load_moments_and_stiffness(
    fk: Frames, contact_roll: np.ndarray, F_seg: np.ndarray, PxF_seg: np.ndarray,
    PF_seg: np.ndarray,
) -> tuple[np.ndarray, Stiffness]:
    """M_b = Σ_{s >= b} f·(ω_b × (p - c_b)) and ∂M/∂θ for base-frame forces fixed to segments.

    With suffix sums over the carrying segment, ∂²p/∂θ_a∂θ_b = ω_a × (ω_b × (p - c_b))
    (a < b) sums to K_ab = ω_a·Q_b, Q_b = (G_b - tr(G_b)·I)·ω_b, G_b = Σ (p - c_b) fᵀ:
    semiseparable on the generators (ω, Q); the diagonal adds the contact point's own
    rolling, `contact_roll` = ω_b × ∂c_b/∂θ_b.
    """
    Fs, PxF, PF = _suffix_sum(F_seg), _suffix_sum(PxF_seg), _suffix_sum(PF_seg)
    w, c = fk.axes, fk.contacts
    M = np.einsum("ni,ni->n", w, PxF - cross(c, Fs))
    G = PF - c[:, :, None] * Fs[:, None, :]
    trace = np.einsum("nii->n", G)
    Q = np.einsum("nij,nj->ni", G, w) - trace[:, None] * w
    diag = np.einsum("ni,ni->n", w, Q) - np.einsum("ni,ni->n", Fs, contact_roll)
    return M, Stiffness.symmetric(diag, w, Q)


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
class Geometry:
    """Everything the statics needs that depends on the configuration θ alone.

    frames; spans g_ij (n,4) and path lengths l (4,) m; dg_ij/dθ_i and d²g_ij/dθ_i² (n,4); the tip Jacobian
    rows J_a = ω_a × (p_tip - c_a) (n,3) m/rad; ω_a × ∂c_a/∂θ_a (n,3) m/rad², the
    contact point's own rolling; the gravity moments (n,) and their Jacobian (generator
    form, `structured.Stiffness`), or None.
    """

    theta: np.ndarray
    frames: Frames
    spans: np.ndarray
    lengths: np.ndarray
    dg: np.ndarray
    d2g: np.ndarray
    tip_jacobian: np.ndarray
    contact_roll: np.ndarray
    gravity: tuple[np.ndarray, Stiffness] | None


def configuration_terms(p: RobotParams, theta: np.ndarray) -> Geometry:
    """Kinematics, cable spans and load derivatives at θ: the costly, input-free part."""
    fk = forward_kinematics(p, theta)
    g, dg, d2g = span_terms(p, theta)
    w = fk.axes
    J = cross(w, fk.tip - fk.contacts)
    # ω × ∂c/∂θ = ω × (½ ω × (c - o)) = -½ (c - o), since c - o is perpendicular to the axis ω
    roll = -0.5 * (fk.contacts - fk.joint_origins)
    grav = None
    if p.has_gravity:
        grav = load_moments_and_stiffness(fk, roll, *gravity_loads(p, fk))
    return Geometry(theta, fk, g, g.sum(axis=0), dg, d2g, J, roll, grav)


@dataclass(frozen=True)
class StaticsTerms:
    """Moments M (n,) N·m, their Jacobian K = ∂M/∂θ N·m/rad in O(n) generator form
    (`structured.Stiffness`; None when not asked for), actuator-side tensions (4,) N, frames."""

    moments: np.ndarray
    jacobian: Stiffness | None
    tensions: np.ndarray
    frames: Frames

    @property
    def stiffness(self) -> np.ndarray | None:
        """K as a dense (n,n) array, built on each access in O(n²): for callers that need
        the matrix itself (sensitivities, tests); the solver uses `jacobian`."""
        return None if self.jacobian is None else self.jacobian.dense()


def spring_tensions(p: RobotParams, geo: Geometry, L: np.ndarray) -> np.ndarray:
    """T_pre + k(l_j - L_j) (4,) N: the cables' spring law before the tension-only clamp
    (negative while a cable is slack)."""
    return p.pretension + p.k * (geo.lengths - L)


def combine_terms(
    p: RobotParams,
    geo: Geometry,
    L: np.ndarray,
    F: np.ndarray,
    frame: str = "base",
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
    with_stiffness: bool = True,
) -> StaticsTerms:
    """M (and K unless `with_stiffness` is False) at `geo` for commands L (m), tip force F (N)
    in `frame`: the cheap, per-input part of the statics."""
    G = geo.dg
    T = np.maximum(0.0, spring_tensions(p, geo, L))
    if _has_friction(effects, slide):
        fac = friction_factors(geo.theta, effects.cable_friction, slide, False)[0]
        M = -(T * fac * G).sum(axis=1)
    else:
        M = -G @ T
    fk = geo.frames
    M += geo.tip_jacobian @ (fk.tip_rotation @ F if frame == "tip" else F)
    if geo.gravity is not None:
        M += geo.gravity[0]
    if effects.joint_stiffness:
        M -= effects.joint_stiffness * geo.theta
    terms = StaticsTerms(M, None, T, fk)
    return with_stiffness_terms(p, geo, terms, F, frame, effects, slide) if with_stiffness else terms


def _has_friction(effects: Effects, slide: np.ndarray | None) -> bool:
    return effects.cable_friction > 0 and slide is not None and bool(np.asarray(slide).any())


def with_stiffness_terms(
    p: RobotParams,
    geo: Geometry,
    terms: StaticsTerms,
    F: np.ndarray,
    frame: str = "base",
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
) -> StaticsTerms:
    """`terms` (from `combine_terms` at `geo` for the same inputs) with K = ∂M/∂θ added, in
    O(n) generator form (`structured.Stiffness`, `.dense()` for the matrix)."""
    T, fk = terms.tensions, geo.frames
    K = cable_stiffness(p, geo, T, p.k * (T > 0), effects, slide)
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
    if effects.joint_stiffness:
        K = K.plus_diagonal(-effects.joint_stiffness)
    return StaticsTerms(terms.moments, K, T, fk)


def cable_stiffness(
    p: RobotParams,
    geo: Geometry,
    T: np.ndarray,
    dT: np.ndarray,
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
    switched: np.ndarray | None = None,
) -> Stiffness:
    """∂M/∂θ of the cable moments M = -Σ_j T_ij·g'_ij for span tensions T_ij = T_j (or
    T_j·exp(-μE_ij) with friction) and ∂T_j/∂l_j = dT (4,): -Σ_j dT_j·g_j g_jᵀ (rank 4,
    g_j = ∂l_j/∂θ, rows weighted by the friction factors), the diagonal -Σ_j T_ij·g''_ij,
    and with friction μ·Σ_j T_ij·g'_ij·∂E_ij/∂θ_m, strictly lower triangular on the
    generators of `friction_factors` plus its diagonal.  `switched` (4,) scales the rank-4
    part per cable instead of dT's mask (the tension switch's change)."""
    G = geo.dg
    dT = dT if switched is None else p.k * switched
    if not _has_friction(effects, slide):
        return Stiffness.symmetric(-(G * G) @ dT - geo.d2g @ T, G, -G * dT)
    mu = effects.cable_friction
    fac, (both, first) = friction_factors(geo.theta, mu, slide, True)
    C = T * fac * G
    K = Stiffness.low_rank(-fac * G * dT, G)
    lower = Stiffness.strictly_lower(mu * np.einsum("ij,ij->i", C, first) - (T * fac * geo.d2g).sum(axis=1),
                                     mu * C, both)
    return K + lower


def tension_switch(
    p: RobotParams,
    geo: Geometry,
    terms: StaticsTerms,
    L: np.ndarray,
    taut: np.ndarray,
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
) -> tuple[np.ndarray, Stiffness]:
    """(ΔM, ΔK) (n,) N·m and N·m/rad (generator form) that turn `terms` at `geo` into the
    moments and Jacobian of the springs taken on the other side of their kink: cables in
    the mask `taut` (4,) carry T = T_pre + k(l - L) (negative while slack), the others none.

    The tension max(0, ·) is piecewise linear; a step that makes a slack cable taut (or a
    taut one slack) is modelled on the piece it ends on (an active-set step)."""
    T_model = np.where(taut, spring_tensions(p, geo, L), 0.0)
    dT = T_model - terms.tensions
    switched = taut.astype(float) - (terms.tensions > 0)
    friction = _has_friction(effects, slide)
    C = geo.dg * friction_factors(geo.theta, effects.cable_friction, slide, False)[0] if friction else geo.dg
    dM = -C @ dT
    return dM, cable_stiffness(p, geo, dT, dT, effects, slide, switched)


def moments_and_stiffness(
    p: RobotParams,
    theta: np.ndarray,
    L: np.ndarray,
    F: np.ndarray,
    frame: str = "base",
    effects: Effects = NOMINAL,
    slide: np.ndarray | None = None,
) -> StaticsTerms:
    """Joint moments M(θ) and K = ∂M/∂θ for commands L (m), tip force F (N) in `frame`.

    `slide` gives the cables' sliding directions for friction (+1 hauled in, -1 paid out,
    0 stuck): (4,) one per cable, or (2n-1, 4) one per hole (`effects.friction_factors`);
    it is ignored when `effects.cable_friction` is zero.
    """
    geo = configuration_terms(p, np.asarray(theta, dtype=float))
    return combine_terms(p, geo, L, F, frame, effects, slide)


def potential_at(
    p: RobotParams, geo: Geometry, L: np.ndarray, F: np.ndarray, effects: Effects = NOMINAL
) -> float:
    """U(θ) (J) from already computed geometry, for a base-frame tip force."""
    stretch = np.maximum(0.0, geo.lengths - L + p.pretension / p.k)
    fk = geo.frames
    U = 0.5 * p.k * float(stretch @ stretch) - float(F @ fk.tip)
    if p.has_gravity:
        g = np.asarray(p.gravity)
        U -= p.tip_mass * float(g @ fk.tip) + p.segment_mass * float(fk.com.sum(axis=0) @ g)
    if effects.joint_stiffness:
        U += 0.5 * effects.joint_stiffness * float(geo.theta @ geo.theta)
    return U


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
    """U(θ) of SPEC §4 (J) for a base-frame tip force; friction is not conservative."""
    theta = check_vector("joint angles", theta, p.n_joints)
    L = check_vector("cable lengths", L, 4)
    F = check_vector("tip force", F, 3)
    return potential_at(p, configuration_terms(p, theta), L, F, effects)
