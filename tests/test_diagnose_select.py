"""`hrm diagnose` choosing between effects that look alike, each on its own evidence: one
stiff joint (per joint, not uniform, not a force bias), one cable zeroed off (its offset,
the common mode in the pretension), constant (Coulomb) friction (friction, not a delay),
and a pretension drop behind a tracker that is not registered (both, or the alternatives
said).  (A kinked joint outside the library: tests/test_discovered.py.)
"""

from __future__ import annotations

import numpy as np
import pytest
from test_diagnose import P, assert_modelled_to_noise, diagnose, params_of, within
from test_diagnose_measurement import REGISTRATION, assert_registration, recording

from clients.diagnose import build_report
from clients.sim import trajectory
from clients.sim_truth import measured_run
from solver.diagnosis.pipeline import diagnose as run_diagnose
from solver.recording import Recording
from solver.tracking import TrackerFaults

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


@pytest.mark.slow
def test_one_stiff_joint_is_found_per_joint():
    """A fouled joint 4: the markers diverge after it, so a stiffness per joint is tried
    and wins over a uniform one and over the tip-side effects."""
    rep = diagnose({"stiff_joint": [4, 0.05]})
    assert rep["verdict"] == "joint_stiffness" and len(rep["findings"]) == 1
    kappa = np.asarray(params_of(rep, "joint_stiffness")["joint_stiffness"])
    assert kappa.shape == (10,) and int(np.argmax(kappa)) == 3
    assert within(kappa[3], 0.05)
    assert np.max(np.abs(np.delete(kappa, 3))) < 0.2 * 0.05
    assert_modelled_to_noise(rep)
    assert not rep["unexplained"]


@pytest.mark.slow
def test_a_cable_zeroed_off_is_found_on_the_right_cable():
    """Cable 1 zeroed 0.25 mm off: its tension is off at every pose, so its offset is tried;
    reported with zero mean, the common mode k·0.0625 mm in the pretension."""
    truth = np.array([0.0, 2.5e-4, 0.0, 0.0])
    rep = diagnose({"cable_offset": truth.tolist()})
    assert rep["verdict"] == "cable_offset"
    assert {f["effect"] for f in rep["findings"]} == {"cable_offset", "pretension"}
    off = np.asarray(params_of(rep, "cable_offset")["cable_offset"])
    zero_mean = truth - truth.mean()
    assert int(np.argmax(np.abs(off))) == 1
    assert np.linalg.norm(off - zero_mean) <= 0.2 * np.linalg.norm(zero_mean)
    drop = P.pretension - params_of(rep, "pretension")["pretension"]
    assert within(drop, P.k * truth.mean())
    assert_modelled_to_noise(rep)
    assert not rep["unexplained"]


@pytest.mark.slow
def test_constant_friction_is_friction_not_a_delay():
    """Coulomb friction from tip positions only: its hysteresis does not vanish at small
    bends, which a capstan law's does; a held command does not lag, so no delay."""
    rep = diagnose({"friction_force": 0.3}, tip_only=True, dt=0.1)
    names = [f["effect"] for f in rep["findings"]]
    assert rep["verdict"] == "cable_friction" and "time_delay" not in names
    par = params_of(rep, "cable_friction")
    assert par["law"] in ("constant", "both")
    assert within(par["friction_force"], 0.3)
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_a_pretension_drop_behind_an_unregistered_tracker_gives_both():
    """Registration does not swallow physics, nor physics the registration."""
    data = recording({"pretension": 4.0}, TrackerFaults(REGISTRATION))
    rep = build_report(data, run_diagnose(P, data, max_fit_samples=120))
    assert rep["verdict"] == "pretension"
    assert within(params_of(rep, "pretension")["pretension"], 4.0)
    assert_registration(rep, REGISTRATION)
    assert_modelled_to_noise(rep)
    assert not rep["unexplained"]


def test_a_pretension_drop_in_a_short_capture_is_said_to_be_ambiguous():
    """A live capture, a pan and a tilt sweep without loads behind an unregistered tracker:
    a pretension drop and a stiffer cable bend the robot alike there.  The registration
    is recovered, the finding is one of the two with the other as its alternative."""
    L, F = np.empty((0, 4)), np.empty((0, 3))
    for name in ("pan", "tilt"):
        tr = trajectory(name, 50.0, 2.0)
        L, F = np.vstack([L, tr.commands(P)]), np.vstack([F, tr.F])
    m, _ = measured_run(P, L, F, {"pretension": 3.5}, noise=5e-5, seed=2, registration=REGISTRATION)
    data = Recording(np.arange(len(L)) / 50.0, L, F, m.tip, None, m.markers)
    rep = build_report(data, run_diagnose(P, data))
    rivals = {"pretension", "cable_stiffness"}
    assert rep["verdict"] in rivals
    alternatives = rep["findings"][0]["alternatives"]
    assert {a["effect"] for a in alternatives} & (rivals - {rep["verdict"]})
    assert all(a["separated_by"] and a["evidence"] for a in alternatives)
    if rep["verdict"] == "pretension":
        assert within(params_of(rep, "pretension")["pretension"], 3.5)
    assert_registration(rep, REGISTRATION)
    assert_modelled_to_noise(rep)
