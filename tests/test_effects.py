"""Effect units (solver.effects): the registry, each new unit's statics against finite
differences (moments against -∂U/∂θ, K against ∂M/∂θ), the fit's sensitivities against
finite differences of the replay, the degeneracy of a common cable offset, and the model
file and the service running them."""

from __future__ import annotations

import numpy as np
import pytest

from solver import Effects, Estimator, Model, RobotParams, State, solve_equilibrium
from solver.cables import cable_lengths, span_terms
from solver.diagnosis.candidates import CANDIDATES
from solver.diagnosis.parameters import build, physical_model, sizes_of
from solver.diagnosis.replay import replay, slide_directions
from solver.effects import (
    UNITS,
    ZERO_MEAN_OFFSETS,
    advance_slide,
    coulomb_shares,
    friction_law,
    hole_count,
    lumped_friction_shift,
    new_slide_state,
    unit_of_key,
)
from solver.kinematics import kinematic_angles
from solver.model_file import load_model, model_toml
from solver.recording import Recording
from solver.statics import (
    combine_terms,
    configuration_terms,
    joint_moments,
    moments_and_stiffness,
    potential_energy,
    span_tensions,
    tension_gains,
    tension_switch,
)
from tests.statics_cases import fd_jacobian, inputs_near

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
RNG = np.random.default_rng(5)
N = P.n_joints
PER_JOINT = tuple(np.linspace(0.005, 0.03, N))
PER_HOLE = RNG.choice([-1.0, 0.0, 1.0], size=(hole_count(N), 4))


def case(slack: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # |θ| >= 2 mrad: away from the capstan wrap's smoothing of |θ| (1e-4 rad), where central
    # differences of step H lose their accuracy
    return inputs_near(P, RNG.uniform(0.002, 0.3, N) * RNG.choice([-1.0, 1.0], N), RNG, slack)


# -- the registry ---------------------------------------------------------------------------
def test_every_key_and_candidate_belongs_to_one_unit():
    keys = [k for u in UNITS for k in u.keys]
    assert len(keys) == len(set(keys))
    assert all(unit_of_key(k).keys[k] is not None for k in keys)
    cands = CANDIDATES
    # a discovered term's candidate is made when asked for, one coefficient of its unit
    term = cands["discovered:joint_5_moment"]
    assert term.effect == "discovered" and term.size == 1 and not term.searched
    assert {c.effect for c in cands.values()} == {u.name for u in UNITS}  # every unit can be fitted
    assert {"cable_offset", "cable_friction_constant", "joint_stiffness_per_joint"} <= set(cands)
    # the SPEC §7 names of the library
    assert {u.name for u in UNITS} == {
        "cable_friction", "gravity", "cable_stiffness", "pretension", "hole_radius",
        "joint_stiffness", "force_bias", "time_delay", "cable_offset", "discovered"}


def test_effects_values_check_and_round_trip(tmp_path):
    eff = Effects(cable_friction=0.05, cable_friction_force=0.4, cable_friction_slide="command",
                  joint_stiffness=list(PER_JOINT), cable_offset=(1e-4, -1e-4, 0.0, 0.0),
                  force_bias=(0.0, 0.1, 0.0), time_delay=0.01)
    assert Effects.from_dict(eff.to_dict()) == eff
    path = tmp_path / "m.toml"
    path.write_text(model_toml(P, eff, "test"))
    assert load_model(path) == (P, eff)
    lumped = Effects(cable_friction_force=0.3, cable_friction_law="lumped")
    path.write_text(model_toml(P, lumped))
    assert 'cable_friction_law = "lumped"' in path.read_text() and load_model(path) == (P, lumped)
    held = lumped.replace(cable_friction_slack="held")
    path.write_text(model_toml(P, held))
    assert 'cable_friction_slack = "held"' in path.read_text() and load_model(path) == (P, held)
    assert eff.units and Effects().is_nominal and Effects(joint_stiffness=[0.0] * N).is_nominal
    for bad, message in [({"cable_offset": (1.0, 2.0)}, "4 finite"),
                         ({"cable_friction_force": -1.0}, "non-negative"),
                         ({"joint_stiffness": [0.1, -0.1]}, "non-negative"),
                         ({"cable_friction_slide": "sideways"}, "cable_friction_slide"),
                         ({"cable_friction_law": "capstan"}, "where cable_friction_force acts"),
                         ({"backlash": 1.0}, "unknown effect")]:
        with pytest.raises(ValueError, match=message):
            Effects(**bad)
    with pytest.raises(ValueError, match="10 joints"):
        Model(P, Effects(joint_stiffness=[0.01, 0.02]))


# -- statics of the new units -----------------------------------------------------------------
CONSERVATIVE = [Effects(joint_stiffness=list(PER_JOINT)), Effects(cable_offset=(2e-4, -1e-4, 0.0, 5e-5)),
                Effects(joint_stiffness=0.01, cable_offset=(0.0, 1e-4, 0.0, -1e-4), force_bias=(0.1, 0, 0))]


@pytest.mark.parametrize("effects", CONSERVATIVE, ids=["per_joint", "offset", "mixed"])
@pytest.mark.parametrize("slack", [False, True])
def test_conservative_units_moments_are_minus_energy_gradient(effects, slack):
    theta, L, F = case(slack)
    M = joint_moments(P, theta, L, F, effects=effects)
    fd = -fd_jacobian(lambda th: np.array([potential_energy(P, th, L, F, effects)]), theta)[0]
    assert np.abs(M - fd).max() < 1e-9


FRICTION = [
    (Effects(cable_friction_force=0.8), np.array([1.0, -1.0, 0.0, 1.0])),
    (Effects(cable_friction_force=0.8), PER_HOLE),
    (Effects(cable_friction=0.12, cable_friction_force=0.5), PER_HOLE),
    (Effects(cable_friction_force=0.6, joint_stiffness=list(PER_JOINT),
             cable_offset=(1e-4, 0.0, -1e-4, 0.0)), np.ones(4)),
    (Effects(cable_friction_force=0.8, cable_friction_law="lumped"), np.array([1.0, -1.0, 0.3, 1.0])),
    (Effects(cable_friction_force=6.0, cable_friction_law="lumped"), PER_HOLE),
    (Effects(cable_friction=0.12, cable_friction_force=0.5, cable_friction_law="lumped"), PER_HOLE),
    (Effects(cable_friction_force=0.8, cable_friction_law="lumped", cable_friction_slack="held"),
     np.array([1.0, -1.0, 0.3, 1.0])),
]
FRICTION_IDS = ["constant", "constant-holes", "both", "all", "lumped", "lumped-above-T", "capstan+lumped",
                "lumped-held"]


@pytest.mark.parametrize(("effects", "slide"), FRICTION, ids=FRICTION_IDS)
@pytest.mark.parametrize("frame", ["base", "tip"])
@pytest.mark.parametrize("slack", [False, True])
def test_stiffness_of_the_units_matches_finite_differences(effects, slide, frame, slack):
    theta, L, F = case(slack)
    K = moments_and_stiffness(P, theta, L, F, frame, effects, slide).stiffness.dense()
    fd = fd_jacobian(lambda th: joint_moments(P, th, L, F, frame, effects, slide), theta)
    assert np.abs(K - fd).max() < 1e-8


@pytest.mark.parametrize(("effects", "slide"), FRICTION[:3] + FRICTION[4:],
                         ids=FRICTION_IDS[:3] + FRICTION_IDS[4:])
def test_tension_switch_with_constant_friction(effects, slide):
    """The active-set model of a slack cable taken taut carries that cable's friction too;
    its K matches finite differences of its M."""
    theta, L, F = case(slack=True)
    model = Model(P, effects)
    taut = np.ones(4, dtype=bool)

    def switched(th):
        state = State(model, slide=slide)
        geo = configuration_terms(P, th)
        terms = combine_terms(model, geo, L, F, "base", state)
        dM, dK = tension_switch(model, geo, terms, L, taut, state)
        return terms.moments + dM, (terms.stiffness + dK).dense()

    M, K = switched(theta)
    assert np.abs(K - fd_jacobian(lambda th: switched(th)[0], theta)).max() < 1e-8
    # the switched model is the span law linearised in the tensions, continued to the spring
    # law without its clamp: T_ij(T) + ∂T_ij/∂T_j·(T_model - T)
    T_model = P.pretension + P.k * (cable_lengths(P, theta) - L)
    T = np.maximum(T_model, 0.0)
    assert T_model[1] < 0
    G = span_terms(P, theta)[1]
    law = model.span_law(configuration_terms(P, theta), State(model, slide=slide), T, False)
    span = span_tensions(T, law) + tension_gains(law, G.shape) * (T_model - T)
    tip = moments_and_stiffness(P, theta, L, F).moments + G @ T  # the tip force's moment
    assert np.abs(M - (tip - (span * G).sum(axis=1))).max() < 1e-9


def test_constant_friction_is_a_share_per_hole():
    """Sliding the same way at every hole, span i has lost f·(2i+1)/(2n-1): the last span f."""
    shares = coulomb_shares(np.ones(4), N)
    assert np.allclose(shares[:, 0], (2 * np.arange(N) + 1) / (2 * N - 1))
    assert np.allclose(shares[-1], 1.0)
    theta = np.full(N, 0.15)
    L = cable_lengths(P, theta)
    f = 0.7
    G = span_terms(P, theta)[1]
    for s in (1.0, -1.0):
        M = joint_moments(P, theta, L, np.zeros(3), effects=Effects(cable_friction_force=f),
                          slide=s * np.ones(4))
        M0 = joint_moments(P, theta, L, np.zeros(3))
        assert np.allclose(M - M0, (s * f * shares * G).sum(axis=1), atol=1e-12)


def test_lumped_friction_offsets_the_whole_cable_against_its_slide():
    """Lumped friction: every span of cable j carries T_j - s_j·min(f, T_j), s_j its direction
    at the entry hole; hauled in the robot sees less than the spring, drawn out more, a
    slack cable none."""
    theta, L, F = case(slack=True)
    f = 0.7
    model = Model(P, Effects(cable_friction_force=f, cable_friction_law="lumped"))
    slide = PER_HOLE.copy()
    slide[0] = [1.0, -1.0, -1.0, 0.5]
    T = moments_and_stiffness(P, theta, L, F).tensions
    assert T[1] == 0.0 and T.min(initial=np.inf) >= 0 and (T[[0, 2, 3]] > f).all()
    law = model.span_law(configuration_terms(P, theta), State(model, slide=slide), T, False)
    span = span_tensions(T, law)
    assert np.allclose(span, T - slide[0] * np.minimum(f, T))  # the entry hole's direction
    assert (span[:, 0] < T[0]).all() and (span[:, 2] > T[2]).all() and (span[:, 1] == 0).all()
    # the moments: the nominal ones with those span tensions
    G = span_terms(P, theta)[1]
    M = joint_moments(P, theta, L, F, effects=model.effects, slide=slide)
    assert np.allclose(M - joint_moments(P, theta, L, F), -(G * (span - T)).sum(axis=1), atol=1e-12)
    # the free function, per cable forces, below the force the tension itself
    shift, gain = lumped_friction_shift(np.array([2.0, 0.3, 0.0, 1.0]), np.array([1.0, -1.0, 1.0, 0.0]),
                                        np.array([0.5, 0.5, 0.5, 2.0]))
    assert np.allclose(shift, [0.5, -0.3, 0.0, 0.0]) and np.allclose(gain, [0.0, -1.0, 1.0, 0.0])
    # held (a tendon that can push): the band is ±f whatever the tension, so a slack cable
    # hauled in pushes with f and a nearly slack one drawn out pulls f more than its spring
    shift, gain = lumped_friction_shift(np.array([2.0, 0.3, 0.0, 1.0]), np.array([1.0, -1.0, 1.0, 0.0]),
                                        np.array([0.5, 0.5, 0.5, 2.0]), held=True)
    assert np.allclose(shift, [0.5, -0.5, 0.5, 0.0]) and np.allclose(gain, 0.0)
    held = Model(P, Effects(cable_friction_force=f, cable_friction_law="lumped", cable_friction_slack="held"))
    slack = np.array([3.0, 0.0, 0.2, 4.0])
    law = held.span_law(configuration_terms(P, theta), State(held, slide=slide), slack, False)
    assert np.allclose(span_tensions(slack, law), slack - slide[0] * f)
    with pytest.raises(ValueError, match="cable_friction_slack"):
        Effects(cable_friction_slack="stuck")
    assert [friction_law(0.1, 0.0), friction_law(0.0, f), friction_law(0.0, f, "lumped"),
            friction_law(0.1, f), friction_law(0.1, f, "lumped")] == [
                "capstan", "constant", "lumped", "both", "capstan+lumped"]


def test_a_slack_cable_slides_with_its_path_not_its_command():
    """The "holes" rule: a taut cable's material at the entry moves with the command (and
    its stretch); a cable slack before and after is not pulled by its command (the slack
    takes it up) and moves with its own path from the tip anchor, -Δl_j at the entry."""
    theta0, theta1 = np.full(N, 0.05), np.full(N, 0.08)  # the robot bends on: paths change
    T = np.array([5.0, 0.0, 5.0, 0.0])  # cables 1 and 3 slack in both
    state = new_slide_state(N, "holes")
    L0 = cable_lengths(P, theta0)
    advance_slide(P, state, L0, "holes", 0.0, (theta0, T))
    dL = np.array([-1e-4, -3e-4, -1e-4, 3e-4])  # the slack cables' commands move against their paths
    advance_slide(P, state, L0 + dL, "holes", 0.0, (theta1, T))
    dl = cable_lengths(P, theta1) - L0
    entry = state.slide[0]
    assert np.all(np.sign(dl[[1, 3]]) != np.sign(dL[[1, 3]]))
    assert np.allclose(entry[[1, 3]], -np.sign(dl[[1, 3]]))  # slack: against the path's change
    assert np.allclose(entry[[0, 2]], -np.sign(dL[[0, 2]]))  # taut: the command hauls


def test_common_cable_offset_is_a_pretension_change():
    """o_j = c on every cable is exactly T_pre - k·c: why the fit keeps the offsets' mean zero."""
    theta, L, F = case()
    c = 1e-4
    M_off = joint_moments(P, theta, L, F, effects=Effects(cable_offset=(c,) * 4))
    M_pre = joint_moments(P.replace(pretension=P.pretension - P.k * c), theta, L, F)
    assert np.abs(M_off - M_pre).max() < 1e-12
    assert np.allclose(ZERO_MEAN_OFFSETS.T @ ZERO_MEAN_OFFSETS, np.eye(3))
    assert np.allclose(ZERO_MEAN_OFFSETS.sum(axis=0), 0.0)


def test_constant_friction_hysteresis_in_the_estimator():
    """Hauled in, a cable with constant friction bends the robot less than paid out to the
    same command; the estimator converges with it and follows the slide itself."""
    L = cable_lengths(P, kinematic_angles(P, np.deg2rad(50), 0.0))
    eff = Effects(cable_friction_force=0.8, cable_friction_slide="command")
    up = solve_equilibrium(P, L, effects=eff, slide=np.array([-1.0, 1.0, -1.0, 1.0]))
    down = solve_equilibrium(P, L, effects=eff, slide=np.array([1.0, -1.0, 1.0, -1.0]))
    plain = solve_equilibrium(P, L)
    assert up.moment_residual < 1e-9 and down.moment_residual < 1e-9
    bend = [abs(e.joint_angles.sum()) for e in (up, plain, down)]
    assert bend[0] < bend[1] < bend[2]
    est = Estimator(P, Effects(cable_friction_force=0.8), max_iterations=30, tolerance=1e-10)
    for deg in np.linspace(0, 50, 11):
        e = est.update(cable_lengths(P, kinematic_angles(P, np.deg2rad(deg), 0.0)))
    assert e.moment_residual < 1e-9 and est.slide.shape == (hole_count(N), 4)


def test_lumped_friction_hysteresis_in_the_estimator():
    """Lumped friction: the pulled cable hauled in loses f over its whole length, so the robot
    bends less on the way up than on the way down to the same command, by more than the
    constant law (which takes off a share per hole) at the same f; the estimator follows
    the slide by itself, the entry hole's."""
    eff = Effects(cable_friction_force=0.8, cable_friction_law="lumped")
    bends = {}
    for name, effects in [("lumped", eff), ("constant", Effects(cable_friction_force=0.8))]:
        est = Estimator(P, effects, max_iterations=30, tolerance=1e-10)
        sweep = np.r_[np.linspace(0, 50, 11), np.linspace(45, 25, 5)]
        path = []
        for deg in sweep:
            e = est.update(cable_lengths(P, kinematic_angles(P, np.deg2rad(deg), 0.0)))
            assert e.moment_residual < 1e-9
            path.append(e.joint_angles.sum())
        up, down = path[int(np.flatnonzero(sweep == 25)[0])], path[-1]
        bends[name] = abs(down) - abs(up)
        if name == "lumped":
            assert est.slide[0, 1] * est.slide[0, 3] < 0  # the bending pair slides opposite ways
    assert bends["lumped"] > 2 * bends["constant"] > 0


# -- the fit's sensitivities ------------------------------------------------------------------
def short_recording() -> Recording:
    t = np.arange(0.0, 2.0, 0.1)
    bend = np.deg2rad(60) * np.sin(np.pi * t / 2.0)
    L = np.array([cable_lengths(P, kinematic_angles(P, b, 0.3 * b)) for b in bend])
    F = np.column_stack([np.zeros_like(t), 0.2 * t, np.zeros_like(t)])
    tip = np.zeros((t.size, 3))
    return Recording(t, L, F, tip, T=np.zeros((t.size, 4)), markers=np.zeros((t.size, N, 3)))


@pytest.mark.parametrize(("name", "values"), [("cable_friction", 0.15), ("cable_friction_constant", 0.5),
                                             ("cable_friction_lumped", 0.5)])
def test_replay_is_the_dense_reference_solve_with_friction(name, values):
    """The diagnosis' replay of a friction model (per-hole slides, a reversal, a rising
    load) on the estimator's default step, with its predictor and tip test, gives the
    equilibria of the dense reference step without them: a friction fit does not depend on
    the step (it did while live and replay paired the slides differently)."""
    data = short_recording()
    idx = np.arange(len(data))
    nominal = replay(P, (), np.zeros(0), data, idx, slide_directions(data.L)).channels
    slide = slide_directions(data.L, P, nominal.theta, nominal.tensions)
    assert np.ptp(slide[:, 0], axis=0).max() > 1.5  # a reversal at the base holes
    got = replay(P, (name,), np.array([values]), data, idx, slide).channels
    model = build(P, (name,), np.array([values]))
    # the dense reference from the last equilibrium, with no predictor: a fresh solve per sample
    tips, theta = [], None
    for k in idx:
        e = solve_equilibrium(model.params, data.L[k], data.F[k], theta, effects=model.effects,
                              tolerance=1e-11, slide=slide[k], step="dense")
        tips.append(e.tip)
        theta = e.joint_angles
    tips = np.array(tips)
    np.testing.assert_allclose(got.tip, tips, atol=1e-8)
    assert np.abs(got.tip - nominal.tip).max() > 1e-4  # the friction moved the tip


@pytest.mark.parametrize(("name", "values"), [
    ("cable_offset", np.array([1e-4, -5e-5, 2e-5])),
    ("joint_stiffness_per_joint", np.asarray(PER_JOINT)),
    ("cable_friction_constant", np.array([0.5])),
    ("cable_friction_lumped", np.array([0.5])),
])
def test_replay_sensitivities_match_finite_differences(name, values):
    """d(tip, markers, tensions)/dπ of a replay (implicit function theorem on the units'
    ∂M/∂π, ∂T/∂π) against central differences of two replays."""
    data = short_recording()
    idx = np.arange(len(data))
    slide = slide_directions(data.L)
    rep = replay(P, (name,), values, data, idx, slide, True, True)
    steps = CANDIDATES[name].steps_for(N) * 10
    for a in range(values.size):
        e = np.zeros_like(values)
        e[a] = steps[a]
        hi = replay(P, (name,), values + e, data, idx, slide, False, True).channels
        lo = replay(P, (name,), values - e, data, idx, slide, False, True).channels
        for got, up, down in [(rep.d_tip[..., a], hi.tip, lo.tip),
                              (rep.d_tensions[..., a], hi.tensions, lo.tensions),
                              (rep.d_markers[..., a], hi.markers, lo.markers)]:
            fd = (up - down) / (2 * steps[a])
            assert np.abs(got - fd).max() <= 1e-3 * np.abs(fd).max() + 1e-9


def test_candidate_reports_and_degrees_of_freedom():
    specs = CANDIDATES
    v = np.array([1e-4, 0.0, 0.0])
    par = specs["cable_offset"].parameters(v, np.full(3, 1e-6))
    assert np.isclose(sum(par["cable_offset"]), 0.0) and len(par["cable_offset"]) == 4
    per = specs["joint_stiffness_per_joint"].parameters(np.asarray(PER_JOINT), np.zeros(N))
    assert specs["joint_stiffness_per_joint"].effect == "joint_stiffness" and len(per["joint_stiffness"]) == N
    const = specs["cable_friction_constant"].parameters(np.array([0.3]), np.array([0.01]))
    assert const["law"] == "constant" and const["friction_force"] == 0.3
    lumped = specs["cable_friction_lumped"].parameters(np.array([0.3]), np.array([0.01]))
    assert lumped == {"friction_force": 0.3, "friction_force_std": 0.01, "law": "lumped", "slack": "free"}
    held = specs["cable_friction_lumped_held"]
    assert held.parameters(np.array([0.3]), np.array([0.01]))["slack"] == "held" and not held.searched
    assert held.name in specs["cable_friction_lumped"].variants
    eff = physical_model(P, ("cable_friction_lumped_held",), np.array([0.3]))[1]
    assert (eff.cable_friction_force, eff.cable_friction_law,
            eff.cable_friction_slack) == (0.3, "lumped", "held")
    eff = physical_model(P, ("cable_friction", "cable_friction_lumped"), np.array([0.1, 0.3]))[1]
    assert (eff.cable_friction, eff.cable_friction_force, eff.cable_friction_law) == (0.1, 0.3, "lumped")
    assert sizes_of(("gravity", "joint_stiffness_per_joint", "pretension"), 6 + N + 1) == [6, N, 1]
    robot, eff = physical_model(P, ("joint_stiffness_per_joint", "cable_offset"),
                                np.concatenate([PER_JOINT, v]))
    assert robot == P and np.allclose(eff.joint_stiffness, PER_JOINT)
    assert np.allclose(eff.cable_offset, ZERO_MEAN_OFFSETS @ v)


# -- served ------------------------------------------------------------------------------------
def test_serve_runs_the_new_units(service_factory, client_factory, tmp_path) -> None:
    """`hrm serve --model` runs constant friction, cable offsets and per-joint stiffness."""
    effects = Effects(cable_friction_force=0.8, cable_friction_slide="command",
                      cable_offset=(2e-4, 0.0, -2e-4, 0.0), joint_stiffness=list(PER_JOINT))
    path = tmp_path / "fitted.toml"
    path.write_text(model_toml(P, effects, "fitted by a test"))
    service_factory("--model", str(path))
    c = client_factory()
    c.wait_ready()
    commands = [cable_lengths(P, kinematic_angles(P, np.deg2rad(d), 0.0)) for d in np.linspace(0, 60, 13)]
    for L in commands:
        for _ in range(8):
            c.send_lengths(L)
            shape = c.next_shape()
    assert shape["model"] == "nominal+cable_friction+cable_offset+joint_stiffness"
    est = Estimator(P, effects, max_iterations=60, tolerance=1e-11)
    for L in commands:
        ref = est.update(L)
    nominal = solve_equilibrium(P, commands[-1])
    np.testing.assert_allclose(shape["joint_angles"], ref.joint_angles, atol=1e-5)
    assert np.abs(ref.joint_angles - nominal.joint_angles).max() > 1e-3  # the effects matter


def test_serve_runs_lumped_friction(service_factory, client_factory, tmp_path) -> None:
    """`hrm serve --model` runs a fitted model file with lumped friction: the served shapes
    along a sweep up and back are the estimator's, which differ between the ways up and down."""
    effects = Effects(cable_friction_force=0.8, cable_friction_law="lumped")
    path = tmp_path / "fitted.toml"
    path.write_text(model_toml(P, effects, "fitted by a test"))
    service_factory("--model", str(path))
    c = client_factory()
    c.wait_ready()
    degrees = np.r_[np.linspace(0, 60, 13), np.linspace(55, 30, 6)]
    commands = [cable_lengths(P, kinematic_angles(P, np.deg2rad(d), 0.0)) for d in degrees]
    est = Estimator(P, effects, max_iterations=60, tolerance=1e-11)
    served, ref = [], []
    for L in commands:
        for _ in range(8):
            c.send_lengths(L)
            shape = c.next_shape()
        served.append(shape["joint_angles"])
        ref.append(est.update(L).joint_angles)
    assert shape["model"] == "nominal+cable_friction"
    np.testing.assert_allclose(served, ref, atol=1e-5)
    up, down = served[int(np.flatnonzero(degrees == 30)[0])], served[-1]
    assert abs(np.sum(down)) - abs(np.sum(up)) > 1e-3  # the friction's hysteresis, served
