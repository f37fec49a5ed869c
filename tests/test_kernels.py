"""The compiled kernels (solver/kernels.py) against the numpy reference: configuration terms,
moments, tensions and stiffness to round-off for random configurations at n = 10, 20, 50,
with and without loads, follower forces, gravity, joint stiffness and friction; the
Estimator's estimates the same on either path; the numpy fallback without numba or with
HRM_NO_JIT=1."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from clients import bench_tick
from solver import Effects, Estimator, Model, RobotParams, State, cable_lengths, kernels, kinematic_angles
from solver.effects import hole_count
from solver.statics import combine_terms, configuration_terms, spring_tensions
from solver.stops import joints_on_stops, moment_residual
from solver.structured import Stiffness
from tests.conftest import ROOT

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba missing or HRM_NO_JIT set")

RNG = np.random.default_rng(5)
GRAVITY = dict(segment_mass=2e-4, tip_mass=2e-3, gravity=(0.3, -9.81, 1.0))
ROBOTS = {
    "n10": RobotParams(),
    "n10-gravity": RobotParams(**GRAVITY),
    "n20": RobotParams(n_joints=20),
    "n20-gravity": RobotParams(n_joints=20, **GRAVITY),
    "n50": RobotParams(n_joints=50),
    "n50-gravity": RobotParams(n_joints=50, **GRAVITY),
}
EFFECTS = {
    "nominal": (Effects(), None),
    "joint-stiffness": (Effects(joint_stiffness=0.02), None),
    "friction-per-cable": (Effects(cable_friction=0.12, cable_friction_slide="command"),
                           np.array([1.0, -1.0, 0.0, 1.0])),
    "friction-per-hole": (Effects(cable_friction=0.1, joint_stiffness=0.01), "holes"),
    "lumped-per-cable": (Effects(cable_friction_force=0.8, cable_friction_law="lumped"),
                         np.array([1.0, -1.0, 0.4, 1.0])),
    "capstan+lumped-per-hole": (Effects(cable_friction=0.1, cable_friction_force=6.0,
                                        cable_friction_law="lumped", joint_stiffness=0.01), "holes"),
}
FRAMES = ("base", "tip")
FRAME_FIELDS = ("R_up", "o_up", "axes", "contacts", "markers", "com", "tip")
GEOMETRY_FIELDS = ("theta", "spans", "lengths", "dg", "d2g", "tip_jacobian", "contact_roll")


def random_inputs(p, slack):
    """A random configuration within the limits, commands near it (cable 1 slack if asked), a force."""
    theta = RNG.uniform(-p.joint_limit, p.joint_limit, p.n_joints)
    L = cable_lengths(p, theta) + RNG.normal(0, 5e-5, 4)
    if slack:
        L[1] += 1e-3
    return theta, L, RNG.normal(0, 0.5, 3)


def assert_round_off(a, b, what):
    """a equals b to round-off: 1e-12 of b's magnitude (or absolutely, near zero)."""
    scale = max(float(np.abs(b).max()), 1e-3)
    err = float(np.abs(np.asarray(a) - np.asarray(b)).max())
    assert err <= 1e-12 * scale, f"{what}: max difference {err:.2e} at scale {scale:.2e}"


@pytest.mark.parametrize("p", ROBOTS.values(), ids=ROBOTS.keys())
def test_configuration_kernel_equals_numpy_reference(p):
    ws = kernels.CompiledWorkspace(Model(p))
    for _ in range(5):
        theta = RNG.uniform(-p.joint_limit, p.joint_limit, p.n_joints)
        ref, geo = configuration_terms(p, theta), ws.configuration(theta)
        for name in FRAME_FIELDS:
            assert_round_off(getattr(geo.frames, name), getattr(ref.frames, name), name)
        assert_round_off(geo.frames.tip_rotation, ref.frames.tip_rotation, "tip rotation")
        for name in GEOMETRY_FIELDS:
            assert_round_off(getattr(geo, name), getattr(ref, name), name)
        assert (geo.gravity is None) == (ref.gravity is None) == (not p.has_gravity)
        if p.has_gravity:
            assert np.abs(ref.gravity[0]).max() > 1e-4  # gravity really loads the joints
            assert_round_off(geo.gravity[0], ref.gravity[0], "gravity moments")
            assert_round_off(geo.gravity[1].dense(), ref.gravity[1].dense(), "gravity stiffness")


@pytest.mark.parametrize("p", ROBOTS.values(), ids=ROBOTS.keys())
@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("effects_slide", EFFECTS.values(), ids=EFFECTS.keys())
def test_statics_kernels_equal_numpy_reference(p, frame, effects_slide):
    effects, slide = effects_slide
    if isinstance(slide, str):
        slide = RNG.choice([-1.0, 0.0, 1.0], size=(hole_count(p.n_joints), 4))
    ws = kernels.CompiledWorkspace(Model(p, effects))
    for slack in (False, True):
        for unloaded in (False, True):
            theta, L, F = random_inputs(p, slack)
            if unloaded:
                F = np.zeros(3)
            model = Model(p, effects)
            state = State(model) if slide is None else State(model, slide=slide)
            ref = combine_terms(model, configuration_terms(p, theta), L, F, frame, state)
            geo = ws.configuration(theta)
            terms = ws.terms(geo, L, F, frame, state)
            assert terms.stiffness is None
            terms = ws.stiffened(geo, terms, F, frame, state)
            assert (ref.tensions[1] == 0.0) == slack
            assert_round_off(terms.tensions, ref.tensions, "tensions")
            assert_round_off(terms.moments, ref.moments, "moments")
            assert_round_off(terms.stiffness.dense(), ref.stiffness.dense(), "stiffness")
            assert_round_off(ws.residual(terms.moments, geo.theta),
                             moment_residual(ref.moments, theta, p.joint_limit), "residual")


@pytest.mark.parametrize("p", [ROBOTS["n10-gravity"], ROBOTS["n20"]], ids=["n10-gravity", "n20"])
@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("law", ["friction-per-cable", "lumped-per-cable"])
def test_compiled_stiffness_matches_finite_differences_of_compiled_moments(p, frame, law):
    effects, slide = EFFECTS[law]
    ws = kernels.CompiledWorkspace(Model(p, effects))
    state = State(Model(p, effects), slide=slide)
    theta, L, F = random_inputs(p, slack=True)
    geo = ws.configuration(theta)
    K = ws.stiffened(geo, ws.terms(geo, L, F, frame, state), F, frame, state).stiffness.dense()
    h, n = 1e-6, p.n_joints
    K_fd = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        up = ws.terms(ws.configuration(theta + e), L, F, frame, state).moments.copy()
        K_fd[:, i] = (up - ws.terms(ws.configuration(theta - e), L, F, frame, state).moments) / (2 * h)
    assert np.abs(K - K_fd).max() < 1e-8


def test_kept_geometry_survives_the_next_configuration():
    p = RobotParams()
    ws = kernels.CompiledWorkspace(Model(p))
    a, b = RNG.uniform(-0.3, 0.3, (2, p.n_joints))
    geo_a = ws.configuration(a)
    tip_a = geo_a.frames.tip.copy()
    geo_b = ws.configuration(b, keep=geo_a)
    assert geo_b is not geo_a and np.array_equal(geo_a.frames.tip, tip_a)
    assert np.array_equal(geo_a.theta, a) and np.array_equal(geo_b.theta, b)
    assert ws.configuration(a, keep=geo_b) is geo_a  # the slot not kept is filled again


def sweep(p, ticks=300):
    """Commands and forces of a 0 -> 90° -> 0 pan sweep with a tilt component and a 0-100 g load."""
    s = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(ticks) / ticks)
    Ls = np.array([cable_lengths(p, kinematic_angles(p, np.pi / 2 * x, np.pi / 6 * x)) for x in s])
    F = np.zeros((ticks, 3))
    F[:, 1] = 0.981 * s
    return Ls, F


@pytest.mark.parametrize(
    ("p", "effects", "frame"),
    [
        (RobotParams(), Effects(), "base"),
        (RobotParams(**GRAVITY), Effects(joint_stiffness=0.01), "tip"),
        (RobotParams(n_joints=20), Effects(cable_friction=0.1), "base"),
        (RobotParams(n_joints=50), Effects(), "base"),
        (RobotParams(**GRAVITY), Effects(cable_friction_force=0.8, cable_friction_law="lumped"), "base"),
    ],
    ids=["n10", "n10-gravity-follower", "n20-friction", "n50", "n10-gravity-lumped"],
)
def test_estimator_gives_the_same_estimates_on_either_path(p, effects, frame):
    reference, compiled = Estimator(p, effects, compiled=False), Estimator(p, effects, compiled=True)
    assert compiled.compiled and not reference.compiled
    Ls, F = sweep(p)
    worst = 0.0
    for L, f in zip(Ls, F, strict=True):
        a, b = reference.update(L, f, frame), compiled.update(L, f, frame)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        worst = max(worst, float(np.abs(a.joint_angles - b.joint_angles).max()))
        # residual moments of converged ticks are ~1e-12 N·m: round-off is absolute there
        assert np.abs(b.moments - a.moments).max() < 1e-13
        assert np.array_equal(a.tensions > 0, b.tensions > 0)
    assert worst < 1e-10
    # an estimate owns its arrays: the workspace reused by the next tick leaves it unchanged
    kept = b.moments.copy(), b.tensions.copy(), b.markers.copy()
    compiled.update(Ls[0], F[0], frame)
    assert all(np.array_equal(x, y) for x, y in zip(kept, (b.moments, b.tensions, b.markers), strict=True))


def test_estimator_accepts_non_contiguous_inputs():
    p = RobotParams()
    Ls, F = sweep(p, 50)
    est, ref = Estimator(p, compiled=True), Estimator(p, compiled=False)
    columns, forces = np.asfortranarray(Ls), np.asfortranarray(F)
    for k in range(50):
        assert not columns[k].flags.c_contiguous
        a, b = est.update(columns[k], forces[k]), ref.update(Ls[k], F[k])
        assert np.abs(a.joint_angles - b.joint_angles).max() < 1e-10


FALLBACK_SCRIPT = """
import json, sys
import numpy as np
{prelude}
from solver import Estimator, RobotParams, cable_lengths, kernels
p = RobotParams()
est = Estimator(p)
try:
    Estimator(p, compiled=True)
    refused = False
except ValueError:
    refused = True
L = cable_lengths(p, np.full(10, 0.1))
e = est.update(L, [0.0, 0.3, 0.0])
print(json.dumps({{"available": kernels.available(), "compiled": est.compiled, "refused": refused,
                  "numba_loaded": "numba" in sys.modules and sys.modules["numba"] is not None,
                  "theta": e.joint_angles.tolist()}}))
"""


@pytest.mark.parametrize(
    ("prelude", "env"),
    [("", {kernels.NO_JIT_VARIABLE: "1"}), ("sys.modules['numba'] = None  # as if not installed", {})],
    ids=["HRM_NO_JIT=1", "numba-missing"],
)
def test_without_numba_the_numpy_path_runs(prelude, env):
    out = subprocess.run(
        [sys.executable, "-c", FALLBACK_SCRIPT.format(prelude=prelude)], cwd=ROOT, capture_output=True,
        text=True, timeout=120, env={**os.environ, kernels.NO_JIT_VARIABLE: "", **env}, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["available"] is False and got["compiled"] is False and got["refused"] is True
    assert got["numba_loaded"] is False
    p = RobotParams()
    # without numba the step is the dense reference's too (`sqp.STEPS`)
    e = Estimator(p, compiled=True, step="dense").update(cable_lengths(p, np.full(10, 0.1)), [0.0, 0.3, 0.0])
    assert np.abs(np.array(got["theta"]) - e.joint_angles).max() < 1e-10


@pytest.mark.parametrize("p", [ROBOTS["n10"], ROBOTS["n20-gravity"]], ids=["n10", "n20-gravity"])
@pytest.mark.parametrize("frame", FRAMES)
def test_prepared_hessian_is_the_stiffness_hessian(p, frame):
    """The step's H = -sym(K) that the stiffness kernel builds equals `Stiffness.hessian` of
    its K, and -½(K + Kᵀ) of the reference's dense K."""
    ws = kernels.CompiledWorkspace(Model(p))
    theta, L, F = random_inputs(p, slack=True)
    geo = ws.configuration(theta)
    K = ws.stiffened(geo, ws.terms(geo, L, F, frame), F, frame).stiffness
    built = Stiffness(K.d, K.sym, K.upper, K.lower).hessian()
    assert K.hessian().X.shape == built.X.shape
    assert_round_off(K.hessian().dense(), built.dense(), "H")
    Kd = combine_terms(Model(p), configuration_terms(p, theta), L, F, frame).stiffness.dense()
    assert_round_off(K.hessian().dense(), -0.5 * (Kd + Kd.T), "H = -sym(K)")


def test_step_glue_kernels_equal_numpy():
    """The compiled joints-on-stops mask, step box, spring law and kink crossing equal the
    numpy expressions the reference step uses, with joints on both stops and slack cables."""
    p = RobotParams()
    ws = kernels.CompiledWorkspace(Model(p))
    lim = p.joint_limit
    crossed = 0
    for _ in range(200):
        theta, L, F = random_inputs(p, slack=bool(RNG.integers(2)))
        theta[RNG.integers(p.n_joints, size=3)] = lim * RNG.choice([-1.0, 1.0], size=3)
        geo = ws.configuration(theta)
        terms = ws.terms(geo, L, F, "base")
        M = RNG.normal(0, 1e-3, p.n_joints)
        assert np.array_equal(ws.held(M, geo.theta), joints_on_stops(M, theta, lim))
        radius = RNG.uniform(1e-3, 0.15)
        lo, hi, T_lin, taut = ws.step_frame(geo, terms, L, geo.theta, radius)
        assert np.array_equal(lo, np.maximum(-lim - theta, -radius))
        assert np.array_equal(hi, np.minimum(lim - theta, radius))
        assert_round_off(T_lin, spring_tensions(p, configuration_terms(p, theta), L), "spring law")
        assert np.array_equal(taut, terms.tensions > 0)
        step = RNG.uniform(lo, hi)
        changed, ends = ws.cables_crossing(T_lin, step, geo, taut)
        expected = T_lin + p.k * (step @ geo.dg) > 0
        assert np.array_equal(ends, expected) and changed == (not np.array_equal(expected, taut))
        crossed += changed
    assert crossed > 0  # some steps took a cable across its kink


def test_estimator_at_joint_limits_and_slack_cables_the_same_on_either_path():
    """Commands beyond the joint limits: joints on their stops, cables going slack."""
    p = RobotParams()
    reference, compiled = Estimator(p, compiled=False), Estimator(p, compiled=True)
    on_stops = 0
    for x in np.linspace(0.0, 1.0, 150):
        L = cable_lengths(p, kinematic_angles(p, np.deg2rad(200) * x, np.deg2rad(-40) * x))
        a, b = reference.update(L, [0.0, 0.2 * x, 0.0]), compiled.update(L, [0.0, 0.2 * x, 0.0])
        assert (a.status, a.iterations) == (b.status, b.iterations)
        assert np.abs(a.joint_angles - b.joint_angles).max() < 1e-10
        on_stops += int(np.isclose(np.abs(b.joint_angles), p.joint_limit).any())
    assert on_stops > 10 and (b.tensions == 0.0).any()


def test_bench_tick_prints_the_breakdown_and_the_ratio(capsys):
    """A short `hrm bench tick`: every part row, the rest, the whole tick and the ratio."""
    from clients.cli import main

    assert main(["bench", "tick", "--ticks", "40", "--slsqp-every", "0"]) == 0
    out = capsys.readouterr().out
    for name, what, *_ in bench_tick.PARTS:
        assert what in out, name
    assert "rest: input checks" in out and "whole tick, median (Estimator.update)" in out
    ratio = float(out.split("whole tick, median (Estimator.update)")[1].split()[2].rstrip("x"))
    assert np.isfinite(ratio) and ratio > 0  # a speed, not a timed test: no threshold
