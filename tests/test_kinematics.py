"""Kinematics (SPEC §2) against the straight pose and an independent PoE implementation."""

import modern_robotics as mr
import numpy as np
import pytest

from solver import RobotParams, forward_kinematics, kinematic_angles
from solver.kinematics import point_jacobian, tip_quaternion

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

RNG = np.random.default_rng(7)


def _paper_poe(p: RobotParams, theta: np.ndarray, z_offset: float) -> np.ndarray:
    """modern_robotics FKinSpace with the paper's screws: two θ/2 revolutes 2r apart per joint,
    then -d along z; returns the pose of the body point at `z_offset` along segment n's axis
    beyond {n_down}."""
    r, d = p.rolling_radius, p.d
    screws, angles = [], []
    z = 0.0
    for i in range(p.n_joints):
        w = np.array([1.0, 0, 0]) if i % 2 == 0 else np.array([0, 1.0, 0])
        for q_z in (z, z + 2 * r):
            q = np.array([0, 0, q_z])
            screws.append(np.concatenate([w, -np.cross(w, q)]))
            angles.append(theta[i] / 2)
        z += 2 * r - d
    home = np.eye(4)
    home[2, 3] = z + d + z_offset
    return mr.FKinSpace(home, np.array(screws).T, np.array(angles))


@pytest.mark.parametrize("n", [2, 10, 20])
def test_straight_pose(n):
    p = RobotParams(n_joints=n)
    fk = forward_kinematics(p, np.zeros(n))
    assert fk.tip == pytest.approx([0, 0, (n - 1) * p.segment_height + p.rolling_radius + p.tip_offset])
    assert np.allclose(fk.tip_rotation, np.eye(3))
    heights = np.arange(n) * p.segment_height + p.rolling_radius
    assert np.allclose(fk.markers[:, 2], heights) and np.allclose(fk.markers[:, :2], 0)


@pytest.mark.parametrize("n", [10, 20])
def test_matches_modern_robotics_product_of_exponentials(n):
    p = RobotParams(n_joints=n)
    for _ in range(20):
        theta = RNG.uniform(-p.joint_limit, p.joint_limit, n)
        fk = forward_kinematics(p, theta)
        T = _paper_poe(p, theta, p.tip_offset - p.rolling_radius)
        assert np.abs(T[:3, 3] - fk.tip).max() < 1e-12
        assert np.abs(T[:3, :3] - fk.tip_rotation).max() < 1e-12


def test_rotations_are_orthonormal():
    p = RobotParams()
    fk = forward_kinematics(p, RNG.uniform(-0.35, 0.35, 10))
    for R in fk.R_up:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_sign_conventions_and_pan_tilt_symmetry():
    p = RobotParams()
    pan = forward_kinematics(p, kinematic_angles(p, 0.8, 0.0)).tip
    tilt = forward_kinematics(p, kinematic_angles(p, 0.0, 0.8)).tip
    assert pan[1] < 0 and abs(pan[0]) < 1e-15  # positive pan moves the tip towards -y
    assert tilt[0] > 0 and abs(tilt[1]) < 1e-15  # positive tilt moves it towards +x
    # bending the other way mirrors the tip in the bending plane, for pan and tilt alike
    neg_pan = forward_kinematics(p, kinematic_angles(p, -0.8, 0.0)).tip
    neg_tilt = forward_kinematics(p, kinematic_angles(p, 0.0, -0.8)).tip
    assert neg_pan == pytest.approx(pan * np.array([1, -1, 1]), abs=1e-15)
    assert neg_tilt == pytest.approx(tilt * np.array([-1, 1, 1]), abs=1e-15)
    # the tilt joints are the distal ones of each pair, so the same bend reaches less far out
    assert 0 < np.hypot(*tilt[:2]) < np.hypot(*pan[:2])


def test_contact_point_is_midway_between_pivots():
    p = RobotParams()
    theta = RNG.uniform(-0.35, 0.35, 10)
    fk = forward_kinematics(p, theta)
    # the contact point lies at distance r from the joint's first pivot, o_i
    dist = np.linalg.norm(fk.contacts - fk.joint_origins, axis=1)
    assert np.allclose(dist, p.rolling_radius)


def test_point_jacobian_matches_finite_differences():
    p = RobotParams()
    theta = RNG.uniform(-0.3, 0.3, 10)
    fk = forward_kinematics(p, theta)
    J = point_jacobian(fk, fk.tip, p.n_joints)
    Jm = point_jacobian(fk, fk.markers[4], 5)
    h = 1e-7
    for i in range(10):
        e = np.zeros(10)
        e[i] = h
        a, b = forward_kinematics(p, theta + e), forward_kinematics(p, theta - e)
        assert np.allclose((a.tip - b.tip) / (2 * h), J[:, i], atol=1e-9)
        assert np.allclose((a.markers[4] - b.markers[4]) / (2 * h), Jm[:, i], atol=1e-9)


def test_quaternion_represents_rotation():
    p = RobotParams()
    for _ in range(10):
        R = forward_kinematics(p, RNG.uniform(-0.35, 0.35, 10)).tip_rotation
        x, y, z, w = tip_quaternion(R)
        Rq = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        assert np.allclose(Rq, R, atol=1e-12) and w >= 0


def test_bad_shape_is_a_value_error():
    with pytest.raises(ValueError, match="shape"):
        forward_kinematics(RobotParams(), np.zeros(9))
