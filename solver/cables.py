"""Cable spans, path lengths and their derivatives (SPEC §3).

Across joint i, cable j leaves segment i-1 at U_{i-1}·(hx, hy, +c) and enters
segment i at D_i·(hx, hy, -c), with p = hy (pan) or hx (tilt) and c = √(r² - p²).
In the frame U_{i-1}·Rot_i(θ_i/2) both points lie on one line along z, so the span
has the closed form

    g_ij(θ_i) = 2r - 2c·cos(θ_i/2) + 2σ_i·p·sin(θ_i/2) = 2r(1 - cos(θ_i/2 - α_ij)) >= 0,

with σ_i = +1 for pan, -1 for tilt.  A span depends on its own joint only, so the
Jacobian ∂l_j/∂θ_i is the (n, 4) array of dg_ij/dθ_i and the Hessian of each l_j is
diagonal.  The span leans θ_i/2 from both segment axes: the cable wraps |θ_i|/2 at
each of the two holes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .kinematics import is_pan
from .params import RobotParams


@dataclass(frozen=True)
class CableGeometry:
    """Per joint and cable: σ·p (n,4) and c (n,4), metres; r the rolling radius."""

    sp: np.ndarray
    c: np.ndarray
    r: float


@lru_cache(maxsize=64)
def cable_geometry(p: RobotParams) -> CableGeometry:
    """The constant hole geometry of every (joint, cable) pair of robot `p`."""
    pan = is_pan(p.n_joints)[:, None]
    hx, hy = p.holes[:, 0][None, :], p.holes[:, 1][None, :]
    sp = np.where(pan, hy, -hx)
    c = np.sqrt(p.rolling_radius**2 - np.where(pan, hy, hx) ** 2)
    for a in (sp, c):
        a.setflags(write=False)
    return CableGeometry(sp, c, p.rolling_radius)


def _check_theta(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (p.n_joints,):
        raise ValueError(f"joint angles must have shape ({p.n_joints},), got {theta.shape}")
    return theta


def span_lengths(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    """g_ij: length of cable j's free span across joint i (n, 4), metres."""
    return span_terms(p, theta)[0]


def span_terms(p: RobotParams, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g_ij, dg_ij/dθ_i and d²g_ij/dθ_i² (each (n, 4): m, m/rad, m/rad²) from one set of trig."""
    geo = cable_geometry(p)
    h = _check_theta(p, theta)[:, None] / 2
    s, c = np.sin(h), np.cos(h)
    cc, ss = geo.c * c, geo.sp * s
    return 2 * geo.r - 2 * cc + 2 * ss, geo.c * s + geo.sp * c, 0.5 * (cc - ss)


def cable_lengths(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    """Path lengths l_j(θ) = Σ_i g_ij (4,), metres."""
    return span_lengths(p, theta).sum(axis=0)


def cable_jacobian(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    """∂l_j/∂θ_i as a (4, n) matrix, m/rad."""
    return span_terms(p, theta)[1].T
