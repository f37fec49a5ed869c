"""The tick as free functions over (Model, Workspace, TickState): the Estimator is them, a
snapshot restores the state exactly (friction's slides, the trust radius, the predictor,
the QP's warm start), and a failed tick leaves the state as it was."""

import numpy as np
import pytest

from solver import Effects, Estimator, Model, RobotParams, cable_lengths, kinematic_angles
from solver.tick import TickSettings, TickState, tick
from solver.workspace import Workspace

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
#: the nominal model, capstan friction with per-hole slides (a friction-free tick beside it,
#: on the compiled kernels) and the constant friction law (the numpy tick)
MODELS = {
    "nominal": Effects(),
    "capstan-holes": Effects(cable_friction=0.1),
    "constant": Effects(cable_friction_force=0.3),
}


def command(s: float) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, np.deg2rad(90 * s), np.deg2rad(-40 * s)))


def inputs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """A sweep that reverses (friction's slides turn) under a varying load."""
    s = np.sin(np.pi * k / 40)
    return command(s), np.array([0.0, 0.2 * s, 0.05])


def same_estimate(a, b, admm: bool = True) -> bool:
    """a and b bit-identical, and took the same work (`admm`: the QPs' iterations too)."""
    return (np.array_equal(a.joint_angles, b.joint_angles) and np.array_equal(a.tensions, b.tensions)
            and np.array_equal(a.tip, b.tip) and a.moment_residual == b.moment_residual
            and (a.iterations, a.qp_solves, a.status) == (b.iterations, b.qp_solves, b.status)
            and (not admm or a.qp_iterations == b.qp_iterations))


@pytest.mark.parametrize("step", ["structured", "lifted", "dense"])
@pytest.mark.parametrize("effects", MODELS.values(), ids=MODELS.keys())
def test_restored_snapshot_ticks_as_if_the_ticks_in_between_never_were(effects, step):
    """Two estimators on one sweep; one of them, at tick 30, ticks two wild commands (a
    reversal, a follower force) and restores its snapshot: every later estimate is
    bit-identical to the other's, slides included.  (The lifted step's ADMM may take other
    iterations to the same step: OSQP's warm start is restored as its (x, y), not its
    internal z; its step is the direct solve on the active set.)"""
    plain, rejected = Estimator(P, effects, step=step), Estimator(P, effects, step=step)
    differed = False
    for k in range(70):
        L, F = inputs(k)
        if k == 30:
            snap = rejected.snapshot()
            wild = rejected.update(command(-0.9), [0.5, -0.3, 0.2], frame="tip")
            rejected.update(command(0.9), [0.5, -0.3, 0.2])
            differed = not np.allclose(rejected.slide, plain.slide) if effects.cable_friction_force \
                or effects.cable_friction else True
            assert np.abs(wild.joint_angles - plain.joint_angles).max() > 0.1  # really elsewhere
            rejected.restore(snap)
        a, b = plain.update(L, F), rejected.update(L, F)
        assert same_estimate(a, b, admm=step != "lifted"), k
        if effects.cable_friction or effects.cable_friction_force:
            assert np.array_equal(plain.slide, rejected.slide)
    assert differed  # the wild ticks had moved the slides


def test_a_snapshot_is_independent_and_can_be_restored_twice():
    """Restoring a snapshot twice gives the same ticks both times; ticking on does not change it."""
    est = Estimator(P, MODELS["capstan-holes"])
    for k in range(20):
        est.update(*inputs(k))
    snap = est.snapshot()
    slide = est.slide.copy()
    runs = []
    for _ in range(2):
        est.restore(snap)
        runs.append([est.update(*inputs(k)) for k in range(20, 30)])
    assert all(same_estimate(a, b) for a, b in zip(*runs, strict=True))
    assert np.array_equal(snap.state.units.get("slide"), slide)


def test_a_snapshot_before_the_first_tick_restores_a_fresh_estimator():
    theta0 = np.full(P.n_joints, 0.05)
    for step in ("structured", "dense"):
        fresh, used = Estimator(P, theta0=theta0, step=step), Estimator(P, theta0=theta0, step=step)
        snap = used.snapshot()
        used.update(*inputs(5))
        used.restore(snap)
        assert same_estimate(fresh.update(*inputs(3)), used.update(*inputs(3)))


def test_the_estimator_is_the_free_tick():
    """`tick` over a Model, a Workspace and a TickState built by hand gives the Estimator's
    estimates, and updates the state in place."""
    effects = MODELS["capstan-holes"]
    model = Model(P, effects)
    settings = TickSettings.of(P)
    ws, state = Workspace.new(model), TickState.new(model, settings)
    assert ws.compiled and ws.free is not None and state.free is not None
    est = Estimator(P, effects)
    for k in range(15):
        L, F = inputs(k)
        assert same_estimate(tick(model, ws, state, settings, L, F), est.update(L, F))
    assert np.array_equal(state.theta, est.joint_angles)
    assert np.array_equal(state.units.get("slide"), est.slide)


@pytest.mark.parametrize("effects", MODELS.values(), ids=MODELS.keys())
def test_invalid_input_changes_nothing(effects):
    """A tick that raises (bad shapes, NaN, a malformed slide) leaves the state as it was:
    the next tick is the one that would have come."""
    plain, failed = Estimator(P, effects), Estimator(P, effects)
    for k in range(10):
        plain.update(*inputs(k))
        failed.update(*inputs(k))
    for bad in ({"L": np.full(4, np.nan)}, {"F": np.zeros(2)}, {"slide": np.ones(3)}):
        args = {"L": inputs(10)[0], "F": inputs(10)[1], **bad}
        with pytest.raises(ValueError):
            failed.update(args["L"], args["F"], slide=args.get("slide"))
    assert same_estimate(plain.update(*inputs(10)), failed.update(*inputs(10)))
