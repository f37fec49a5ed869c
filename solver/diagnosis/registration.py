"""Fitting the tracker's registration (SPEC §7 `measurement`): the mapped prediction and
its analytic Jacobian, and a closed-form start.

The registration is the 6-vector ν = (t, ρ): a base-frame point p is seen by the tracker
at y = R(ρ)·p + t, R = exp([ρ]×).  Its derivatives are

    ∂y/∂t = I,      ∂y/∂ρ = -[R·p]× · J_l(ρ),

J_l the left Jacobian of SO(3), J_l(ρ) = I + (1 - cos φ)/φ²·[ρ]× + (φ - sin φ)/φ³·[ρ]×²
(φ = |ρ|), and ∂y/∂π = R·∂p/∂π for any physics parameter π.
"""

from __future__ import annotations

import numpy as np

from ..kinematics import cross
from ..measurement import Registration, rotation_matrix, rotation_vector, skew

#: the registration's parameter labels, in order
LABELS = ("translation_x", "translation_y", "translation_z", "rotation_x", "rotation_y", "rotation_z")


def left_jacobian(rotation: np.ndarray) -> np.ndarray:
    """J_l(ρ) of SO(3) (3,3): R(ρ + δ) ≈ exp([J_l(ρ)·δ]×)·R(ρ)."""
    rho = np.asarray(rotation, dtype=float)
    phi = float(np.linalg.norm(rho))
    K = skew(rho)
    if phi < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - np.cos(phi)) / phi**2 * K + (phi - np.sin(phi)) / phi**3 * K @ K


def map_points(points: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Base-frame points (..., 3) as the tracker of registration ν = (t, ρ) sees them (m)."""
    return np.asarray(points) @ rotation_matrix(nu[3:]).T + nu[:3]


def map_derivatives(d_points: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """R·∂p/∂π for derivatives (..., 3, P) of base-frame points."""
    return np.einsum("xy,...yp->...xp", rotation_matrix(nu[3:]), d_points)


def registration_jacobian(points: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """∂y/∂ν (..., 3, 6) of the mapped points y = R·p + t, columns (t, ρ)."""
    p = np.asarray(points)
    Rp = p @ rotation_matrix(nu[3:]).T
    Jl = left_jacobian(nu[3:])
    # column k of -[Rp]× J_l is (J_l e_k) × Rp
    rot = cross(np.broadcast_to(Jl.T, (*Rp.shape[:-1], 3, 3)), Rp[..., None, :])  # (..., k, x)
    out = np.empty((*p.shape, 6))
    out[..., :3] = np.eye(3)
    out[..., 3:] = np.swapaxes(rot, -1, -2)
    return out


def kabsch(model: np.ndarray, measured: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """ν = (t, ρ) minimising Σ w_k |q_k - (R·p_k + t)|² over points p (model, base frame) and
    q (measured, tracker frame), (K,3) each, weights (K,) (weighted Kabsch, proper rotation)."""
    w = weights / weights.sum()
    pc, qc = w @ model, w @ measured
    H = ((model - pc) * w[:, None]).T @ (measured - qc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return np.concatenate([qc - R @ pc, rotation_vector(R)])


def as_registration(nu: np.ndarray) -> Registration:
    """The `Registration` of ν."""
    return Registration(tuple(float(x) for x in nu[:3]), tuple(float(x) for x in nu[3:]))
