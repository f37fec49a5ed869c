"""The recording generator: protocol, hidden effects, SPEC §6 files, and the CLI round trip."""

from __future__ import annotations

import argparse
import json

import numpy as np
from rrd import read_entities

from clients import diagnose as diagnose_cli
from clients import generate as generate_cli
from clients.recording import read_recording
from solver import solve_equilibrium
from solver.generate import Truth, paper_protocol, simulate
from solver.model_file import load_model
from solver.params import RobotParams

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
