"""Discovered terms (SPEC §7 `discovered`): physics outside the effect library found,
modelled, served and shown to fit.

The unit's physics against finite differences and against the generator's own hidden
effects; the `[discovered]` model-file table; the live estimator's frozen drift; and the
diagnosis of robots the library cannot describe (a kinked joint, a pretension creep; a
stiffening cable in tests/test_diagnose_laws.py, a load-cell offset in
tests/test_diagnose_measurement.py), the kinked one then served by `hrm serve --model`
over real Zenoh.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_diagnose import SCHEDULE, P, diagnose, within

from clients.diagnose import fitted_model_text
from solver.cables import cable_lengths
from solver.diagnosis.locate import locate, unexplained_location
from solver.diagnosis.noise import Noise
from solver.diagnosis.replay import Channels, replay, slide_directions
from solver.effects import Effects
from solver.generate import TrueRobot, Truth, paper_protocol, projected_newton, simulate
from solver.kinematics import kinematic_angles
from solver.model import Model, State
from solver.model_file import load_model, model_toml
from solver.recording import Recording
from solver.sqp import Estimator, solve_equilibrium
from solver.statics import moments_and_stiffness, potential_energy

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

EVERY_TERM = {"joint_5_moment": 1e-2, "joint_2_moment": -4e-3, "cable_1_stiffening": 2e8,
              "cable_2_load_cell": 0.5, "cable_0_lumped": 0.4, "cable_1_lumped": 0.2,
              "pretension_drift": 0.01, "stiffness_drift": 1e-3, "load_scale": 0.1}


def command(bx_deg: float, by_deg: float = 0.0) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, np.deg2rad(bx_deg), np.deg2rad(by_deg)))


def terms_of(report: dict) -> dict[str, dict]:
    finding = next(f for f in report["findings"] if f["effect"] == "discovered")
    return {t["term"]: t for t in finding["parameters"]["terms"]}


# -- the unit ------------------------------------------------------------------------------
@pytest.mark.parametrize("friction", [0.0, 0.1])
def test_discovered_moments_and_stiffness_match_finite_differences(friction):
    """K = ∂M/∂θ of every term at once (alone and with capstan friction), a stretched and a
    slack cable, a tip force, the drifts at t = 30 s: central differences of M."""
    effects = Effects(discovered=EVERY_TERM, discovered_frozen_at=30.0, cable_friction=friction)
    theta = np.random.default_rng(0).normal(0, 0.1, P.n_joints)
    L = command(0.0) - np.array([0.0, 3e-4, 0.0, -4e-4])
    F = np.array([0.1, -0.05, 0.02])
    slide = np.array([1.0, -1.0, 1.0, 0.0])
    terms = moments_and_stiffness(P, theta, L, F, effects=effects, slide=slide)
    assert terms.tensions[3] == 0 and terms.tensions[1] > P.pretension  # slack and stiffened
    h = 1e-7
    fd = np.column_stack([
        (moments_and_stiffness(P, theta + h * e, L, F, effects=effects, slide=slide).moments
         - moments_and_stiffness(P, theta - h * e, L, F, effects=effects, slide=slide).moments) / (2 * h)
        for e in np.eye(P.n_joints)])
    K = terms.stiffness.dense()
    assert np.abs(K - fd).max() <= 1e-6 * np.abs(K).max()
    nominal = moments_and_stiffness(P, theta, L, F, slide=slide, effects=Effects(cable_friction=friction))
    assert np.abs(terms.moments - nominal.moments).max() > 1e-3  # the terms act


def test_the_tension_reading_and_its_derivative():
    """The load cells read T + c·u² + a·t + b·t·k·u + o; ∂reading/∂T by central differences."""
    effects = Effects(discovered=EVERY_TERM, discovered_frozen_at=30.0)
    model = Model(P, effects)
    state = State(model)
    T = np.array([3.0, 9.0, 7.0, 0.0])
    reading, gain = model.tension_reading(T, state)
    u = np.maximum(T - P.pretension, 0) / P.k
    expect = (T + 2e8 * u**2 * np.eye(4)[1] + (T > 0) * (0.01 + 1e-3 * (T - P.pretension)) * 30
              + 0.5 * np.eye(4)[2])
    np.testing.assert_allclose(reading, expect, rtol=1e-12)
    h = 1e-6
    up = [model.tension_reading(T + h * e, state)[0] for e in np.eye(4)]
    down = [model.tension_reading(T - h * e, state)[0] for e in np.eye(4)]
    fd = np.array([(up[j] - down[j])[j] / (2 * h) for j in range(4) if T[j] > 0])
    np.testing.assert_allclose(gain[T > 0], fd, rtol=1e-6)


def test_a_cable_rubbing_alone_has_the_lumped_law_on_that_cable():
    """A discovered `cable_0_lumped` of f is the friction unit's lumped law with f on cable 0
    alone: the same moments as the lumped law on a robot whose other cables do not rub, and
    the live estimator follows the cable's slide from its commands (hysteresis)."""
    theta = np.random.default_rng(2).normal(0, 0.1, P.n_joints)
    L, slide = command(20.0), np.array([1.0, -1.0, 1.0, -1.0])
    alone = moments_and_stiffness(P, theta, L, np.zeros(3), effects=Effects(
        discovered={"cable_0_lumped": 0.4}), slide=slide)
    law = Effects(cable_friction_force=0.4, cable_friction_law="lumped")
    every = moments_and_stiffness(P, theta, L, np.zeros(3), effects=law, slide=slide)
    others = moments_and_stiffness(P, theta, L, np.zeros(3), effects=law, slide=slide * [0, 1, 1, 1])
    np.testing.assert_allclose(alone.moments, every.moments - others.moments
                               + moments_and_stiffness(P, theta, L, np.zeros(3)).moments, atol=1e-12)
    est = Estimator(P, Effects(discovered={"cable_0_lumped": 0.4}), max_iterations=40, tolerance=1e-11)
    up = [est.update(command(b)).joint_angles for b in (0, 10, 20, 30, -30, -20)]
    down = [est.update(command(b)).joint_angles for b in (-10, 0, 10, 20)]
    assert np.abs(up[2] - down[-1]).max() > 1e-4  # 20° on the way up and on the way back differ


def test_a_constant_moment_is_minus_the_gradient_of_its_energy():
    effects = Effects(discovered={"joint_5_moment": 1e-2, "joint_8_moment": -3e-3})
    theta = np.random.default_rng(1).normal(0, 0.1, P.n_joints)
    L, F = command(20.0), np.zeros(3)
    h = 1e-6
    grad = np.array([(potential_energy(P, theta + h * e, L, F, effects)
                      - potential_energy(P, theta - h * e, L, F, effects)) / (2 * h)
                     for e in np.eye(P.n_joints)])
    M = moments_and_stiffness(P, theta, L, F, effects=effects).moments
    np.testing.assert_allclose(M, -grad, atol=1e-8)


def test_the_discovered_table_of_a_model_file(tmp_path):
    effects = Effects(discovered={"joint_5_moment": 9.8e-3, "pretension_drift": -0.02},
                      discovered_frozen_at=84.2, joint_stiffness=0.01)
    path = tmp_path / "fitted.toml"
    text = model_toml(P, effects, "a test")
    assert "[discovered]\njoint_5_moment = 0.0098\npretension_drift = -0.02\nfrozen_at = 84.2\n" in text
    path.write_text(text)
    assert load_model(path) == (P, effects)
    for bad, why in (('joint_11_moment = 0.01', "joint 11"), ('joint_5_torque = 0.01', "joint_5_torque"),
                     ('joint_5_moment = "a lot"', "numbers")):
        path.write_text(P.to_toml() + f"\n[discovered]\n{bad}\n")
        with pytest.raises(ValueError, match=why):
            Estimator(*load_model(path))


def test_the_live_estimator_runs_the_drifts_frozen_at_the_recording_end():
    """A pretension drift a frozen at T is the pretension T_pre + a·T; a stiffness drift b is
    the stiffness k·(1 + b·T) (docs/decisions.md)."""
    frozen = 60.0
    for term, value, same in (
            ("pretension_drift", -0.02, P.replace(pretension=P.pretension - 0.02 * frozen)),
            ("stiffness_drift", 2e-3, P.replace(cable_youngs_modulus=P.cable_youngs_modulus * 1.12))):
        effects = Effects(discovered={term: value}, discovered_frozen_at=frozen)
        for bend in (10.0, 25.0):
            L = command(bend, 0.3 * bend)
            got = solve_equilibrium(P, L, effects=effects, tolerance=1e-12)
            ref = solve_equilibrium(same, L, tolerance=1e-12)
            assert np.all(ref.tensions > 0)
            np.testing.assert_allclose(got.joint_angles, ref.joint_angles, atol=1e-9)


def test_a_replay_runs_the_drift_at_each_sample_time():
    """The generator's pretension creep and the replay of the discovered drift agree at every
    sample (no noise): the time since the recording's start is each sample's state."""
    sched = paper_protocol(planes_deg=(0.0, 90.0), load_planes_deg=(0.0,), load_angles_deg=(30.0,),
                           sweep_time=2.0, step_time=0.3)
    sim = simulate(P, Truth(pretension_creep=-0.05), sched, dt=0.2, noise=0.0, tension_noise=0.0)
    data = Recording.of(sim)
    idx = np.arange(len(data))
    slide = slide_directions(data.L)
    drift = replay(P, ("discovered:pretension_drift",), np.array([-0.05]), data, idx, slide).channels
    still = replay(P, (), np.zeros(0), data, idx, slide).channels
    assert np.abs(drift.tip - data.tip).max() < 1e-7
    np.testing.assert_allclose(drift.tensions, data.T, atol=1e-6)
    assert np.abs(still.tip - data.tip).max() > 1e-4  # the creep shows


def test_the_unexplained_location_says_when_in_the_recording():
    """A rest that grows over the recording's last eighth: `time` is that span (s)."""
    N = 160
    t = 10.0 + 0.5 * np.arange(N)  # any origin
    tip = np.tile([0.0, 0.0, P.straight_tip_z], (N, 1))
    measured = tip + np.where(np.arange(N)[:, None] >= 140, [4e-4, 0.0, 0.0], 0.0)
    data = Recording(t, np.tile(command(0.0), (N, 1)), np.zeros((N, 3)), measured)
    pred = Channels(tip, np.empty((N, 0, 3)), np.zeros((N, 4)), np.zeros((N, P.n_joints)))
    loc = locate(P, data, pred)
    where = unexplained_location(loc, Noise(1e-4, None, None), 5e-5, {"tip": 3.0})
    span = t[-1] - t[0]
    assert where["time"] == pytest.approx([7 * span / 8, span], abs=0.1)
    assert "time" in where["text"] and "of the recording" in where["text"]


# -- the diagnosis -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def kinked() -> dict:
    """The diagnosis of a robot whose joint 5 is pushed by a constant 0.01 N·m."""
    return diagnose({"kinked_joint": [5, 1e-2]})


def assert_explained_to_noise(report: dict) -> None:
    floor = report["noise"]["tip_floor"]
    assert report["final"]["heldout_mean_tip_error"] <= 2 * floor
    assert report["final"]["heldout_mean_tip_error"] < 0.7 * report["baseline_heldout_mean_tip_error"]
    assert max(report["_diag"].excess.values()) <= 2
    assert report["unexplained"] is False


@pytest.mark.slow
def test_a_kinked_joint_becomes_a_discovered_constant_moment(kinked):
    """Outside the library: the dictionary's constant moment at joint 5 is fitted through the
    replay, wins over any library look-alike, and the fit falls to the noise."""
    rep = kinked
    assert rep["verdict"] == "discovered"
    names = {f["effect"] for f in rep["findings"]}
    assert not names & {"pretension", "gravity", "force_bias", "joint_stiffness"}
    terms = terms_of(rep)
    moment = terms["joint_5_moment"]
    assert moment["joint"] == 5 and moment["cable"] is None and moment["unit"] == "N·m"
    assert within(moment["coefficient"], 1e-2)
    assert abs(moment["coefficient"]) > 3 * moment["coefficient_std"]
    assert "kinked" in moment["meaning"]
    assert_explained_to_noise(rep)


@pytest.mark.integration  # a whole recording diagnosed end to end
def test_a_kinked_joint_among_joint_springs_is_a_stiffness_and_a_moment():
    """Joint springs on every joint and a constant moment at joint 5: the uniform stiffness
    and the dictionary's moment, not a per-joint stiffness soft at joint 5 plus a gravity
    the robot lacks (the library look-alike that explains the data to the noise too)."""
    rep = diagnose({"joint_stiffness": 0.02, "kinked_joint": [5, 4e-3]}, dt=0.3)
    assert rep["verdict"] in ("discovered", "joint_stiffness")
    assert {f["effect"] for f in rep["findings"]} == {"joint_stiffness", "discovered"}
    kappa = np.atleast_1d(next(f for f in rep["findings"]
                               if f["effect"] == "joint_stiffness")["parameters"]["joint_stiffness"])
    assert all(within(k, 0.02) for k in kappa)
    terms = terms_of(rep)
    assert set(terms) == {"joint_5_moment"}
    assert within(terms["joint_5_moment"]["coefficient"], 4e-3)
    assert_explained_to_noise(rep)


@pytest.mark.slow
def test_the_fitted_kinked_model_is_served(kinked, service_factory, client_factory, tmp_path):
    """`hrm diagnose --model-out` of the kinked robot, run by `hrm serve --model`: the shapes
    it publishes are the kinked robot's (the generator's, noise-free), not the nominal's."""
    rep = dict(kinked)
    diag = rep.pop("_diag")
    path = tmp_path / "fitted.toml"
    path.write_text(fitted_model_text(diag, rep, "kinked.csv"))
    assert "[discovered]" in path.read_text()
    service_factory("--model", str(path))
    c = client_factory()
    c.wait_ready(timeout=60.0)  # a loaded machine starts a service slowly
    commands = [command(b, 0.5 * b) for b in (0.0, 15.0, 30.0, 45.0)]
    robot = TrueRobot(P, Truth(joint_moments={5: 1e-2}))  # the generator's robot, no friction
    served, nominal_err = [], []
    for L in commands:
        for _ in range(20):
            c.send_lengths(L)
            shape = c.next_shape()
        true_theta, _ = projected_newton(lambda th, L=L: robot.moments(th, L, np.zeros(3), robot.state)[:2],
                                         np.zeros(P.n_joints), P.joint_limit)
        tip = robot.moments(true_theta, L, np.zeros(3), robot.state)[3].tip
        served.append(np.linalg.norm(np.asarray(shape["tip_position"]) - tip))
        nominal_err.append(np.linalg.norm(solve_equilibrium(P, L).tip - tip))
    assert "discovered" in shape["model"]
    assert max(served) < 2e-5 and max(nominal_err) > 2e-4


@pytest.mark.slow
def test_a_pretension_creep_becomes_a_discovered_drift(tmp_path):
    """The pretension falls by 0.02 N/s over the recording: a drift term ∝ t, and the model
    file freezes it at the recording's end for the live estimator."""
    rep = diagnose({"pretension_creep": -0.02})
    term = terms_of(rep)["pretension_drift"]
    assert term["unit"] == "N/s" and within(term["coefficient"], -0.02)
    assert not {"cable_offset", "cable_stiffness", "gravity"} & {f["effect"] for f in rep["findings"]}
    assert_explained_to_noise(rep)
    diag = rep.pop("_diag")
    path = tmp_path / "fitted.toml"
    path.write_text(fitted_model_text(diag, rep, "creep.csv"))
    effects = load_model(path)[1]
    assert effects.discovered_frozen_at == pytest.approx(SCHEDULE.times[-1], abs=0.2)
