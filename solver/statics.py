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
from .kinematics import Frames, forward_kinematics
from .params import RobotParams

FRAMES = ("base", "tip")


def check_vector(name: str, value: object, size: int) -> np.ndarray:
    """`value` as a finite float vector of `size` entries, or a ValueError saying why not."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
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


def point_loads(
    p: RobotParams, fk: Frames, F_base: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point forces on the chain: points (m,3), forces (m,3) N, carrying segment (m,) in 1..n."""
    n = p.n_joints
    points, forces, segs = [fk.tip], [F_base], [n]
    if p.has_gravity:
        g = np.asarray(p.gravity)
        if p.tip_mass > 0:
            points.append(fk.tip)
            forces.append(p.tip_mass * g)
            segs.append(n)
        if p.segment_mass > 0:
            points.extend(fk.com)
            forces.extend(np.broadcast_to(p.segment_mass * g, (n, 3)))
            segs.extend(range(1, n + 1))
    return np.asarray(points), np.asarray(forces), np.asarray(segs)


def _suffix_sum(per_segment: np.ndarray) -> np.ndarray:
    """Σ over segments s >= b of per-segment values, for b = 1..n (axis 0)."""
    return np.cumsum(per_segment[::-1], axis=0)[::-1]


def load_moments_and_stiffness(
    fk: Frames, points: np.ndarray, forces: np.ndarray, segs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """M_b = Σ_{s_k >= b} f_k·(ω_b × (p_k - c_b)) and its Jacobian for base-frame point forces.

    With suffix sums over the carrying segment, ∂²p/∂θ_a∂θ_b = ω_a × (ω_b × (p - c_b))
    (a < b) sums to K_ab = ω_a·Q_b, Q_b = (G_b - tr(G_b)·I)·ω_b, G_b = Σ (p_k - c_b) f_kᵀ;
    the diagonal adds the contact point's own rolling, ∂c_b/∂θ_b = ½ ω_b × (c_b - o_b).
    """
    n = fk.axes.shape[0]
    idx = segs - 1
    F_seg = np.zeros((n, 3))
    PxF_seg = np.zeros((n, 3))
    PF_seg = np.zeros((n, 3, 3))
    np.add.at(F_seg, idx, forces)
    np.add.at(PxF_seg, idx, np.cross(points, forces))
    np.add.at(PF_seg, idx, points[:, :, None] * forces[:, None, :])
    Fs, PxF, PF = _suffix_sum(F_seg), _suffix_sum(PxF_seg), _suffix_sum(PF_seg)
    w, c = fk.axes, fk.contacts
    M = np.einsum("ni,ni->n", w, PxF - np.cross(c, Fs))
    G = PF - c[:, :, None] * Fs[:, None, :]
    trace = np.einsum("nii->n", G)
    Q = np.einsum("nij,nj->ni", G, w) - trace[:, None] * w
    A = w @ Q.T
    upper = np.triu(A, 1)
    roll = 0.5 * np.cross(w, c - fk.joint_origins)
    diag = np.diag(A) - np.einsum("ni,ni->n", Fs, np.cross(w, roll))
    return M, upper + upper.T + np.diag(diag)


@dataclass(frozen=True)
class StaticsTerms:
    """Moments M (n,) N·m, their Jacobian K = ∂M/∂θ (n,n) N·m/rad, tensions (4,) N, frames."""

    moments: np.ndarray
    stiffness: np.ndarray
    tensions: np.ndarray
    frames: Frames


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

    `slide` (4,) gives each cable's sliding direction for friction (+1 hauled in,
    -1 paid out, 0 stuck); it is ignored when `effects.cable_friction` is zero.
    """
    theta = np.asarray(theta, dtype=float)
    fk = forward_kinematics(p, theta)
    g, G, G2 = span_terms(p, theta)
    T = np.maximum(0.0, p.pretension + p.k * (g.sum(axis=0) - L))
    dT = p.k * (T > 0)  # ∂T_j/∂l_j
    mu = effects.cable_friction
    if mu > 0 and slide is not None and np.any(slide):
        fac, _, dbeta = friction_factors(theta, mu, np.asarray(slide, dtype=float))
        TG = T * fac * G  # T_ij·∂g_ij/∂θ_i
        M = -TG.sum(axis=1)
        K = -(fac * G * dT) @ G.T - np.diag((T * fac * G2).sum(axis=1))
        K += (mu * (TG * slide).sum(axis=1))[:, None] * dbeta
    else:
        M = -G @ T
        K = -(G * dT) @ G.T - np.diag(G2 @ T)
    F_base = fk.tip_rotation @ F if frame == "tip" else F
    ML, KL = load_moments_and_stiffness(fk, *point_loads(p, fk, F_base))
    M = M + ML
    K = K + KL
    if frame == "tip":
        J_tip = np.cross(fk.axes, fk.tip - fk.contacts)
        K += np.cross(F_base, J_tip) @ fk.axes.T
    if effects.joint_stiffness:
        M = M - effects.joint_stiffness * theta
        K = K - effects.joint_stiffness * np.eye(p.n_joints)
    return StaticsTerms(M, K, T, fk)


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
    fk = forward_kinematics(p, theta)
    stretch = np.maximum(0.0, cable_lengths(p, theta) - L + p.pretension / p.k)
    U = 0.5 * p.k * float(stretch @ stretch) - float(F @ fk.tip)
    if p.has_gravity:
        g = np.asarray(p.gravity)
        U -= p.tip_mass * float(g @ fk.tip) + p.segment_mass * float(fk.com.sum(axis=0) @ g)
    return U + 0.5 * effects.joint_stiffness * float(theta @ theta)
