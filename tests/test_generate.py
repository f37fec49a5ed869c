"""The recording generator: protocol, hidden effects, SPEC §6 files, and the CLI round trip."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from rrd import read_entities

from clients import diagnose as diagnose_cli
from clients import generate as generate_cli
from clients.recording import read_recording
from solver import Effects, solve_equilibrium
from solver.cables import cable_lengths
from solver.diagnosis.candidates import CANDIDATES
from solver.diagnosis.fit import fit as fit_effects
from solver.diagnosis.heldout import heldout_blocks, strata
from solver.diagnosis.noise import estimate_noise
from solver.diagnosis.parameters import values_of
from solver.diagnosis.pipeline import fit_subsample
from solver.diagnosis.problem import FitProblem
from solver.diagnosis.replay import replay, slide_directions
from solver.generate import OPTIONS, TrueRobot, Truth, paper_protocol, simulate, truth_from_effects
from solver.kinematics import kinematic_angles
from solver.model_file import load_model
from solver.params import RobotParams
from solver.recording import Recording

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
SHORT = paper_protocol(planes_deg=(0.0, 90.0), load_planes_deg=(0.0,), sweep_time=2.0,
                       step_time=0.3, load_angles_deg=(0.0, 60.0))


def test_nominal_generator_agrees_with_the_solver():
    sim = simulate(P, Truth(), SHORT, dt=0.25, noise=0.0, tension_noise=0.0)
    for k in range(0, len(sim.t), 7):
        est = solve_equilibrium(P, sim.L[k], sim.F[k])
        assert np.allclose(est.tip, sim.tip[k], atol=2e-6)


def test_protocol_reaches_90_degrees_and_100_grams():
    bend, load = SHORT.at(np.linspace(0, SHORT.times[-1], 2000))
    assert np.isclose(np.rad2deg(np.abs(bend).max()), 90.0, atol=0.5)
    assert np.isclose(np.linalg.norm(load, axis=1).max(), 0.1 * 9.81)


def test_friction_gives_hysteresis_and_bias_and_delay_are_hidden():
    sched = paper_protocol(planes_deg=(0.0,), load_planes_deg=(), sweep_time=2.0)
    t = np.arange(0.0, sched.times[-1] + 1e-9, 0.1)
    up = np.argmin(np.abs(t - 1.0))  # half way up
    down = np.argmin(np.abs(t - 3.0))  # same command on the way down
    plain = simulate(P, Truth(), sched, dt=0.1, noise=0.0)
    fric = simulate(P, Truth(mu=0.15), sched, dt=0.1, noise=0.0)
    assert np.allclose(plain.L[up], plain.L[down])
    gap_plain = np.linalg.norm(plain.tip[up] - plain.tip[down])
    gap_fric = np.linalg.norm(fric.tip[up] - fric.tip[down])
    assert gap_plain < 1e-6 < 1e-4 < gap_fric
    bias = simulate(P, Truth(force_bias=(0.0, 0.05, 0.0)), sched, dt=0.1, noise=0.0)
    assert np.allclose(bias.F - plain.F, [0.0, 0.05, 0.0])
    late = simulate(P, Truth(time_delay=0.2), sched, dt=0.1, noise=0.0)
    assert np.allclose(late.L, plain.L)
    assert np.allclose(late.tip[10], plain.tip[8], atol=1e-9)


@pytest.mark.integration  # a whole fit (or the CLI) end to end
def test_generate_then_diagnose_cli(tmp_path, capsys):
    csv = tmp_path / "rec.csv"
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    generate_cli.add_parser(sub)
    diagnose_cli.add_parser(sub)
    args = parser.parse_args(["generate", str(csv), "--effect", "pretension=6.5", "--dt", "0.3",
                              "--sweep-time", "3", "--step-time", "0.6", "--seed", "3"])
    assert args.func(args) == 0
    rec = read_recording(csv)
    assert rec.markers is not None and rec.T is not None
    out = tmp_path / "out"
    args = parser.parse_args(["diagnose", str(csv), "--report", str(out / "r.json"), "--quiet",
                              "--plots", str(out), "--model-out", str(out / "fit.toml"),
                              "--rerun", str(out / "d.rrd")])
    out.mkdir()
    assert args.func(args) == 0
    report = json.loads((out / "r.json").read_text())
    assert report["verdict"] == "pretension"
    assert {"baseline", "findings", "final", "verdict"} <= set(report)
    robot, effects = load_model(out / "fit.toml")
    assert abs(robot.pretension - 6.5) < 0.65 and effects.is_nominal
    assert (out / "tip_error_vs_bend.png").exists() and (out / "hysteresis.png").exists()
    assert (out / "segment_residuals.png").exists()
    assert "verdict: pretension" in capsys.readouterr().out
    shapes = read_entities(out / "d.rrd")  # measured, nominal and fitted shapes over time
    assert {"/shape/measured", "/shape/nominal", "/shape/fitted"} <= set(shapes)
    assert len(shapes["/shape/fitted"]) >= 1


# -- the calibration, friction and out-of-library options -----------------------------------
def test_options_table_parses_and_refuses():
    truth = truth_from_effects({"cable_offset": [2.5e-4, 0, 0, 0], "stiff_joint": [4, 0.05],
                                "friction_force": 0.5, "stiffening_cable": [1, 1e-4],
                                "lumped_friction": 0.3,
                                "gravity": [0, -9.81, 0], "tip_mass": 8e-3})
    assert truth.cable_offset == (2.5e-4, 0.0, 0.0, 0.0) and truth.stiff_joints == {4: 0.05}
    assert truth.friction_force == 0.5 and truth.stiffening == {1: 1e-4} and truth.lumped_friction == 0.3
    assert truth.tip_mass == 8e-3 and truth.segment_mass == 5e-4  # the gravity option's default
    assert np.allclose(truth.joint_stiffnesses(10), np.where(np.arange(1, 11) == 4, 0.05, 0.0))
    for bad, message in [({"backlash": 1.0}, "unknown effect 'backlash'; known: cable_friction"),
                         ({"cable_offset": [1e-4, 0.0]}, "4 comma-separated"),
                         ({"stiff_joint": 0.05}, "2 comma-separated"),
                         ({"friction_force": [1.0, 2.0]}, "one number")]:
        with pytest.raises(ValueError, match=message):
            truth_from_effects(bad)
    with pytest.raises(ValueError, match=r"joints 1\.\.10"):
        simulate(P, truth_from_effects({"stiff_joint": [11, 0.05]}), SHORT, dt=0.5)
    assert all(name in generate_cli.options_help() for name in OPTIONS)


@pytest.mark.parametrize(("truth", "effects", "offset"), [
    (Truth(cable_offset=(2.5e-4, 0.0, -1e-4, 0.0)), Effects(), np.array([2.5e-4, 0.0, -1e-4, 0.0])),
    (Truth(stiff_joints={4: 0.05}), Effects(joint_stiffness=[0.05 if i == 3 else 0.0 for i in range(10)]),
     np.zeros(4)),
], ids=["cable_offset", "stiff_joint"])
def test_calibration_options_are_the_model_of_the_solver(truth, effects, offset):
    """Without friction the generator's robot is the estimator's model with the effect:
    its shapes are the solver's equilibria for the commands (plus the offsets)."""
    sim = simulate(P, truth, SHORT, dt=0.25, noise=0.0, tension_noise=0.0)
    plain = simulate(P, Truth(), SHORT, dt=0.25, noise=0.0, tension_noise=0.0)
    assert np.abs(sim.tip - plain.tip).max() > 2e-4  # the effect shows
    for k in range(0, len(sim.t), 7):
        est = solve_equilibrium(P, sim.L[k] + offset, sim.F[k], effects=effects)
        assert np.allclose(est.tip, sim.tip[k], atol=2e-6)


def test_constant_friction_gives_a_load_independent_hysteresis():
    """Coulomb friction per cable: the way up and the way down differ at the same command,
    and the gap does not vanish at small bends as capstan friction's (wrap-driven) does."""
    sched = paper_protocol(planes_deg=(0.0,), load_planes_deg=(), sweep_time=2.0)
    t = np.arange(0.0, sched.times[-1] + 1e-9, 0.1)
    plain = simulate(P, Truth(), sched, dt=0.1, noise=0.0)
    gaps = {}
    for name, truth in [("constant", Truth(friction_force=0.5)), ("capstan", Truth(mu=0.05))]:
        sim = simulate(P, truth, sched, dt=0.1, noise=0.0)
        gap = []
        for frac in (0.1, 0.5):  # 9 and 45 degrees, on the way up and down
            up, down = np.argmin(np.abs(t - 2 * frac)), np.argmin(np.abs(t - 4 + 2 * frac))
            assert np.allclose(plain.L[up], plain.L[down])
            gap.append(np.linalg.norm(sim.tip[up] - sim.tip[down]))
        gaps[name] = gap
    assert min(gaps["constant"]) > 1e-4
    assert gaps["constant"][0] / gaps["constant"][1] > 2 * gaps["capstan"][0] / gaps["capstan"][1]


def test_lumped_friction_sticks_and_slips_on_the_cables_own_path():
    """Lumped friction (a force f on each cable's whole length): the generator's robot is the
    estimator's lumped law at the generator's own friction state (s = -φ/min(f, T)); the
    ways up and down differ; it follows the robot's own path, so a load raised and taken
    off again on a held command leaves the tip elsewhere (the cables stuck), which it does
    not without friction; a slack cable carries none."""
    f = 0.5
    sched = paper_protocol(planes_deg=(0.0,), load_planes_deg=(0.0,), sweep_time=2.0,
                           step_time=0.3, load_angles_deg=(60.0,))
    t = np.arange(0.0, sched.times[-1] + 1e-9, 0.1)
    bend, load = sched.at(t)
    L = np.array([cable_lengths(P, kinematic_angles(P, b[0], b[1])) for b in bend])
    robot, theta = TrueRobot(P, Truth(lumped_friction=f)), np.zeros(P.n_joints)
    lumped = Effects(cable_friction_force=f, cable_friction_law="lumped")
    slack = 0
    for k in range(len(t)):
        theta, T, _ = robot.step(theta, L[k], load[k])
        phi = robot._lumped(cable_lengths(P, theta), T)[0]
        assert np.all(np.abs(phi) <= np.minimum(f, T))  # a slack cable carries none
        slack += int((T == 0).any())
        if k % 9 == 4 and T.min() > 0:
            est = solve_equilibrium(P, L[k], load[k], effects=lumped, slide=-phi / np.minimum(f, T))
            assert np.abs(est.joint_angles - theta).max() < 1e-9
    assert slack  # cable 1 goes slack on the way to 90°
    runs = {name: simulate(P, truth, sched, dt=0.1, noise=0.0, tension_noise=0.0)
            for name, truth in [("plain", Truth()), ("lumped", Truth(lumped_friction=f))]}
    up, down = np.argmin(np.abs(t - 1.0)), np.argmin(np.abs(t - 3.0))
    gap = {k: np.linalg.norm(r.tip[up] - r.tip[down]) for k, r in runs.items()}
    assert gap["plain"] < 1e-6 < 2e-4 < gap["lumped"]
    # the hold at 60°: the first load level (20 g) as the load rises and as it falls again
    first_level = np.flatnonzero(np.linalg.norm(load, axis=1) > 0)
    rising, falling = first_level[1], first_level[-1]
    assert np.allclose(L[rising], L[falling]) and np.allclose(load[rising], load[falling])
    moved = {k: np.linalg.norm(r.tip[falling] - r.tip[rising]) for k, r in runs.items()}
    assert moved["plain"] < 1e-7 < 5e-5 < moved["lumped"]


def test_stiffening_cable_is_outside_the_library():
    """A stiffening cable raises its own tension only where it is stretched beyond the
    pretension state, by k·u²/u0, and leaves the others' spring laws alone."""
    sched = paper_protocol(planes_deg=(0.0, 90.0), load_planes_deg=(0.0,), sweep_time=2.0)
    plain = simulate(P, Truth(), sched, dt=0.2, noise=0.0, tension_noise=0.0)
    stiff = simulate(P, Truth(stiffening={1: 1e-4}), sched, dt=0.2, noise=0.0, tension_noise=0.0)
    dT = stiff.T[:, 1] - plain.T[:, 1]
    stretched = plain.T[:, 1] > P.pretension + 0.5
    relaxed = plain.T[:, 1] < P.pretension - 0.5
    assert dT[stretched].min() > 0.1 and np.abs(dT[relaxed]).max() < 0.05
    assert np.abs(stiff.tip - plain.tip).max() > 2e-4


def test_a_load_cell_off_shifts_only_its_recorded_tension():
    """A load cell whose zero drifted: cable 1's recorded tension is 1 N high, the physics
    (shape, other cables) untouched; a cable that does not exist is refused."""
    sched = paper_protocol(planes_deg=(0.0,), load_planes_deg=(0.0,), sweep_time=2.0)
    plain = simulate(P, Truth(), sched, dt=0.3, seed=4)
    off = simulate(P, truth_from_effects({"load_cell_offset": [1, 1.0]}), sched, dt=0.3, seed=4)
    assert np.allclose(off.T - plain.T, [0.0, 1.0, 0.0, 0.0], atol=1e-12)
    assert np.array_equal(off.tip, plain.tip) and np.array_equal(off.markers, plain.markers)
    with pytest.raises(ValueError, match="load cell 4"):
        simulate(P, truth_from_effects({"load_cell_offset": [4, 1.0]}), sched, dt=0.3)


def fitted(effects: dict, names: tuple[str, ...], dt: float = 0.15):
    """The diagnosis's fit of candidates `names` (with the registration) on a generated
    recording, all channels: the fit and the noise levels."""
    sim = simulate(P, truth_from_effects(effects), FIT_SCHEDULE, dt=dt, seed=2)
    data = Recording.of(sim)
    every = np.arange(len(data))
    slide0 = slide_directions(data.L)
    nominal = replay(P, (), np.zeros(0), data, every, slide0, False, True).channels
    slide = slide_directions(data.L, P, nominal.theta, nominal.tensions)
    noise = estimate_noise(data, nominal, True, True)
    held = heldout_blocks(strata(nominal.theta, data.F))
    idx = fit_subsample(len(data), 120)
    problem = FitProblem(P, data, idx, ~held[idx], slide, noise)
    fit = fit_effects(problem, names, theta_start=nominal.theta[idx])
    return fit, noise


FIT_SCHEDULE = paper_protocol(sweep_time=3.0, step_time=0.4)


@pytest.mark.integration  # a whole fit (or the CLI) end to end
def test_fit_recovers_cable_offsets_with_the_common_mode_in_the_pretension():
    offset = np.array([2.5e-4, 0.0, 0.0, 0.0])
    fit, noise = fitted({"cable_offset": offset.tolist()}, ("cable_offset", "pretension"))
    got = values_of(fit.names, fit.values, "cable_offset")
    zero_mean = offset - offset.mean()
    par = CANDIDATES["cable_offset"].parameters(got, np.zeros(3))
    assert np.linalg.norm(np.asarray(par["cable_offset"]) - zero_mean) <= 0.2 * np.linalg.norm(zero_mean)
    pretension = values_of(fit.names, fit.values, "pretension")[0]
    assert abs((P.pretension - pretension) - P.k * offset.mean()) <= 0.2 * P.k * offset.mean()
    assert fit.heldout_tip_error <= 2 * noise.tip_floor


@pytest.mark.integration  # a whole fit (or the CLI) end to end
def test_fit_recovers_a_single_stiff_joint_per_joint():
    fit, noise = fitted({"stiff_joint": [4, 0.05]}, ("joint_stiffness_per_joint",))
    kappa = fit.values
    assert abs(kappa[3] - 0.05) <= 0.2 * 0.05
    assert np.abs(np.delete(kappa, 3)).max() <= 0.2 * 0.05
    assert fit.heldout_tip_error <= 2 * noise.tip_floor


@pytest.mark.integration  # a whole fit (or the CLI) end to end
def test_fit_recovers_constant_friction_from_stick_slip_holes():
    fit, noise = fitted({"friction_force": 0.5}, ("cable_friction_constant",))
    assert abs(fit.values[0] - 0.5) <= 0.2 * 0.5
    assert fit.heldout_tip_error <= 2 * noise.tip_floor
