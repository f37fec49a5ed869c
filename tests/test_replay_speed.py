"""The diagnosis's faster paths give the fits of the plain ones: a friction model's replay
(Newton on the full K) lands on the SQP's equilibria, and fits run in worker processes are
the fits run one after another."""

from __future__ import annotations

import numpy as np
import pytest

from solver.cables import cable_lengths
from solver.diagnosis import workers
from solver.diagnosis.candidates import CANDIDATES
from solver.diagnosis.fit import Job, fit, fit_all
from solver.diagnosis.noise import Noise
from solver.diagnosis.parameters import build
from solver.diagnosis.problem import FitProblem
from solver.diagnosis.replay import (
    MOMENT_TOLERANCE,
    configurations,
    inputs_at,
    joint_terms_only,
    newton_equilibrium,
    replay,
    slide_directions,
    warm_starts,
)
from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.kinematics import kinematic_angles
from solver.model import State
from solver.params import RobotParams
from solver.recording import Recording
from solver.sqp import solve_equilibrium

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
SCHEDULE = paper_protocol(sweep_time=3.0, step_time=0.4)
RNG = np.random.default_rng(0)


@pytest.fixture(scope="module")
def recording() -> Recording:
    sim = simulate(P, truth_from_effects({"cable_friction": 0.1, "force_bias": [0.0, 0.03, 0.0]}),
                   SCHEDULE, dt=0.3, seed=2)
    return Recording.of(sim)


def sqp_equilibria(names, values, data, slide, theta_start) -> np.ndarray:
    """θ per sample by the real-time estimator's SQP alone, iterated to the replay's tolerance."""
    model = build(P, names, values)
    L, F = inputs_at(data, np.arange(len(data)), model.effects.time_delay)
    out = []
    for k in range(len(data)):
        e = solve_equilibrium(model.params, L[k], F[k], theta_start[k], effects=model.effects,
                              tolerance=MOMENT_TOLERANCE, slide=slide[k], step="dense")
        assert e.status == "ok"
        out.append(e.joint_angles)
    return np.array(out)


def test_a_friction_replay_lands_on_the_sqp_equilibria(recording):
    data = recording
    every = np.arange(len(data))
    nominal = replay(P, (), np.zeros(0), data, every, slide_directions(data.L)).channels
    slide = slide_directions(data.L, P, nominal.theta, nominal.tensions)
    names, values = ("force_bias", "cable_friction"), np.array([0.0, 0.03, 0.0, 0.1])
    assert not build(P, names, values).conservative  # the Newton path
    rep = replay(P, names, values, data, every, slide, False, True, None, nominal.theta)
    theta = sqp_equilibria(names, values, data, slide, nominal.theta)
    assert np.abs(rep.channels.theta - nominal.theta).max() > 1e-3  # the model moved the shape
    np.testing.assert_allclose(rep.channels.theta, theta, rtol=0, atol=1e-8)


def test_newton_converges_from_near_and_gives_up_from_far():
    """From near the straight equilibrium of straight commands Newton lands on it; from a
    start whose step exceeds the Newton radius it leaves the sample to the SQP (None)."""
    model = build(P, ("cable_friction",), np.array([0.1]))
    state = State(model)
    state.set(slide=np.ones((2 * P.n_joints - 1, 4)))
    L = cable_lengths(P, np.zeros(P.n_joints))
    config = configurations(P)
    near = newton_equilibrium(model, state, L, np.zeros(3), np.full(P.n_joints, 1e-3), config)
    assert near is not None
    geo, terms = near
    assert np.abs(terms.moments).max() <= MOMENT_TOLERANCE
    assert np.abs(geo.theta).max() < 1e-6
    far = np.full(P.n_joints, 0.5)
    assert newton_equilibrium(model, state, L, np.zeros(3), far, config) is None


def test_fits_in_workers_are_the_fits_one_after_another(recording, monkeypatch):
    data = recording
    idx = np.arange(0, len(data), 2)
    train = np.arange(idx.size) % 4 != 0
    slide = slide_directions(data.L)
    noise = Noise(1e-4, None, None)
    jobs = [Job(("force_bias",)), Job(("cable_friction",)), Job(("pretension",))]
    monkeypatch.setenv(workers.WORKERS_VARIABLE, "2")
    if workers.workers() < 2:
        pytest.skip("one CPU: no workers to compare with")
    solves: list[int] = []
    problem = FitProblem(P, data, idx, train, slide, noise)
    side_by_side = fit_all(problem, jobs, solves.append)
    monkeypatch.setenv(workers.WORKERS_VARIABLE, "1")
    counted: list[int] = []
    one_by_one = [fit(problem, j.names, progress=counted.append) for j in jobs]
    assert sum(solves) == sum(counted) > 0  # the workers' progress is passed on
    for a, b in zip(side_by_side, one_by_one, strict=True):
        assert a.names == b.names
        np.testing.assert_array_equal(a.values, b.values)
        np.testing.assert_array_equal(a.registration, b.registration)
        assert a.sse_train == b.sse_train and a.sse_held == b.sse_held


def test_the_number_of_workers_is_checked(monkeypatch):
    monkeypatch.setenv(workers.WORKERS_VARIABLE, "two")
    with pytest.raises(ValueError, match=workers.WORKERS_VARIABLE):
        workers.workers()
    monkeypatch.setenv(workers.WORKERS_VARIABLE, "0")
    assert workers.workers() == 1


def test_a_joint_stiffness_is_differenced_in_its_joint_terms_alone():
    """On a friction model a bump of a joint stiffness changes the joint terms only (so the
    replay differences those), a bump of μ or of the force bias does not; the replay's
    sensitivities match central differences of replays either way."""
    n = P.n_joints
    names = ("cable_friction", "joint_stiffness_per_joint", "force_bias")
    values = np.concatenate([[0.1], np.linspace(0.005, 0.02, n), [0.0, 0.02, 0.0]])
    base = build(P, names, values)
    for a, expected in ((0, False), (1, True), (n, True), (n + 1, False)):
        bumped = values.copy()
        bumped[a] += 1e-3
        assert joint_terms_only(base, build(P, names, bumped)) is expected
    t = np.arange(0.0, 2.0, 0.1)
    bend = np.deg2rad(60) * np.sin(np.pi * t / 2.0)
    L = np.array([cable_lengths(P, kinematic_angles(P, b, 0.3 * b)) for b in bend])
    F = np.column_stack([np.zeros_like(t), 0.2 * t, np.zeros_like(t)])
    data = Recording(t, L, F, np.zeros((t.size, 3)), T=np.zeros((t.size, 4)))
    idx = np.arange(len(data))
    slide = slide_directions(data.L)
    rep = replay(P, names, values, data, idx, slide, True)
    steps = np.concatenate([CANDIDATES[nm].steps_for(n) for nm in names]) * 10
    for a in (0, 1, n, n + 2):
        e = np.zeros_like(values)
        e[a] = steps[a]
        hi = replay(P, names, values + e, data, idx, slide).channels
        lo = replay(P, names, values - e, data, idx, slide).channels
        for got, up, down in [(rep.d_tip[..., a], hi.tip, lo.tip),
                              (rep.d_tensions[..., a], hi.tensions, lo.tensions)]:
            fd = (up - down) / (2 * steps[a])
            assert np.abs(got - fd).max() <= 1e-3 * np.abs(fd).max() + 1e-9


def test_warm_starts_move_the_nominal_equilibria_by_the_fitted_change():
    theta = RNG.normal(size=(9, 3))
    idx = np.array([0, 4, 8])
    fitted = theta[idx] + np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    start = warm_starts(theta, idx, fitted)
    np.testing.assert_allclose(start[idx], fitted)
    np.testing.assert_allclose(start[2] - theta[2], [0.5, 1.0, 1.0])  # halfway between 0 and 4
    np.testing.assert_allclose(start[6] - theta[6], [1.5, 0.5, 0.0])
