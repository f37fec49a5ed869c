"""The configuration terms of the statics: everything that depends on the joint angles θ alone.

`configuration_terms(p, θ)` is the costly, input-free part of a tick (frames, cable spans
and their derivatives, the tip Jacobian, the contact points' rolling, the gravity moments
and their Jacobian); `statics.combine_terms` turns a `Geometry` and the inputs (L, F) into
moments and stiffness, and the effect units' hooks read it (`solver.effects.base`).  The
compiled tick fills the same fields in place (`kernels.Workspace`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cables import span_terms
from .kinematics import Frames, cross, forward_kinematics
from .params import RobotParams
from .structured import Stiffness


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
