"""`hrm diagnose` on lumped friction (a friction force at each cable's entry, on its whole
length: a sheath entry, an actuator pulley, a rigid-body engine's tendon friction), and
the three friction laws told apart (SPEC §7 `cable_friction`, `law`)."""

from __future__ import annotations

import pytest
from test_diagnose import assert_modelled_to_noise, diagnose, params_of, within

from clients.diagnose import build_report
from clients.generate import simulate_engine
from solver.diagnosis.pipeline import diagnose as run_diagnose
from solver.generate import paper_protocol, truth_from_effects
from solver.params import RobotParams
from solver.recording import Recording

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
SLOW = paper_protocol(sweep_time=3.0, step_time=0.4)
FAST = paper_protocol(sweep_time=1.0, step_time=0.4)
GRAVITY = {"gravity": [0.0, -9.81, 0.0]}  # on its side: 5 g at the tip, 0.5 g per segment


@pytest.mark.slow
@pytest.mark.parametrize(("force", "schedule", "extra"), [
    (0.3, SLOW, {}), (1.0, SLOW, GRAVITY), (0.3, FAST, GRAVITY), (1.0, FAST, {})],
    ids=["0.3N-slow", "1.0N-slow-gravity", "0.3N-fast-gravity", "1.0N-fast"])
def test_lumped_friction_is_found_lumped(force, schedule, extra):
    """Lumped friction of 0.3 N and 1 N per cable, slow and fast sweeps, with and without
    gravity: the verdict is friction with law `lumped` and its force within 20 %, gravity
    found where the robot lies on its side, nothing else, and the final model at the noise."""
    rep = diagnose({"lumped_friction": force} | extra, schedule=schedule)
    names = [f["effect"] for f in rep["findings"]]
    assert set(names) == {"cable_friction", *(["gravity"] if extra else [])}
    assert rep["verdict"] == "cable_friction" or (extra and rep["verdict"] == "gravity")
    par = params_of(rep, "cable_friction")
    assert par["law"] == "lumped" and within(par["friction_force"], force)
    assert par["slack"] == "free"  # a slack cable carries none, as in the recording
    assert par["friction_force_std"] < 0.1 * force
    assert rep["unexplained"] is False
    assert_modelled_to_noise(rep)
    diag = rep["_diag"]
    assert diag.effects.cable_friction_law == "lumped"
    assert diag.effects.cable_friction_force == pytest.approx(par["friction_force"])


def assert_held_lumped_friction_alone(rep: dict, force: float) -> None:
    """The verdict and only finding is lumped friction of `force` that also holds a slack
    cable, its rival rule listed as rejected, and the final model at the noise."""
    assert rep["verdict"] == "cable_friction" and [f["effect"] for f in rep["findings"]] == ["cable_friction"]
    par = params_of(rep, "cable_friction")
    assert (par["law"], par["slack"]) == ("lumped", "held") and within(par["friction_force"], force)
    free = [r for r in rep["rejected"] if r["effect"] == "cable_friction_lumped"]
    assert free and free[0]["delta_bic"] > 10
    assert rep["_diag"].effects.cable_friction_slack == "held"
    assert rep["unexplained"] is False
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_friction_that_holds_slack_cables_is_found_held():
    """Lumped friction that also holds a slack cable (a tendon that can push), 1 N on the
    fast sweep, where the far cable's spring nearly goes slack: found with `slack: held`."""
    assert_held_lumped_friction_alone(diagnose({"lumped_friction_held": 1.0}, schedule=FAST), 1.0)


@pytest.mark.slow
def test_mujoco_tendon_friction_is_lumped_and_held_not_a_gravity():
    """MuJoCo's tendon frictionloss (the other engine), 1 N on a fast sweep: lumped friction
    that holds a slack cable, as frictionloss does; the free rule's misfit near the slack
    cable is not passed off as a gravity (the first version found an axial one)."""
    sim = simulate_engine("mujoco", P, truth_from_effects({"friction_force": 1.0}),
                          paper_protocol(sweep_time=1.5, step_time=0.3), dt=0.3, seed=1)
    data = Recording.of(sim)
    diag = run_diagnose(P, data, max_fit_samples=120)
    rep = build_report(data, diag) | {"_diag": diag}
    assert_held_lumped_friction_alone(rep, 1.0)


@pytest.mark.slow
@pytest.mark.parametrize(("effects", "law", "key", "value"), [
    ({"cable_friction": 0.1}, "capstan", "mu", 0.1),
    ({"friction_force": 0.3}, "constant", "friction_force", 0.3)], ids=["capstan", "constant"])
def test_the_other_laws_stay_theirs(effects, law, key, value):
    """With the lumped law in the library a capstan recording is still capstan and a
    constant-force one constant, and neither is lumped friction."""
    rep = diagnose(effects)
    assert rep["verdict"] == "cable_friction" and [f["effect"] for f in rep["findings"]] == ["cable_friction"]
    par = params_of(rep, "cable_friction")
    assert par["law"] == law and within(par[key], value)
    lumped = [r for r in rep["rejected"] if r["effect"] == "cable_friction_lumped"]
    assert lumped and lumped[0]["delta_bic"] > 10  # tried, and worse by the evidence
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_capstan_and_lumped_friction_together():
    """Capstan friction at the holes and a lumped force at the entry on one robot: both
    laws in one finding (`capstan+lumped`), each within 20 %, neither listed as rejected."""
    rep = diagnose({"cable_friction": 0.1, "lumped_friction": 0.5})
    assert [f["effect"] for f in rep["findings"]] == ["cable_friction"]
    par = params_of(rep, "cable_friction")
    assert par["law"] == "capstan+lumped"
    assert within(par["mu"], 0.1) and within(par["friction_force"], 0.5)
    final = set(rep["_diag"].selection.final.names)
    assert not final & {r["effect"] for r in rep["rejected"]}
    assert_modelled_to_noise(rep)
