"""The MuJoCo engine (`clients.engine_mujoco`): an independent model of the robot that must
agree with the solver's equilibrium where their physics agree, and says so where not."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from clients import engine_mujoco as em
from clients.recording import read_recording
from solver.cables import cable_lengths
from solver.generate import TrueRobot, generator_rest, truth_from_effects
from solver.kinematics import kinematic_angles
from solver.params import RobotParams
from solver.sqp import Estimator

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
#: (Θ_x, Θ_y) rad of the kinematic command, tip force N: bends in several planes, loads,
#: a slack cable (90° pan) and joints pushed into their limits (90° pan, 0.5 N towards -y)
POSES = [((0.0, 0.0), (0.0, 0.0, 0.0)), ((0.5, 0.0), (0.0, 0.0, 0.0)), ((1.0, 0.3), (0.0, 0.0, 0.0)),
         ((0.3, -0.8), (0.3, 0.2, 0.1)), ((np.pi / 2, 0.0), (0.0, 0.0, 0.0)),
         ((np.pi / 2, 0.0), (0.0, -0.5, 0.0)), ((-0.6, 0.9), (0.0, 0.0, -0.4)), ((0.2, 0.0), (0.0, 0.3, 0.2))]


def command(bend: tuple[float, float]) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, *bend))


def test_the_nominal_robot_rests_where_the_solver_puts_it():
    robot = em.MujocoRobot(P)
    est = Estimator(P, max_iterations=80, tolerance=1e-12)
    limits = 0
    for bend, F in POSES:
        L, F = command(bend), np.asarray(F)
        theta, T, tip, markers = robot.rest(L, F)
        for _ in range(4):  # continuation from the previous pose, to the solver's tolerance
            e = est.update(L, F)
        assert np.linalg.norm(tip - e.tip) < 1e-6, (bend, F)
        assert np.max(np.linalg.norm(markers - e.markers, axis=1)) < 1e-6
        assert np.max(np.abs(theta - e.joint_angles)) < 1e-5
        assert np.max(np.abs(T - e.tensions)) < 1e-3
        limits += int(np.any(np.abs(e.joint_angles) >= P.joint_limit - 1e-9))
    assert limits >= 1  # the poses do reach a joint limit
    assert robot.counters.unsettled == 0
    assert np.allclose(robot.path_lengths(), cable_lengths(P, theta), atol=1e-9)


@pytest.mark.parametrize("effects", [
    {"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3, "segment_mass": 1e-3, "mass_points": 1},
    {"joint_stiffness": 0.02, "kinked_joint": [5, 3e-3]},
    {"stiff_joint": [4, 0.05], "cable_offset": [0.0, 2.5e-4, 0.0, 0.0]},
    {"cable_stiffness": 0.8, "pretension": 6.5, "hole_radius": 1.76e-3},
])
def test_hidden_effects_rest_where_the_other_generator_puts_them(effects):
    """Gravity on segment masses, joint springs and a kinked joint (a spring's rest angle
    offset), cable offsets, stiffness, pretension and hole radius: MuJoCo's rest against
    the equilibrium of this project's own generator (`solver.generate.TrueRobot`)."""
    truth = truth_from_effects(effects)
    robot, other = em.MujocoRobot(P, truth), TrueRobot(P, truth)
    theta = np.zeros(P.n_joints)
    offset = np.asarray(truth.cable_offset)
    for bend, F in POSES[:4] + POSES[6:]:
        L, F = command(bend) + offset, np.asarray(F)
        _, _, tip, _ = robot.rest(L, F)
        theta, _, fk = other.step(theta, L, F)
        theta, _, fk = other.step(theta, L, F)
        assert np.linalg.norm(tip - fk.tip) < 1e-6, (effects, bend, F)


def lumped_quasi_static_tip(L: np.ndarray, s: np.ndarray, f: float) -> np.ndarray:
    """The tip of a rate-independent lumped friction f (N) on cables sliding in directions s
    (+1: path lengthening): tensions T_j + s_j·f, i.e. the friction-free robot at commands
    L_j - s_j·f/k (no cable slack)."""
    est = Estimator(P, max_iterations=80, tolerance=1e-12)
    for _ in range(4):
        e = est.update(L - s * f / P.k, np.zeros(3))
    return e.tip


@pytest.mark.slow
def test_lumped_friction_holds_the_robot_back_and_reverses_with_the_motion():
    """Tendon frictionloss on a pan sweep 0 -> 1 -> 0 rad: cables 0, 1, 2 lengthen and
    cable 3 shortens on the way up, the other way on the way back.  The robot bends less
    than the friction-free one on the way up and more on the way back, by about what a
    rate-independent lumped friction does, and a held command does not drift."""
    f = 0.3
    robot, free = em.MujocoRobot(P, truth_from_effects({"friction_force": f})), em.MujocoRobot(P)
    s_up = np.array([1.0, 1.0, 1.0, -1.0])
    path = list(np.linspace(0.0, 1.0, 6)) + list(np.linspace(1.0, 0.0, 6))[1:]
    for k, bx in enumerate(path):
        L = command((bx, 0.0))
        tip = robot.rest(L, np.zeros(3))[2]
        tip_free = free.rest(L, np.zeros(3))[2]
        if 0 < k < 5 or 5 < k < 10:
            s = s_up if k < 5 else -s_up
            want = lumped_quasi_static_tip(L, s, f)[1] - tip_free[1]
            got = tip[1] - tip_free[1]
            assert np.sign(got) == np.sign(want) == (1 if k < 5 else -1)  # less bent going up
            assert abs(got - want) < 0.3 * abs(want), (bx, got, want)
    L = command((0.0, 0.0))
    held = robot.rest(L, np.zeros(3))[2]
    assert np.linalg.norm(robot.rest(L, np.zeros(3))[2] - held) < 1e-7


def test_friction_under_gravity_follows_the_command_not_a_rebound():
    """On its side with a heavy tip (8 g, 1 g per segment) and 0.5 N of tendon friction, a
    pan sweep 0 -> 1.2 -> 0 rad: the friction shifts every sample's tensions the way our
    lumped law does for the same moves (the robot follows its command quasi-statically).
    A fast ramp between samples let the tip overshoot and rebound, and the rebound set the
    friction's direction: the shifts of cables 1 and 3 came out of the opposite sign."""
    grav = {"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3, "segment_mass": 1e-3}
    f = 0.5
    robot = em.MujocoRobot(P, truth_from_effects({"friction_force": f, **grav}))
    free = em.MujocoRobot(P, truth_from_effects(grav))
    ours = generator_rest(P, truth_from_effects({"lumped_friction_held": f, **grav}))
    ours_free = generator_rest(P, truth_from_effects(grav))
    path = list(np.linspace(0.0, 1.2, 5)) + list(np.linspace(1.2, 0.0, 5))[1:]
    for k, bx in enumerate(path):
        L, F = command((bx, 0.0)), np.zeros(3)
        got = robot.rest(L, F)[1] - free.rest(L, F)[1]
        want = ours(L, F)[0] - ours_free(L, F)[0]
        for j in (1, 3) if k else ():  # the first sample starts the friction state
            assert np.sign(got[j]) == np.sign(want[j]), (bx, got, want)
            assert abs(got[j] - want[j]) < 0.4 * abs(want[j]), (bx, got, want)


def test_what_the_engine_cannot_realise_is_a_clear_error():
    with pytest.raises(ValueError, match="capstan"):
        em.MujocoRobot(P, truth_from_effects({"cable_friction": 0.1}))
    with pytest.raises(ValueError, match="linear"):
        em.MujocoRobot(P, truth_from_effects({"stiffening_cable": [1, 1e-4]}))
    with pytest.raises(ValueError, match="stiffness"):
        em.MujocoRobot(P, truth_from_effects({"kinked_joint": [5, 1e-2]}))


def test_without_mujoco_the_error_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(RuntimeError, match="pip install"):
        em.import_mujoco()


def test_hrm_generate_writes_a_mujoco_recording(tmp_path):
    out = tmp_path / "mj.csv"
    run = subprocess.run([sys.executable, "-m", "clients.cli", "generate", str(out), "--engine", "mujoco",
                          "--effect", "joint_stiffness=0.02", "--dt", "2.0", "--sweep-time", "2",
                          "--step-time", "0.5", "--dropout", "0.1"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    data = read_recording(out)
    assert len(data) > 10 and data.T is not None and data.markers is not None
    assert np.isnan(data.tip).any(axis=1).sum() == round(0.1 * len(data))
    bad = subprocess.run([sys.executable, "-m", "clients.cli", "generate", str(tmp_path / "x.csv"),
                          "--engine", "mujoco", "--effect", "cable_friction=0.1"],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "capstan" in bad.stderr
