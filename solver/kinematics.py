"""Rolling-joint kinematics by product of exponentials (SPEC §2, paper eqs. 1-9).

Joint i (1..n) joins segment i-1 to segment i; odd joints pan (about x), even
joints tilt (about y).  A rolling joint of angle θ_i is two revolute motions of
θ_i/2 about parallel axes 2r apart:

    D_i = U_{i-1} · Rot_i(θ_i/2) · Tz(2r) · Rot_i(θ_i/2),    U_i = D_i · Tz(-d).

Its instantaneous screw axis passes through the contact point
c_i = U_{i-1} · Rot_i(θ_i/2) · (0, 0, r), so the velocity of any point p distal to
joint i is ω_i × (p - c_i) per unit θ̇_i.  Everything here is vectorised over joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .params import RobotParams


@lru_cache(maxsize=32)
def is_pan(n: int) -> np.ndarray:
    """Boolean mask of the pan joints (1-based odd joints, 0-based even indices); read-only."""
    mask = np.arange(n) % 2 == 0
    mask.setflags(write=False)
    return mask


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
_IDENTITY = np.eye(4).ravel()


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product a × b of (..., 3) arrays (a faster np.cross for small arrays)."""
    return a.take(_NEXT, -1) * b.take(_PREV, -1) - a.take(_PREV, -1) * b.take(_NEXT, -1)


def rolling_halves(axis: str, c: float, s: float, r: float, d: float) -> tuple[np.ndarray, np.ndarray]:
    """The two half-motions of a rolling joint about `axis` ("x" pan, "y" tilt) with
    c = cos(θ/2), s = sin(θ/2): A = Rot(θ/2) and B = Tz(2r)·Rot(θ/2)·Tz(-d), 4x4 each,
    so that U_{i-1}·A = the contact frame (origin o_i, z towards c_i) and U_{i-1}·A·B = U_i."""
    if axis == "x":
        R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    else:
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    A, B = np.eye(4), np.eye(4)
    A[:3, :3] = B[:3, :3] = R
    B[:3, 3] = (0.0, 0.0, 2 * r) - d * R[:, 2]
    return A, B


@lru_cache(maxsize=32)
def _chain_layout(n: int, r: float, d: float) -> np.ndarray:
    """Per joint the coefficients (n, 3, 32) that map (1, cos(θ/2), sin(θ/2)) to the 16 + 16
    entries of `rolling_halves` (A then B; both are affine in cos and sin); read-only."""

    def coefficients(axis: str) -> np.ndarray:
        f = [np.concatenate([m.ravel() for m in rolling_halves(axis, c, s, r, d)])
             for c, s in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))]
        return np.stack([f[0], f[1] - f[0], f[2] - f[0]])

    out = np.where(is_pan(n)[:, None, None], coefficients("x"), coefficients("y"))
    out.setflags(write=False)
    return out


def _prefix_products(T: np.ndarray) -> np.ndarray:
    """Cumulative products T_0·T_1·…·T_k of a stack of 4x4 transforms (log-depth scan)."""
    A = T.copy()
    shift = 1
    while shift < A.shape[0]:
        A[shift:] = A[:-shift] @ A[shift:]
        shift *= 2
    return A


@dataclass(frozen=True)
class Frames:
    """Forward kinematics of one configuration, base frame {s} = {0_up}, metres.

    R_up, o_up: rotation and origin of {i_up} for i = 0..n (shape (n+1,3,3), (n+1,3)).
    axes ω_i (n,3), contacts c_i (n,3), markers D_i·(0,0,-r) (n,3),
    com D_i·(0,0,h/2-r) (n,3), tip D_n·(0,0,L_ee-r) (3,) and its rotation (3,3).
    """

    R_up: np.ndarray
    o_up: np.ndarray
    axes: np.ndarray
    contacts: np.ndarray
    markers: np.ndarray
    com: np.ndarray
    tip: np.ndarray

    @property
    def tip_rotation(self) -> np.ndarray:
        """Rotation of {n_down} (= that of {n_up}) in the base frame."""
        return self.R_up[-1]

    @property
    def joint_origins(self) -> np.ndarray:
        """o_i: origin of {(i-1)_up}, the first half-rotation's pivot of joint i, (n,3)."""
        return self.o_up[:-1]


def forward_kinematics(p: RobotParams, theta: np.ndarray) -> Frames:
    """Frames, contact points, markers and tip of configuration θ (rad), SPEC §2.

    One product-of-exponentials scan over the 2n half-motions I, A_1, B_1, …, A_n, B_n
    (`rolling_halves`): the even prefixes are the frames {i_up}, the odd ones the contact
    frames U_{i-1}·Rot_i(θ_i/2), whose origin is o_i and whose z axis points to c_i.
    """
    theta = np.asarray(theta, dtype=float)
    n = p.n_joints
    if theta.shape != (n,):
        raise ValueError(f"joint angles must have shape ({n},), got {theta.shape}")
    r, d = p.rolling_radius, p.d
    half = 0.5 * theta
    trig = np.ones((n, 1, 3))
    trig[:, 0, 1] = np.cos(half)
    trig[:, 0, 2] = np.sin(half)
    chain = np.empty((2 * n + 1, 16))
    chain[0] = _IDENTITY
    chain[1:] = (trig @ _chain_layout(n, r, d)).reshape(2 * n, 16)
    P = _prefix_products(chain.reshape(2 * n + 1, 4, 4))
    up, mid = P[0::2], P[1::2]
    R_up, o_up = up[:, :3, :3], up[:, :3, 3]
    axes = np.empty((n, 3))
    axes[0::2] = mid[0::2, :3, 0]  # pan joints turn about their x axis,
    axes[1::2] = mid[1::2, :3, 1]  # tilt joints about their y axis
    contacts = mid[:, :3, 3] + r * mid[:, :3, 2]
    z_dist = R_up[1:, :, 2]
    markers = o_up[1:] + z_dist * (d - r)
    com = o_up[1:] + z_dist * (d + p.segment_height / 2 - r)
    tip = o_up[-1] + R_up[-1][:, 2] * (d + p.tip_offset - r)
    return Frames(R_up, o_up, axes, contacts, markers, com, tip)


def point_jacobian(fk: Frames, point: np.ndarray, segment: int) -> np.ndarray:
    """∂point/∂θ (3, n) of a point fixed to `segment` (1..n): columns ω_b × (p - c_b), b ≤ segment."""
    J = cross(fk.axes, point - fk.contacts).T
    J[:, segment:] = 0.0
    return J


def tip_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0 (in Python floats: a
    dozen scalar operations, cheaper than numpy's per-element overhead)."""
    m = np.asarray(R, dtype=float).tolist()
    t = m[0][0] + m[1][1] + m[2][2]
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [(m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, s / 4]
    else:
        diag = [m[0][0], m[1][1], m[2][2]]
        i = diag.index(max(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i][i] - m[j][j] - m[k][k])
        q = [0.0, 0.0, 0.0, (m[k][j] - m[j][k]) / s]
        q[i] = s / 4
        q[j] = (m[j][i] + m[i][j]) / s
        q[k] = (m[k][i] + m[i][k]) / s
    norm = math.hypot(*q) if q[3] >= 0 else -math.hypot(*q)
    return np.array([x / norm for x in q])


def kinematic_angles(p: RobotParams, bend_x: float, bend_y: float) -> np.ndarray:
    """The paper's equal-angle model: every pan joint Θ_x/(n/2), every tilt joint Θ_y/(n/2) (rad)."""
    n = p.n_joints
    return np.where(is_pan(n), bend_x, bend_y) / (n / 2)


def bend_of(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total bend |(Θ_x, Θ_y)| (rad) and bending direction atan2(Θ_y, Θ_x) (rad, from pan
    towards tilt) of configurations θ (..., n): Θ_x the sum of the pan joints (1st, 3rd, ...),
    Θ_y of the tilt joints; one value per configuration (0-d for one θ (n,))."""
    theta = np.asarray(theta, dtype=float)
    bx, by = theta[..., 0::2].sum(axis=-1), theta[..., 1::2].sum(axis=-1)
    return np.hypot(bx, by), np.arctan2(by, bx)

