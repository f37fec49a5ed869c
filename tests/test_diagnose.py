"""`hrm diagnose` on generated recordings where the effect is present but not labelled.

The recordings are small (the paper's protocol, coarsely sampled, seeded noise); the
diagnosis is given only the nominal robot.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from clients.diagnose import build_report
from solver.cables import cable_lengths
from solver.diagnosis.pipeline import diagnose as run_diagnose
from solver.diagnosis.replay import slide_directions
from solver.effects import Effects
from solver.generate import Schedule, paper_protocol, simulate, truth_from_effects
from solver.kinematics import kinematic_angles
from solver.model_file import load_model, model_toml
from solver.params import RobotParams
from solver.recording import Recording
from solver.sqp import Estimator

LAYER = "integration"  # whole recordings diagnosed end to end (tests/conftest.py: the layers)

P = RobotParams()
SCHEDULE = paper_protocol(sweep_time=3.0, step_time=0.4)


def diagnose(effects: dict, tip_only: bool = False, seed: int = 1, dt: float = 0.15,
             schedule: Schedule = SCHEDULE) -> dict:
    sim = simulate(P, truth_from_effects(effects), schedule, dt=dt, seed=seed)
    data = Recording.of(sim)
    if tip_only:
        data = Recording(data.t, data.L, data.F, data.tip)
    diag = run_diagnose(P, data, max_fit_samples=120)
    report = build_report(data, diag)
    report["_diag"] = diag
    return report


def params_of(report: dict, effect: str) -> dict:
    return next(f["parameters"] for f in report["findings"] if f["effect"] == effect)


def within(value: float, truth: float, tol: float = 0.2) -> bool:
    return abs(value - truth) <= tol * abs(truth)


def assert_modelled_to_noise(report: dict) -> None:
    floor = report["noise"]["tip_floor"]
    assert report["final"]["heldout_mean_tip_error"] <= 2 * floor


def test_noise_only_is_none():
    rep = diagnose({})
    assert rep["verdict"] == "none"
    assert rep["findings"] == []
    assert_modelled_to_noise(rep)


@pytest.mark.parametrize(("effect", "value", "key"), [
    ("pretension", 6.5, "pretension"),
    ("cable_stiffness", 0.8, "stiffness_factor"),
    ("joint_stiffness", 0.02, "joint_stiffness"),
    ("time_delay", 0.15, "time_delay"),
    ("hole_radius", 1.76e-3, "hole_radius"),
    ("cable_friction", 0.1, "mu"),  # stick-slip per hole in the generator, all channels
])
def test_single_scalar_effect(effect, value, key):
    rep = diagnose({effect: value})
    assert rep["verdict"] == effect
    assert within(params_of(rep, effect)[key], value)
    assert_modelled_to_noise(rep)


def test_force_bias():
    bias = [0.05, 0.0, 0.05]
    rep = diagnose({"force_bias": bias})
    assert rep["verdict"] == "force_bias"
    got = np.asarray(params_of(rep, "force_bias")["force_bias"])
    assert np.linalg.norm(got - bias) <= 0.2 * np.linalg.norm(bias)
    assert_modelled_to_noise(rep)


def test_gravity_horizontal_robot():
    rep = diagnose({"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3, "segment_mass": 1e-3})
    assert rep["verdict"] == "gravity"
    g = params_of(rep, "gravity")
    assert np.dot(g["gravity"], [0, -1, 0]) / 9.81 > 0.95
    assert within(g["tip_mass"], 8e-3)
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_friction_from_tip_positions_only():
    rep = diagnose({"cable_friction": 0.15}, tip_only=True, dt=0.1)
    assert rep["verdict"] == "cable_friction"
    assert within(params_of(rep, "cable_friction")["mu"], 0.15)
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_two_effects_found():
    rep = diagnose({"cable_stiffness": 0.8, "force_bias": [0.0, 0.06, 0.0]})
    names = {f["effect"] for f in rep["findings"]}
    assert {"cable_stiffness", "force_bias"} <= names
    assert within(params_of(rep, "cable_stiffness")["stiffness_factor"], 0.8)
    assert_modelled_to_noise(rep)


def test_report_schema_and_model_file(tmp_path):
    rep = diagnose({"joint_stiffness": 0.02})
    diag = rep.pop("_diag")
    text = json.dumps(rep)
    back = json.loads(text)
    assert set(back["baseline"]) == {"mean_tip_error", "max_tip_error"}
    assert set(back["final"]) == {"mean_tip_error", "max_tip_error", "heldout_mean_tip_error"}
    for f in back["findings"]:
        assert {"effect", "parameters", "evidence", "location", "improvement"} <= set(f)
    path = tmp_path / "fitted.toml"
    path.write_text(model_toml(diag.robot, diag.effects, "test"))
    robot, effects = load_model(path)
    assert robot == diag.robot
    assert within(effects.joint_stiffness, 0.02)


def plain_capstan_recording(mu: float, dt: float = 0.15, seed: int = 3) -> Recording:
    """The simplest reading of the effect, as another simulator of the SPEC might write it:
    capstan friction whose direction is the command's (hauled in / paid out, held while the
    command stands), solved by this project's estimator; tip positions only, seeded noise."""
    t = np.arange(0.0, SCHEDULE.times[-1], dt)
    bend, F = SCHEDULE.at(t)
    L = np.array([cable_lengths(P, kinematic_angles(P, bx, by)) for bx, by in bend])
    slides = slide_directions(L)
    est = Estimator(P, Effects(cable_friction=mu), max_iterations=60, tolerance=1e-10)
    tip = np.array([est.update(L[k], F[k], slide=slides[k]).tip for k in range(t.size)])
    tip += np.random.default_rng(seed).normal(0.0, 1e-4, tip.shape)
    return Recording(t, L, F, tip)


@pytest.mark.slow
def test_friction_of_a_plain_capstan_simulator():
    """Friction whose slide follows the command alone is recognised as such and its μ
    recovered closely, with the slide rule written to the model the service runs."""
    data = plain_capstan_recording(0.12)
    diag = run_diagnose(P, data, max_fit_samples=120)
    rep = build_report(data, diag)
    assert rep["verdict"] == "cable_friction"
    par = params_of(rep, "cable_friction")
    assert within(par["mu"], 0.12, 0.1) and par["slide"] == "command"
    assert diag.effects.cable_friction_slide == "command"
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_gravity_and_friction_on_a_horizontal_robot():
    """Gravity's moment depends on the pose, a force bias acts at the tip only: on a
    horizontal robot with friction both are found, and gravity, not a force bias."""
    rep = diagnose({"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3, "segment_mass": 1e-3,
                    "cable_friction": 0.1})
    names = [f["effect"] for f in rep["findings"]]
    assert names[0] == "gravity" and "cable_friction" in names and "force_bias" not in names
    g = params_of(rep, "gravity")
    assert np.dot(g["gravity"], [0, -1, 0]) / 9.81 > 0.95 and within(g["tip_mass"], 8e-3)
    assert_modelled_to_noise(rep)
