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


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product a × b of (..., 3) arrays (a faster np.cross for small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


@lru_cache(maxsize=32)
def _joint_layout(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constants of an n-joint chain: transform coefficients for (1, cos θ, sin θ, t_x, t_z)
    of a pan (5, 16) and a tilt (5, 16) joint, and per joint the column of R_{i-1} that is
    the joint axis and the signed column that the half-angle tilts the z axis towards.

    Rot_x(θ) = [[1,0,0],[0,c,-s],[0,s,c]] with offset (0, -t_x, t_z);
    Rot_y(θ) = [[c,0,s],[0,1,0],[-s,0,c]] with offset (t_x, 0, t_z).
    """
    pan = np.zeros((5, 4, 4))
    tilt = np.zeros((5, 4, 4))
    for C in (pan, tilt):
        C[0, 3, 3] = C[1, 2, 2] = C[4, 2, 3] = 1.0
    pan[0, 0, 0] = pan[1, 1, 1] = pan[2, 2, 1] = 1.0
    pan[2, 1, 2] = pan[3, 1, 3] = -1.0
    tilt[1, 0, 0] = tilt[0, 1, 1] = tilt[2, 0, 2] = tilt[3, 0, 3] = 1.0
    tilt[2, 2, 0] = -1.0
    mask = is_pan(n)
    axis_col = np.where(mask, 0, 1)
    bend_col = np.where(mask, 1, 0)
    bend_sign = np.where(mask, -1.0, 1.0)[:, None]
    out = (pan.reshape(5, 16), tilt.reshape(5, 16), np.stack([axis_col, bend_col]), bend_sign)
    for arr in out:
        arr.setflags(write=False)
    return out


def _joint_transforms(theta: np.ndarray, r: float, d: float) -> np.ndarray:
    """Relative transforms U_{i-1} -> U_i, stacked after an identity: shape (n+1, 4, 4).

    Rotation Rot_i(θ_i); translation Rot_i(θ_i/2)·(0,0,2r) - Rot_i(θ_i)·(0,0,d), whose
    in-plane part is t_x = 2r·sin(θ/2) - d·sin θ and axial part t_z = 2r·cos(θ/2) - d·cos θ.
    """
    n = theta.shape[0]
    c, s = np.cos(theta), np.sin(theta)
    half = theta / 2
    values = np.stack([np.ones(n), c, s, 2 * r * np.sin(half) - d * s, 2 * r * np.cos(half) - d * c], axis=1)
    pan, tilt, _, _ = _joint_layout(n)
    T = np.empty((n + 1, 16))
    T[0] = np.eye(4).ravel()
    T[1::2] = values[0::2] @ pan
    T[2::2] = values[1::2] @ tilt
    return T.reshape(n + 1, 4, 4)


def _prefix_products(T: np.ndarray) -> np.ndarray:
    """Cumulative products T_0·T_1·…·T_i of a stack of 4x4 transforms (log-depth scan)."""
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
    """Frames, contact points, markers and tip of configuration θ (rad), SPEC §2."""
    theta = np.asarray(theta, dtype=float)
    n = p.n_joints
    if theta.shape != (n,):
        raise ValueError(f"joint angles must have shape ({n},), got {theta.shape}")
    r, d = p.rolling_radius, p.d
    T_up = _prefix_products(_joint_transforms(theta, r, d))
    R_up, o_up = T_up[:, :3, :3], T_up[:, :3, 3]
    R_prev = R_up[:-1]
    _, _, cols, bend_sign = _joint_layout(n)
    idx = np.arange(n)
    axes = R_prev[idx, :, cols[0]]
    # c_i = o_i + R_{i-1}·Rot_i(θ_i/2)·(0,0,r): the local z axis tilted by θ_i/2
    half = theta[:, None] / 2
    contacts = o_up[:-1] + r * (
        R_prev[idx, :, cols[1]] * (bend_sign * np.sin(half)) + R_prev[:, :, 2] * np.cos(half)
    )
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
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    m = R
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    quat = np.asarray(q)
    if quat[3] < 0:
        quat = -quat
    return quat / np.linalg.norm(quat)


def kinematic_angles(p: RobotParams, bend_x: float, bend_y: float) -> np.ndarray:
    """The paper's equal-angle model: every pan joint Θ_x/(n/2), every tilt joint Θ_y/(n/2) (rad)."""
    n = p.n_joints
    return np.where(is_pan(n), bend_x, bend_y) / (n / 2)
