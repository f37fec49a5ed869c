"""`hrm diagnose` on recordings with a real tracker's faults: an unregistered frame,
dropouts and outliers, alone and with physics (SPEC §6 gaps, §7 `measurement`, `samples`).

The recordings are the paper's protocol, coarsely sampled, with seeded noise; the
tracker's faults are applied after the physics (`solver.tracking`).
"""

from __future__ import annotations

import numpy as np
import pytest

from clients.diagnose import build_report, fitted_model_text, summary
from clients.recording import read_recording, write_recording
from solver.diagnosis.pipeline import diagnose
from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.measurement import Registration
from solver.model_file import load_measurement, load_model
from solver.params import RobotParams
from solver.recording import Recording
from solver.tracking import TrackerFaults, outlier_and_dropout_rows, track

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
SCHEDULE = paper_protocol(sweep_time=3.0, step_time=0.4)
#: 1.8 mm and 1.5 deg off, as in the issue
REGISTRATION = Registration((1.2e-3, -0.9e-3, 1.0e-3), tuple(np.deg2rad(1.5) * np.array([0.6, 0.0, 0.8])))


def recording(effects: dict, faults: TrackerFaults, tip_only: bool = False, seed: int = 1,
              dt: float = 0.15) -> Recording:
    sim = track(simulate(P, truth_from_effects(effects), SCHEDULE, dt=dt, seed=seed), faults, seed)
    data = Recording.of(sim)
    return Recording(data.t, data.L, data.F, data.tip) if tip_only else data


def run(data: Recording) -> tuple[dict, object]:
    diag = diagnose(P, data, max_fit_samples=120)
    return build_report(data, diag), diag


def registration_error(report: dict, truth: Registration) -> tuple[float, float]:
    par = report["measurement"][0]["parameters"]
    fitted = Registration(par["translation"], par["rotation"])
    dt = np.linalg.norm(np.subtract(fitted.translation, truth.translation))
    dR = fitted.matrix @ truth.matrix.T
    return float(dt), float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))


def assert_registration(report: dict, truth: Registration, tol: float = 0.2) -> None:
    """Translation and rotation recovered within `tol` of their size."""
    dt, dang = registration_error(report, truth)
    assert dt <= tol * np.linalg.norm(truth.translation)
    assert dang <= tol * np.linalg.norm(truth.rotation)


def held_within_noise(report: dict) -> bool:
    return report["final"]["heldout_mean_tip_error"] <= 2 * report["noise"]["tip_floor"]


def test_registration_alone_is_measurement_not_physics(tmp_path):
    data = recording({}, TrackerFaults(REGISTRATION))
    rep, diag = run(data)
    assert rep["verdict"] == "none" and rep["findings"] == []
    assert not rep["unexplained"]
    assert_registration(rep, REGISTRATION)
    assert held_within_noise(rep)
    assert rep["baseline"]["mean_tip_error"] > 5 * rep["noise"]["tip_floor"]  # as recorded: far off
    # the fitted model file carries it; the service and replays map measured data in
    path = tmp_path / "fit.toml"
    path.write_text(fitted_model_text(diag, rep, "rec.csv"))
    meas = load_measurement(path)
    assert np.allclose(meas.registration.translation, rep["measurement"][0]["parameters"]["translation"])
    assert meas.noise.tip is not None and meas.noise.markers is not None
    robot, effects = load_model(path)
    assert effects.is_nominal and robot == P
    base = meas.registration.to_base(data.tip)
    assert np.nanmean(np.linalg.norm(base - diag.nominal.tip, axis=1)) <= 2 * rep["noise"]["tip_floor"]


def test_a_tracker_far_from_the_base_with_gaps_and_outliers():
    """A tracker 11 cm and 78° from the base, 2 % dropouts, 2 % outliers, no physics."""
    far = Registration((0.05, -0.02, 0.1), (0.3, 1.2, -0.5))
    faults = TrackerFaults(far, dropout=0.02, outliers=0.02)
    data = recording({}, faults, seed=3)
    rep, _ = run(data)
    drop, out = outlier_and_dropout_rows(len(data), faults, 3)
    assert rep["verdict"] == "none" and not rep["unexplained"]
    assert rep["samples"]["missing_tip"] == drop.size
    assert sorted(rep["samples"]["outlier_rows"]) == out.tolist()
    dt, dang = registration_error(rep, far)
    assert dt < 5e-5 and dang < np.deg2rad(0.1)
    assert held_within_noise(rep)


@pytest.mark.slow
def test_registration_and_friction_tip_only_gives_both():
    data = recording({"cable_friction": 0.15}, TrackerFaults(REGISTRATION), tip_only=True, dt=0.1)
    rep, _ = run(data)
    assert rep["verdict"] == "cable_friction"
    mu = next(f for f in rep["findings"] if f["effect"] == "cable_friction")["parameters"]["mu"]
    assert abs(mu - 0.15) <= 0.2 * 0.15
    assert_registration(rep, REGISTRATION)
    assert held_within_noise(rep) and not rep["unexplained"]
    assert all(m["effect"] == "registration" for m in rep["measurement"])


@pytest.mark.integration  # a whole recording diagnosed end to end
def test_dropouts_are_accepted_and_counted(tmp_path):
    faults = TrackerFaults(dropout=0.03)
    sim = track(simulate(P, truth_from_effects({"pretension": 6.5}), SCHEDULE, dt=0.15, seed=2),
                faults, 2)
    path = write_recording(tmp_path / "gaps.csv", sim.t, sim.L, sim.F, sim.tip, sim.T, sim.markers)
    data = read_recording(path)  # empty cells, as a tracker's export has them
    drop, _ = outlier_and_dropout_rows(len(sim.t), faults, 2)
    rep, _ = run(data)
    assert rep["samples"]["missing_tip"] == drop.size > 0
    assert rep["samples"]["used"] == rep["samples"]["total"] == len(sim.t)
    assert rep["verdict"] == "pretension"
    par = rep["findings"][0]["parameters"]["pretension"]
    assert abs(par - 6.5) <= 0.2 * 6.5
    assert held_within_noise(rep)
    assert np.isfinite(rep["final"]["mean_tip_error"])


@pytest.mark.slow
def test_outliers_are_counted_and_move_nothing():
    clean = recording({"cable_friction": 0.1}, TrackerFaults(), seed=4)
    faults = TrackerFaults(outliers=0.02)
    messy = recording({"cable_friction": 0.1}, faults, seed=4)
    _, out_rows = outlier_and_dropout_rows(len(clean), faults, 4)
    rep0, _ = run(clean)
    rep1, _ = run(messy)
    s = rep1["samples"]
    assert s["outliers"] == out_rows.size and sorted(s["outlier_rows"]) == out_rows.tolist()
    assert rep1["verdict"] == rep0["verdict"] == "cable_friction"
    # noise floor and held-out error as without the outliers
    assert abs(rep1["noise"]["tip_std"] / rep0["noise"]["tip_std"] - 1) < 0.1
    assert abs(rep1["final"]["heldout_mean_tip_error"] / rep0["final"]["heldout_mean_tip_error"] - 1) < 0.1
    assert held_within_noise(rep1)
    assert "outliers" in summary(rep1)



@pytest.mark.slow
def test_a_load_cell_off_is_a_discovered_offset_on_the_right_cable():
    """Outside the library: cable 1's load cell reads 1 N high (its zero drifted).  No effect
    explains a tension error on one cable alone; the dictionary's load-cell offset (a term
    on the measured tension, not the mechanics) does, on cable 1, and nothing else is found."""
    sim = simulate(P, truth_from_effects({}), SCHEDULE, dt=0.15, seed=6)
    data = Recording.of(sim)
    T = data.T.copy()
    T[:, 1] += 1.0
    rep, _ = run(data.with_measured(data.tip, data.markers, T))
    assert rep["verdict"] == "discovered" and len(rep["findings"]) == 1
    terms = rep["findings"][0]["parameters"]["terms"]
    assert [t["term"] for t in terms] == ["cable_1_load_cell"] and terms[0]["cable"] == 1
    assert abs(terms[0]["coefficient"] - 1.0) <= 0.2
    assert rep["unexplained"] is False and held_within_noise(rep)
    assert rep["rejected"]  # what was ruled out is listed
    assert "load cell" in summary(rep)
