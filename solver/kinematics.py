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

import numpy as np

from .params import RobotParams


def is_pan(n: int) -> np.ndarray:
    """Boolean mask of the pan joints (1-based odd joints, 0-based even indices)."""
    return np.arange(n) % 2 == 0


def axis_rotations(pan: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rot_i(angle_i) for each joint: about x where `pan`, else about y; shape (n, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    n = angle.shape[0]
    R = np.zeros((n, 3, 3))
    # about x: [[1,0,0],[0,c,-s],[0,s,c]]; about y: [[c,0,s],[0,1,0],[-s,0,c]]
    R[:, 0, 0] = np.where(pan, 1.0, c)
    R[:, 1, 1] = np.where(pan, c, 1.0)
    R[:, 2, 2] = c
    R[:, 1, 2] = np.where(pan, -s, 0.0)
    R[:, 2, 1] = np.where(pan, s, 0.0)
    R[:, 0, 2] = np.where(pan, 0.0, s)
    R[:, 2, 0] = np.where(pan, 0.0, -s)
    return R


def _rotate_z(pan: np.ndarray, angle: np.ndarray, length: float) -> np.ndarray:
    """Rot_i(angle_i) · (0, 0, length) for each joint, shape (n, 3)."""
    s, c = length * np.sin(angle), length * np.cos(angle)
    return np.stack([np.where(pan, 0.0, s), np.where(pan, -s, 0.0), c], axis=1)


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
    pan = is_pan(n)
    R = axis_rotations(pan, theta)
    # relative transform U_{i-1} -> U_i: rotation Rot(θ), translation Rot(θ/2)(0,0,2r) - Rot(θ)(0,0,d)
    rel = np.zeros((n + 1, 4, 4))
    rel[0] = np.eye(4)
    rel[1:, :3, :3] = R
    rel[1:, :3, 3] = _rotate_z(pan, theta / 2, 2 * r) - _rotate_z(pan, theta, d)
    rel[1:, 3, 3] = 1.0
    T_up = _prefix_products(rel)
    R_up, o_up = T_up[:, :3, :3], T_up[:, :3, 3]
    R_prev = R_up[:-1]
    axes = np.where(pan[:, None], R_prev[:, :, 0], R_prev[:, :, 1])
    contacts = o_up[:-1] + np.einsum("nij,nj->ni", R_prev, _rotate_z(pan, theta / 2, r))
    z_dist = R_up[1:, :, 2]
    markers = o_up[1:] + z_dist * (d - r)
    com = o_up[1:] + z_dist * (d + p.segment_height / 2 - r)
    tip = o_up[-1] + R_up[-1][:, 2] * (d + p.tip_offset - r)
    return Frames(R_up, o_up, axes, contacts, markers, com, tip)


def point_jacobian(fk: Frames, point: np.ndarray, segment: int) -> np.ndarray:
    """∂point/∂θ (3, n) of a point fixed to `segment` (1..n): columns ω_b × (p - c_b), b ≤ segment."""
    J = np.cross(fk.axes, point - fk.contacts).T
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
