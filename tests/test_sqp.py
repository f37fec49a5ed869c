"""Equilibrium solver and real-time estimator (real OSQP): residual, the paper's results,
limits, stability, tracking at 1 kHz, bad input."""

import numpy as np
import pytest

from clients.trajectories import command_at, sweep_and_load
from solver import (
    Effects,
    Estimator,
    RobotParams,
    cable_lengths,
    forward_kinematics,
    kernels,
    kinematic_angles,
    moments_and_stiffness,
    potential_energy,
    solve_equilibrium,
)
from solver.baselines import kinematic_shape, slsqp_equilibrium
from solver.statics import configuration_terms, joint_moments, spring_tensions

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
STRAIGHT = cable_lengths(P, np.zeros(10))


def kinematic_command(p, bend_x_deg, bend_y_deg=0.0):
    return cable_lengths(p, kinematic_angles(p, np.deg2rad(bend_x_deg), np.deg2rad(bend_y_deg)))


@pytest.mark.parametrize(
    ("bx", "by", "F"),
    [(0, 0, [0, 0, 0]), (45, 20, [0, 0, 0]), (90, 0, [0.3, -0.2, 0.1]), (-60, 70, [0, 0.981, 0])],
)
def test_equilibrium_residual_below_tolerance(bx, by, F):
    e = solve_equilibrium(P, kinematic_command(P, bx, by), np.array(F, float))
    assert e.status == "ok" and e.moment_residual < 1e-9
    assert np.all(np.isfinite(e.joint_angles))


def test_bent_less_than_the_kinematic_model():
    """The seed paper's result: a 90° kinematic pan command bends each pan joint ~16.8°, not 18°."""
    e = solve_equilibrium(P, kinematic_command(P, 90))
    pan = np.rad2deg(e.joint_angles[0::2])
    assert np.allclose(pan, pan[0], atol=0.05)
    assert pan[0] == pytest.approx(16.8, abs=0.1)
    assert np.abs(e.joint_angles[1::2]).max() < 1e-9


@pytest.mark.parametrize("direction", [[0, 1, 0], [1, 0, 0]])
def test_100_gram_tip_load_deflects_about_14_mm(direction):
    F = 0.1 * 9.81 * np.array(direction, float)
    e = solve_equilibrium(P, STRAIGHT, F)
    deflection = np.linalg.norm(e.tip - [0, 0, P.straight_tip_z])
    assert 11e-3 < deflection < 16e-3
    assert np.dot(e.tip[:2], direction[:2]) > 0  # it bends along the load


def test_joint_limits_hold():
    e = solve_equilibrium(P, kinematic_command(P, 120))  # 24° per pan joint, limit 20°
    assert np.abs(e.joint_angles).max() <= P.joint_limit + 1e-12
    assert np.isclose(np.abs(e.joint_angles[0::2]), P.joint_limit).all()
    assert e.status == "ok"
    # at the stop the pan moments push into it (reaction of the stop), the rest vanish
    M = e.moments
    assert np.all(M[0::2] * np.sign(e.joint_angles[0::2]) > 0)


def test_equilibrium_is_stable_and_attracting():
    L, F = kinematic_command(P, 70, -30), np.array([0.2, 0.3, 0.0])
    e = solve_equilibrium(P, L, F)
    K = moments_and_stiffness(P, e.joint_angles, L, F).stiffness.dense()
    assert np.linalg.eigvalsh(-(K + K.T) / 2).min() > 0  # energy locally minimal
    rng = np.random.default_rng(0)
    for _ in range(5):
        start = e.joint_angles + rng.normal(0, 0.03, 10)
        again = solve_equilibrium(P, L, F, theta0=start)
        assert np.abs(again.joint_angles - e.joint_angles).max() < 1e-8


@pytest.mark.parametrize("compression", [2.0, 4.0, 15.0])
def test_axial_compression_buckles_to_a_stable_shape(compression):
    """The straight robot under an axial tip load is an equilibrium at any load, but above
    the buckling load (between 2 and 4 N here) a saddle of U: the solver must leave it."""
    F = np.array([0.0, 0.0, -compression])
    e = solve_equilibrium(P, STRAIGHT, F)
    assert e.status == "ok" and e.moment_residual < 1e-9
    K = moments_and_stiffness(P, e.joint_angles, STRAIGHT, F).stiffness.dense()
    free = np.abs(e.joint_angles) < P.joint_limit - 1e-9
    assert np.linalg.eigvalsh(-(K + K.T)[np.ix_(free, free)] / 2).min() > 0
    bent = np.abs(e.joint_angles).max()
    assert (bent < 1e-12) if compression == 2.0 else (bent > 0.1)  # below it: straight to round-off


def test_estimator_tracks_a_1khz_sweep():
    """After every tick of a smooth 0-90° sweep at 1 kHz (1 s) the tip is within 10 µm of the
    converged equilibrium."""
    est = Estimator(P)
    worst = 0.0
    for k in range(1001):
        s = 0.5 - 0.5 * np.cos(np.pi * k / 1000)
        L = kinematic_command(P, 90 * s, 30 * s)
        F = np.array([0.0, 0.4 * s, 0.0])
        e = est.update(L, F)
        assert e.status == "ok" and e.iterations <= est.settings.max_iterations
        ref = solve_equilibrium(P, L, F, theta0=e.joint_angles)
        worst = max(worst, np.linalg.norm(ref.tip - e.tip))
    assert worst < 1e-5


def test_estimator_reports_not_converged_within_a_tight_budget():
    est = Estimator(P, max_iterations=1, trust_radius=0.01)
    e = est.update(kinematic_command(P, 90))
    assert e.status == "not_converged" and e.iterations == 1
    for _ in range(40):
        e = est.update(kinematic_command(P, 90))
    assert e.status == "ok"


def test_friction_slide_rules_of_the_live_estimator():
    """The live estimator's slides follow the replay's rule (`replay.slide_directions` on
    the converged friction-free equilibria) along a sweep and back; hauling a cable in
    turns its slide to +1 over a few slip lengths (a reversal is gradual, not a flip); the
    holes near the tip anchor barely slide; with the command still, a rising load makes
    the stretched cable slide at the base hole under the per-hole rule, while the command
    rule holds its direction."""
    from solver.diagnosis.replay import slide_directions

    sweep = np.concatenate([np.linspace(30, 60, 11), np.linspace(58, 50, 5)])
    L = np.array([kinematic_command(P, b) for b in sweep])
    exact = Estimator(P, max_iterations=40, tolerance=1e-10, ok_tolerance=1e-10)
    free = [exact.update(x) for x in L]
    replayed = {"holes": slide_directions(L, P, np.array([e.joint_angles for e in free]),
                                                   np.array([e.tensions for e in free])),
                "command": slide_directions(L)}
    loaded = {}
    for rule in ("holes", "command"):
        eff = Effects(cable_friction=0.1, cable_friction_slide=rule)
        est = Estimator(P, eff)
        live = []
        for x in L:
            est.update(x)
            live.append(est.slide)
        s = np.array(live)
        np.testing.assert_allclose(s, replayed[rule], atol=0.02)
        assert -np.diff(L[:, 3])[0] > 3 * eff.cable_friction_slip  # ~75 µm a tick
        base = s[:, 0, 3] if rule == "holes" else s[:, 3]
        assert base[10] > 0.99 and base[-1] < -0.99  # cable 3 hauled in, then paid out
        assert -0.99 < base[11] < 0.99  # the reversal passes through the values between
        for b in np.linspace(52, 60, 5):  # hauled in again
            est.update(kinematic_command(P, b))
        before = est.slide
        for f in np.linspace(0.0, -1.0, 20):  # a load towards +y straightens: cable 3 stretches
            est.update(kinematic_command(P, 60), np.array([0.0, -f, 0.0]))
        loaded[rule] = (before, est.slide)
    assert np.abs(replayed["holes"][10, -1, 3]) < 0.5  # the anchor cancels the haul
    assert loaded["command"][1][3] == loaded["command"][0][3] > 0.99
    assert loaded["holes"][0][0, 3] > 0.99 and loaded["holes"][1][0, 3] < -0.99


def test_model_file_round_trip_with_friction_rule(tmp_path):
    from solver.model_file import load_model, model_toml

    eff = Effects(cable_friction=0.1, cable_friction_slide="command", force_bias=(0.0, 0.1, 0.0))
    path = tmp_path / "m.toml"
    path.write_text(model_toml(P, eff))
    assert load_model(path) == (P, eff)


@pytest.mark.parametrize("step", [None, "lifted"], ids=["default", "lifted"])
def test_follower_and_friction_models_converge(step):
    L = kinematic_command(P, 60)
    e = solve_equilibrium(P, L, np.array([0.0, 0.0, -0.5]), frame="tip", step=step)
    assert e.moment_residual < 1e-9
    f = solve_equilibrium(P, L, effects=Effects(cable_friction=0.1), slide=np.ones(4), step=step)
    g = solve_equilibrium(P, L, step=step)
    assert f.moment_residual < 1e-9
    assert abs(f.joint_angles[0]) < abs(g.joint_angles[0])  # hauling friction: bends less


@pytest.mark.parametrize(
    ("L", "F", "message"),
    [
        (np.zeros(3), np.zeros(3), "cable lengths"),
        (np.array([np.nan, 0, 0, 0]), np.zeros(3), "finite"),
        (STRAIGHT, np.array([0, np.inf, 0]), "finite"),
        (STRAIGHT, np.zeros(2), "tip force"),
    ],
)
def test_bad_input_raises_and_keeps_state(L, F, message):
    est = Estimator(P)
    good = est.update(kinematic_command(P, 30))
    with pytest.raises(ValueError, match=message):
        est.update(L, F)
    assert np.array_equal(est.joint_angles, good.joint_angles)
    with pytest.raises(ValueError, match="frame"):
        est.update(STRAIGHT, np.zeros(3), frame="world")


def test_baselines():
    L = kinematic_command(P, 90)
    kin = kinematic_shape(P, L)
    assert np.rad2deg(kin[0]) == pytest.approx(18.0, abs=1e-6)
    ref = solve_equilibrium(P, L, np.array([0, 0.3, 0]))
    sl = slsqp_equilibrium(P, L, np.array([0, 0.3, 0]))
    assert np.linalg.norm(sl.tip - ref.tip) < 1e-5  # SLSQP on the non-smooth Σ|M| stalls near 1 µm
    assert np.linalg.norm(forward_kinematics(P, kin).tip - ref.tip) > 1e-3  # kinematic model is off


@pytest.mark.parametrize("step", [None, "lifted"], ids=["default", "lifted"])
def test_one_step_crosses_the_slack_taut_kink_of_a_cable(step):
    """Sweeping 0 → 90° → 0 in pan at 1 kHz the paid-out cable goes slack and taut again; with a
    budget of one SQP step per tick every tick still converges, because the step is modelled
    on the side of the tension kink it ends on (an active-set step on max(0, ·))."""
    est = Estimator(P, max_iterations=1, step=step)
    slack_ticks = 0
    for k in range(2001):
        s = 0.5 - 0.5 * np.cos(2 * np.pi * k / 2000)
        e = est.update(kinematic_command(P, 90 * s))
        assert e.status == "ok", (k, e.moment_residual)
        slack_ticks += bool(e.tensions.min() == 0.0)
    assert 0 < slack_ticks < 2000  # the sweep does cross the kink


@pytest.mark.parametrize("step", [None, "lifted"], ids=["default", "lifted"])
def test_one_step_per_tick_converges_under_load(step):
    """With a budget of one SQP step per tick, a held command under a compressive tip load
    converges: the trust radius that a rejected step shrank is carried to the next tick
    (with the radius reset every tick the same step was rejected forever, at 0.03 N·m)."""
    rng = np.random.default_rng(0)
    for _ in range(30):
        est = Estimator(P, max_iterations=1, step=step)
        bx, by = rng.uniform(-90, 90, 2)
        F = rng.normal(0, 0.5, 3)
        F[2] = -abs(rng.uniform(0, 4))
        L = kinematic_command(P, bx, by)
        for _ in range(60):
            e = est.update(L, F)
        assert e.status == "ok", (bx, by, F, e.moment_residual)


def long_cases(n):
    """Inputs scaled to a robot of n joints (a bend of the same angle per joint): joints on
    their limits, slack cables, loads, and axial loads above the buckling load."""
    p, s = RobotParams(n_joints=n), n / 10
    return p, {
        "limits+load": (kinematic_command(p, 110 * s, 30 * s), np.array([0.0, 0.2, 0.0])),
        "slack+load": (kinematic_command(p, 60 * s, -20 * s), np.array([0.0, 0.3, 0.0])),
        "load": (kinematic_command(p, 0), np.array([0.2, 0.1, 0.0])),
        "buckling": (kinematic_command(p, 0), np.array([0.0, 0.0, -4.0 / s])),
        "buckling-onto-limits": (kinematic_command(p, 0), np.array([0.0, 0.0, -15.0 / s])),
    }


@pytest.mark.parametrize("n", [10, 50, 200])
@pytest.mark.parametrize("step", ["structured", "lifted"])
def test_o_n_steps_reach_the_dense_steps_equilibria(step, n):
    """The O(n) steps (the structured LDLᵀ active set, the lifted sparse QP on OSQP) and the
    dense OSQP reference converge to the same equilibria (to 1e-9 N·m) with joints on
    limits, slack cables, loads and buckling; a buckled shape may come out as its mirror
    image (tilt joints negated), which has the same energy."""
    p, cases = long_cases(n)
    seen = set()
    for name, (L, F) in cases.items():
        a = solve_equilibrium(p, L, F, step=step)
        b = solve_equilibrium(p, L, F, step="dense")
        assert a.status == b.status == "ok", name
        assert a.moment_residual < 1e-9 and b.moment_residual < 1e-9, name
        assert np.abs(np.abs(a.joint_angles) - np.abs(b.joint_angles)).max() < 1e-7, name
        assert potential_energy(p, a.joint_angles, L, F) == pytest.approx(
            potential_energy(p, b.joint_angles, L, F), rel=1e-10, abs=1e-12)
        if "buckling" in name:  # the straight robot is a saddle, the result a stable shape
            K0 = moments_and_stiffness(p, np.zeros(n), L, F).stiffness.dense()
            assert np.linalg.eigvalsh(-(K0 + K0.T) / 2).min() < 0
            K = moments_and_stiffness(p, a.joint_angles, L, F).stiffness.dense()
            free = np.abs(a.joint_angles) < p.joint_limit - 1e-9
            assert np.linalg.eigvalsh(-(K + K.T)[np.ix_(free, free)] / 2).min() > 0
        on_limit = np.abs(a.joint_angles) >= p.joint_limit - 1e-9
        seen |= {"limits"} if on_limit.any() else set()
        seen |= {"slack"} if (a.tensions == 0).any() else set()
    assert seen == {"limits", "slack"}


@pytest.mark.parametrize("n", [50, 200])
def test_long_robot_tracks_a_sweep_with_bounded_qp_work(n):
    """A 2-iteration tick on a fast sweep (0 → 90° in 0.3 s, a rising tip load) of a long robot
    stays within 1e-6 of the robot's length of the converged tip; each QP takes a few
    active-set rounds, at most 3 QPs per step."""
    p = RobotParams(n_joints=n)
    est = Estimator(p)
    worst, rounds = 0.0, []
    for k in range(0, 301):
        s = 0.5 - 0.5 * np.cos(np.pi * k / 300)
        L = kinematic_command(p, 90 * s, 30 * s)
        F = np.array([0.0, 0.4 * s, 0.0])
        e = est.update(L, F)
        assert e.qp_solves <= 3 * e.iterations
        rounds.append(e.qp_iterations / max(e.qp_solves, 1))
        if k % 30 == 0:
            ref = solve_equilibrium(p, L, F, theta0=e.joint_angles)
            worst = max(worst, np.linalg.norm(ref.tip - e.tip))
    assert worst < 1e-6 * p.straight_tip_z
    assert max(rounds) <= 6


@pytest.mark.parametrize("frame", ["base", "tip"])
@pytest.mark.parametrize("slack", [False, True])
def test_predictor_input_derivative_matches_finite_differences(frame, slack):
    """The predictor's ∂M/∂u·du (`kernels.predictor_rhs_kernel` with no last motion and no
    residual) against central differences of M in each input u = (L, F/k), a slack cable's
    command included (it moves no moment)."""
    p = RobotParams(n_joints=20)
    rng = np.random.default_rng(3)
    theta = rng.uniform(-0.3, 0.3, p.n_joints)
    L = cable_lengths(p, theta) + rng.normal(0, 2e-5, 4)
    if slack:
        L[1] += 1e-3
    F = rng.normal(0, 0.5, 3)
    geo = configuration_terms(p, theta)
    M0 = joint_moments(p, theta, L, F, frame)
    tensions = spring_tensions(p, geo, L).clip(min=0.0)
    assert (tensions[1] == 0.0) == slack
    u = np.concatenate([L, F / p.k])
    for i in range(7):
        du = np.zeros(7)
        du[i] = 1.0
        rhs, unused = np.empty(p.n_joints), np.full(p.n_joints, np.nan)
        s2 = kernels.predictor_rhs_kernel(
            du, np.zeros(7), np.ascontiguousarray(geo.dg), np.ascontiguousarray(geo.tip_jacobian),
            np.ascontiguousarray(geo.frames.tip_rotation), tensions, np.zeros(p.n_joints), p.k,
            frame == "tip", rhs, unused)
        assert s2 == 0.0 and np.isnan(unused).all()
        h = 1e-7 if i < 4 else 1e-7 / p.k * 1e3
        up, down = u.copy(), u.copy()
        up[i] += h
        down[i] -= h
        fd = (joint_moments(p, theta, up[:4], up[4:] * p.k, frame)
              - joint_moments(p, theta, down[:4], down[4:] * p.k, frame)) / (2 * h)
        assert np.abs(rhs - fd).max() <= 1e-6 * max(np.abs(fd).max(), np.abs(M0).max())


def test_predictor_offers_a_parabola_along_a_line_of_inputs():
    """Inputs moving along one line (du = s·du_k): besides the tangent's right-hand side,
    the parabola's, ∂M/∂u (du + s² du_k) + (1 - s²) M_k, with s² returned; off that line
    (by more than 10 %), backwards or faster than 2x, the tangent alone (0 returned)."""
    p = RobotParams()
    geo = configuration_terms(p, np.full(p.n_joints, 0.1))
    rng = np.random.default_rng(4)
    moments = rng.normal(size=p.n_joints)
    args = (np.ascontiguousarray(geo.dg), np.ascontiguousarray(geo.tip_jacobian),
            np.ascontiguousarray(geo.frames.tip_rotation), np.ones(4), moments, p.k, False)
    d_last = rng.normal(size=7)
    side = rng.normal(size=7)
    side -= (side @ d_last) / (d_last @ d_last) * d_last
    side *= 0.5 * np.linalg.norm(d_last) / np.linalg.norm(side)
    n = p.n_joints

    def derivative(du):  # ∂M/∂u·du: the tangent's right-hand side without the residual
        out, unused = np.empty(n), np.empty(n)
        kernels.predictor_rhs_kernel(du, np.zeros(7), *args, out, unused)
        return out - moments

    for d_now, expected in ((1.5 * d_last, 2.25), (d_last + 0.05 * side, 1.0), (2.5 * d_last, 0.0),
                            (-d_last, 0.0), (d_last + side, 0.0)):
        tangent, parabola = np.empty(n), np.full(n, np.nan)
        s2 = kernels.predictor_rhs_kernel(d_now, d_last, *args, tangent, parabola)
        assert s2 == pytest.approx(expected, rel=1e-3)
        np.testing.assert_allclose(tangent, derivative(d_now) + moments, rtol=1e-12, atol=1e-12)
        if s2:
            np.testing.assert_allclose(parabola, derivative(d_now + s2 * d_last) + (1 - s2) * moments,
                                       rtol=1e-12, atol=1e-12)
        else:
            assert np.isnan(parabola).all()
    # the parabola is the next start only when it came closer (max |Δθ|) than the tangent
    x = np.zeros(3)
    assert kernels.closer_kernel(np.array([0.1, -0.1, 0.0]), np.array([0.0, 0.2, 0.0]), x)
    assert not kernels.closer_kernel(np.array([0.3, 0.0, 0.0]), np.array([0.0, -0.2, 0.1]), x)


def fast_sweep(p, ticks, period=0.2):
    """Commands and forces of the benchmark's sweep (`hrm bench solver`): 0 → 90° → 0 with a
    30° tilt while 0 → 100 g ramps in, at 1 kHz."""
    bx, by, F = sweep_and_load(np.arange(ticks) / 1000.0, period=period)
    return [command_at(p, a, b) for a, b in zip(bx, by, strict=True)], F


@pytest.mark.parametrize(("n", "ticks"), [(200, 200), (1000, 40)])
def test_two_iteration_tick_within_1e_6_of_the_length_on_the_fast_sweep(n, ticks):
    """The benchmark's 0.2 s sweep of a 200-joint robot (0.88 m), and the first ticks of a
    1000-joint one (4.3 m, which curls up under the first grams of load): after every tick
    (at most 2 iterations, then chord steps) the tip is within 1e-6 of the robot's length of
    the converged equilibrium, the return to straight (the most compliant shape) included."""
    p = RobotParams(n_joints=n)
    Ls, F = fast_sweep(p, ticks)
    est = Estimator(p)
    worst = 0.0
    for L, f in zip(Ls, F, strict=True):
        e = est.update(L, f)
        assert e.iterations <= 2
        ref = solve_equilibrium(p, L, f, theta0=e.joint_angles)
        worst = max(worst, float(np.linalg.norm(ref.tip - e.tip)))
    assert worst < 1e-6 * p.straight_tip_z


@pytest.mark.parametrize(("n", "period", "second_steps"), [(10, 0.2, 0.1), (200, 0.2, 0.2), (50, 2.0, 0.0)])
def test_tick_work_is_one_newton_step_and_rarely_two(n, period, second_steps):
    """Counted, not timed: every tick takes one Newton step, and each of its QPs' active-set
    rounds is one LDLᵀ factorisation, the only one (it is also the test of H's definiteness;
    the tip test, the budget's last check and the next tick's predictor solve with it); a
    second step on at most the given share of the ticks (none on the slow sweep)."""
    p = RobotParams(n_joints=n)
    Ls, F = fast_sweep(p, 400 if period == 2.0 else 200, period)
    est = Estimator(p)
    steps = []
    for L, f in zip(Ls, F, strict=True):
        e = est.update(L, f)
        assert 1 <= e.iterations <= 2 and e.qp_solves >= e.iterations
        assert e.factorisations == e.qp_iterations
        assert e.qp_iterations <= 2 * e.qp_solves
        steps.append(e.iterations)
    assert np.mean(np.array(steps) == 2) <= second_steps
