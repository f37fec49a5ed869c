"""The `hrm` clients: trajectories, the CLI, and record + replay against the live service."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clients.cli import build_parser
from clients.recording import read_recording, write_recording
from clients.sim import LOAD_GRAMS, RobotPublisher, trajectory
from clients.trajectories import command_at
from solver.params import RobotParams
from tests.conftest import free_port

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()


@pytest.mark.parametrize("name", ["pan", "tilt", "diagonal"])
def test_sweeps_go_to_90_degrees_and_back(name: str) -> None:
    tr = trajectory(name, 200.0)
    total = np.degrees(np.linalg.norm(tr.bend, axis=1))
    assert total[0] == pytest.approx(0.0) and total.max() == pytest.approx(90.0, abs=0.1)
    assert total[-1] < 1.0
    plane = {"pan": 0.0, "tilt": 90.0, "diagonal": 45.0}[name]
    k = int(np.argmax(total))
    assert np.degrees(np.arctan2(tr.bend[k, 1], tr.bend[k, 0])) == pytest.approx(plane)


def test_circle_turns_the_bending_direction_once() -> None:
    tr = trajectory("circle", 200.0)
    phi = np.unwrap(np.arctan2(tr.bend[60:, 1], tr.bend[60:, 0]))
    assert phi[-1] - phi[0] == pytest.approx(2 * np.pi, abs=0.1)


def test_load_steps_cover_the_paper_grid() -> None:
    tr = trajectory("loads", 100.0)
    grams = np.round(-tr.F[:, 1] / 9.81 * 1e3, 6)
    pairs = {(round(float(np.degrees(b))), g) for b, g in zip(tr.bend[:, 0], grams, strict=True)}
    assert pairs == {(a, g) for a in (0, 30, 60, 90) for g in LOAD_GRAMS}


def test_every_subcommand_explains_itself() -> None:
    parser = build_parser()
    for cmd in (["serve"], ["sim"], ["replay"], ["record"], ["demo"], ["bench", "latency"]):
        out = subprocess.run([sys.executable, "-m", "clients.cli", *cmd, "--help"],
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and "usage: hrm" in out.stdout and len(out.stdout) > 300
    assert parser.parse_args(["sim", "circle", "--rate", "50"]).rate == 50.0


def test_record_then_replay_through_the_service(service_factory, client_factory, endpoint,
                                                tmp_path: Path) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    # a small recording with measured markers, replayed fast while `hrm record` listens
    n = 30
    tr = trajectory("pan", 30.0, 1.0)
    src = write_recording(tmp_path / "src.csv", tr.t, tr.commands(P), tr.F,
                          np.tile([0.0, 0.0, 0.06], (n, 1)), markers=np.zeros((n, 10, 3)))
    out = tmp_path / "rec.csv"
    rec = subprocess.Popen([sys.executable, "-m", "clients.cli", "record", str(out),
                            "--robot", "test", "--connect", endpoint],
                           stdout=subprocess.PIPE, text=True)
    # start replaying only once the recorder says it listens (a loaded machine imports slowly)
    assert "recording" in rec.stdout.readline()
    time.sleep(0.5)  # and its subscriptions have reached the other peers
    rep = subprocess.run([sys.executable, "-m", "clients.cli", "replay", str(src), "--robot",
                          "test", "--connect", endpoint, "--rate", "100"],
                         capture_output=True, text=True, timeout=30)
    assert rep.returncode == 0, rep.stderr
    time.sleep(0.5)  # the last estimates
    rec.send_signal(signal.SIGINT)  # stops the recorder, which then writes the file
    assert rec.wait(30) == 0
    r = read_recording(out)
    assert len(r) == n
    np.testing.assert_allclose(r.L, tr.commands(P), atol=0)
    np.testing.assert_allclose(r.tip, np.tile([0.0, 0.0, 0.06], (n, 1)))  # measured ones
    assert r.markers is not None and r.markers.shape == (n, 10, 3)
    assert np.all(r.extra["tip_measured"] == 1.0)
    est = np.column_stack([r.extra[f"est_tip_{a}"] for a in "xyz"])
    # rows whose command was conflated away (or estimated before the recorder's subscription
    # reached the service) carry NaN; on a loaded machine a few may
    have = np.isfinite(est).all(axis=1)
    assert have.sum() >= n // 2 and est[have, 1].min() < -0.01  # the estimates bent in -y
    assert np.all(r.extra["est_latency"][have] > 0)


def test_sim_publishes_its_trajectory(service_factory, client_factory, endpoint) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    out = subprocess.run([sys.executable, "-m", "clients.cli", "sim", "tilt", "--rate", "200",
                          "--duration", "0.5", "--robot", "test", "--connect", endpoint],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    time.sleep(0.2)
    st = c.status()["counters"]
    assert st["received_by_key"]["cable_lengths"] == 100 and st["rejected"] == 0
    assert st["estimated"] + st["dropped"] == 100


def test_publisher_sends_only_force_changes(client_factory) -> None:
    c = client_factory()
    pub = RobotPublisher(c.session, "test")
    for f in ([0, 0, 0], [0, 0, 0], [0, 0, 1]):
        pub.force(np.array(f, dtype=float))
    assert pub.seq["tip_force"] == 2


def test_status_lists_the_live_estimator(service_factory, client_factory, endpoint) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    c.send_lengths(command_at(P, 0.3, 0.0))
    c.next_shape()
    out = subprocess.run([sys.executable, "-m", "clients.cli", "status", "--connect", endpoint],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("test"))
    assert "active" in line and "nominal" in line and "estimated 1," in line
    none = subprocess.run([sys.executable, "-m", "clients.cli", "status", "nobody", "--connect",
                           endpoint, "--timeout", "0.5"], capture_output=True, text=True, timeout=30)
    assert none.returncode == 1 and "no estimator answered" in none.stdout


def test_bench_latency_measures_the_service_and_splits_its_legs(tmp_path: Path) -> None:
    """A short `hrm bench latency` run: every command is estimated or counted, the legs come
    from the messages' own timestamps and add up to no more than the end-to-end latency."""
    out = tmp_path / "bench.json"
    run = subprocess.run(
        [sys.executable, "-m", "clients.cli", "bench", "latency", "--rates", "200",
         "--duration", "0.5", "--pings", "50", "--port", str(free_port()), "--json", str(out)],
        capture_output=True, text=True, timeout=90)
    assert run.returncode == 0, run.stderr
    assert "legs of the latency" in run.stdout
    res = json.loads(out.read_text())
    (row,) = res["rates"]
    assert row["sent"] == 100 and row["estimated"] + row["dropped"] + row["lost"] == row["sent"]
    assert row["estimated"] >= 90
    assert 0 < res["ping"]["p50"] < row["p50"]
    legs = row["legs"]
    assert all(legs[k]["p50"] > 0 for k in ("out", "solve", "back"))
    # the legs are parts of one path: their medians cannot add up to more than the whole's p90
    assert sum(legs[k]["p50"] for k in ("out", "solve", "back")) < row["p90"]


def test_bench_latency_drives_the_long_robot_with_a_tracker(tmp_path: Path) -> None:
    """`hrm bench latency --robot-toml examples/long.toml --measure`: the service runs the
    200-joint robot, the client sends that robot's commands and 200-marker measurements,
    and the live health judges them (not timed)."""
    out = tmp_path / "bench.json"
    run = subprocess.run(
        [sys.executable, "-m", "clients.cli", "bench", "latency", "--rates", "200",
         "--duration", "0.5", "--pings", "50", "--port", str(free_port()), "--json", str(out),
         "--robot-toml", "examples/long.toml", "--measure"],
        capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stderr
    assert "200 joints" in run.stdout and "p99 ×" in run.stdout
    (row,) = json.loads(out.read_text())["rates"]
    assert row["estimated"] >= 90
    assert row["health"]["samples"] > 0
