"""Cable spans (SPEC §3): closed form against the literal distance between hole points."""

import numpy as np
import pytest

from solver import RobotParams, cable_jacobian, cable_lengths, forward_kinematics
from solver.cables import span_lengths, span_terms

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

RNG = np.random.default_rng(3)


def literal_spans(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    """g_ij as SPEC §3 words it: |D_i·(hx,hy,-c) - U_{i-1}·(hx,hy,+c)|, from the frames."""
    fk = forward_kinematics(p, theta)
    g = np.zeros((p.n_joints, 4))
    for i in range(p.n_joints):
        R_prev, o_prev = fk.R_up[i], fk.o_up[i]
        R_i, o_i = fk.R_up[i + 1], fk.o_up[i + 1]
        o_down = o_i + R_i[:, 2] * p.d  # D_i = U_i·Tz(d)
        for j, (hx, hy) in enumerate(p.holes):
            q = hy if i % 2 == 0 else hx
            c = np.sqrt(p.rolling_radius**2 - q**2)
            leave = o_prev + R_prev @ np.array([hx, hy, c])
            enter = o_down + R_i @ np.array([hx, hy, -c])
            g[i, j] = np.linalg.norm(enter - leave)
    return g


@pytest.mark.parametrize("n", [10, 20])
def test_closed_form_matches_literal_distance(n):
    p = RobotParams(n_joints=n, hole_radius=2.5e-3, cable_angles=(10, 95, 170, 280))
    for _ in range(10):
        theta = RNG.uniform(-p.joint_limit, p.joint_limit, n)
        assert np.abs(span_lengths(p, theta) - literal_spans(p, theta)).max() < 1e-15


def test_pan_lengthens_the_x_cables_and_shortens_cable_3():
    p = RobotParams()
    theta = np.zeros(10)
    theta[0] = 0.3
    g = span_lengths(p, theta)[0] - span_lengths(p, np.zeros(10))[0]
    r = p.rolling_radius
    assert g[0] == pytest.approx(2 * r * (1 - np.cos(0.15))) and g[2] == pytest.approx(g[0])
    assert g[3] < 0 < g[1]


def test_jacobian_and_second_derivative_match_finite_differences():
    p = RobotParams()
    theta = RNG.uniform(-0.3, 0.3, 10)
    h = 1e-6
    J = cable_jacobian(p, theta)
    _, dg, d2g = span_terms(p, theta)
    for i in range(10):
        e = np.zeros(10)
        e[i] = h
        fd = (cable_lengths(p, theta + e) - cable_lengths(p, theta - e)) / (2 * h)
        assert np.allclose(fd, J[:, i], atol=1e-10)
        fd2 = (span_terms(p, theta + e)[1][i] - span_terms(p, theta - e)[1][i]) / (2 * h)
        assert np.allclose(fd2, d2g[i], atol=1e-9)
    assert np.allclose(J, dg.T)


def test_spans_are_never_negative():
    p = RobotParams(hole_radius=6.9e-3)
    theta = np.linspace(-0.35, 0.35, 10)
    assert span_lengths(p, theta).min() >= 0
