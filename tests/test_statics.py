"""Statics (SPEC §4): moments against -∂U/∂θ and the stiffness matrix against ∂M/∂θ, by central
finite differences, with slack cables, tip forces in both frames, gravity, friction."""

import numpy as np
import pytest

from solver import (
    Effects,
    Model,
    RobotParams,
    State,
    cable_lengths,
    cable_tensions,
    forward_kinematics,
    joint_moments,
    moments_and_stiffness,
    potential_energy,
)
from solver.statics import combine_terms, configuration_terms, tension_switch
from tests.statics_cases import H, fd_jacobian, inputs_near

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

RNG = np.random.default_rng(11)

GRAVITY = RobotParams(segment_mass=2e-4, tip_mass=2e-3, gravity=(0.0, -9.81, 1.0))


def fd_moments(p, theta, L, F, effects):
    return fd_jacobian(lambda th: -potential_energy(p, th, L, F, effects), theta)[0]


def fd_stiffness(p, theta, L, F, frame, effects, slide):
    return fd_jacobian(lambda th: joint_moments(p, th, L, F, frame, effects, slide), theta)


def random_case(p, slack=False):
    return inputs_near(p, RNG.uniform(-0.3, 0.3, p.n_joints), RNG, slack)


@pytest.mark.parametrize(
    "p", [RobotParams(), GRAVITY, RobotParams(n_joints=20)], ids=["nominal", "gravity", "n20"]
)
@pytest.mark.parametrize("slack", [False, True])
def test_moments_are_minus_energy_gradient(p, slack):
    theta, L, F = random_case(p, slack)
    if slack:
        assert cable_tensions(p, theta, L)[1] == 0.0
    eff = Effects(joint_stiffness=0.02)
    assert np.abs(joint_moments(p, theta, L, F, effects=eff) - fd_moments(p, theta, L, F, eff)).max() < 1e-9


@pytest.mark.parametrize("p", [RobotParams(), GRAVITY], ids=["nominal", "gravity"])
@pytest.mark.parametrize("frame", ["base", "tip"])
@pytest.mark.parametrize(
    ("effects", "slide"),
    [
        (Effects(), None),
        (Effects(cable_friction=0.15, joint_stiffness=0.01), np.array([1.0, -1.0, 0.0, 1.0])),
    ],
    ids=["frictionless", "friction"],
)
def test_stiffness_matches_finite_differences(p, frame, effects, slide):
    for slack in (False, True):
        theta, L, F = random_case(p, slack)
        K = moments_and_stiffness(p, theta, L, F, frame, effects, slide).stiffness.dense()
        assert np.abs(K - fd_stiffness(p, theta, L, F, frame, effects, slide)).max() < 1e-8


def switched_model(p, theta, L, F, effects, slide, taut):
    """M and K of the springs re-modelled with the cables in `taut` taut (statics.tension_switch)."""
    model = Model(p, effects)
    state = State(model) if slide is None else State(model, slide=slide)
    geo = configuration_terms(p, theta)
    terms = combine_terms(model, geo, L, F, "base", state)
    dM, dK = tension_switch(model, geo, terms, L, taut, state)
    return terms.moments + dM, (terms.stiffness + dK).dense()


@pytest.mark.parametrize(
    ("effects", "slide"),
    [(Effects(), None), (Effects(cable_friction=0.15), np.array([1.0, -1.0, 0.0, 1.0]))],
    ids=["frictionless", "friction"],
)
@pytest.mark.parametrize("taut", [(True, True, True, True), (True, True, False, True)],
                         ids=["slack-made-taut", "slack-made-taut-taut-made-slack"])
def test_tension_switch_is_the_other_piece_of_the_spring_law(effects, slide, taut):
    """The re-modelled moments are those of T = T_pre + k(l - L) on the cables in `taut`
    (negative on the slack one) and nothing on the others, and their K matches finite
    differences."""
    p = RobotParams()
    taut = np.array(taut)
    theta, L, F = random_case(p, slack=True)
    assert cable_tensions(p, theta, L)[1] == 0.0
    M, K = switched_model(p, theta, L, F, effects, slide, taut)
    T_model = np.where(taut, p.pretension + p.k * (cable_lengths(p, theta) - L), 0.0)
    assert T_model[1] < 0
    # M differs from the real model's by the moment of the changed tensions alone
    change = M - moments_and_stiffness(p, theta, L, F, "base", effects, slide).moments
    arms = cable_moment_arms(p, theta, effects, slide)
    assert np.abs(change + arms @ (T_model - cable_tensions(p, theta, L))).max() < 1e-9
    n = p.n_joints
    K_fd = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = H
        K_fd[:, i] = (switched_model(p, theta + e, L, F, effects, slide, taut)[0]
                      - switched_model(p, theta - e, L, F, effects, slide, taut)[0]) / (2 * H)
    assert np.abs(K - K_fd).max() < 1e-8


def cable_moment_arms(p, theta, effects, slide):
    """-∂M_i/∂T_j (n, 4) m of the real model: the moment per newton of each cable's tension,
    from raising that tension by 1 mN (shortening its command by 1 mN / k) on a taut robot."""
    L = cable_lengths(p, theta)  # every cable at its pretension
    F, h = np.zeros(3), 1e-3
    M0 = joint_moments(p, theta, L, F, "base", effects, slide)
    return -np.column_stack([
        (joint_moments(p, theta, L - h / p.k * np.eye(4)[j], F, "base", effects, slide) - M0) / h
        for j in range(4)])


def test_tip_frame_force_is_the_base_force_rotated():
    p = RobotParams()
    theta, L, F = random_case(p)
    R = forward_kinematics(p, theta).tip_rotation
    assert np.allclose(joint_moments(p, theta, L, F, "tip"), joint_moments(p, theta, L, R @ F, "base"))


def test_tension_only_cables():
    p = RobotParams()
    theta = np.zeros(10)
    L0 = cable_lengths(p, theta)
    assert cable_tensions(p, theta, L0) == pytest.approx([5.0] * 4)
    T = cable_tensions(p, theta, L0 + np.array([0, 1e-3, -1e-4, 0]))
    assert T[1] == 0.0 and T[2] == pytest.approx(5.0 + p.k * 1e-4)


def test_friction_lowers_distal_tension_when_hauling():
    p = RobotParams()
    theta = np.full(10, 0.2)
    L = cable_lengths(p, theta)
    M0 = joint_moments(p, theta, L, np.zeros(3))
    Mh = joint_moments(p, theta, L, np.zeros(3), effects=Effects(cable_friction=0.2), slide=np.ones(4))
    Mp = joint_moments(p, theta, L, np.zeros(3), effects=Effects(cable_friction=0.2), slide=-np.ones(4))
    # the most distal joint sees the largest change, and haul/pay-out move it oppositely
    d_h, d_p = np.abs(Mh - M0), np.abs(Mp - M0)
    assert d_h[-1] > d_h[0] and d_p[-1] > d_p[0]
    assert np.sign((Mh - M0)[-1]) == -np.sign((Mp - M0)[-1])


@pytest.mark.parametrize(
    ("theta", "L", "F", "frame", "message"),
    [
        (np.zeros(9), np.zeros(4), np.zeros(3), "base", "joint angles"),
        (np.zeros(10), np.zeros(3), np.zeros(3), "base", "cable lengths"),
        (np.zeros(10), np.zeros(4), [0, np.nan, 0], "base", "finite"),
        (np.zeros(10), [0, 0, np.inf, 0], np.zeros(3), "base", "finite"),
        (np.zeros(10), np.zeros(4), np.zeros(3), "world", "frame"),
    ],
)
def test_bad_input_is_a_value_error(theta, L, F, frame, message):
    with pytest.raises(ValueError, match=message):
        joint_moments(RobotParams(), theta, L, F, frame)
