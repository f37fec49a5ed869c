"""The estimator service over real Zenoh on loopback, as a child process: every test on
both step QP solvers (`hrm serve --qp structured` and `--qp osqp`)."""

from __future__ import annotations

import math
import queue
import signal
import time

import msgpack
import numpy as np
import pytest

from service.node import QP_SOLVERS
from solver.cables import cable_lengths
from solver.effects import Effects
from solver.kinematics import kinematic_angles
from solver.model_file import model_toml
from solver.params import RobotParams
from solver.sqp import Estimator, solve_equilibrium

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
SPEC_FIELDS = {"input_seq", "input_t", "joint_angles", "tip_position", "tip_quaternion",
               "markers", "tensions", "moment_residual", "iterations", "solve_time",
               "status", "model"}


@pytest.fixture(params=["structured", "osqp"])
def qp(request) -> str:
    return request.param


@pytest.fixture
def service_factory(service_factory, qp):
    """conftest's factory, every service on the `qp` step solver."""
    return lambda *extra, **kw: service_factory("--qp", qp, *extra, **kw)


def command(bx_deg: float, by_deg: float = 0.0) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, math.radians(bx_deg), math.radians(by_deg)))


def command_tip_straight() -> np.ndarray:
    return np.array([0.0, 0.0, P.straight_tip_z])


def drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def test_serve_runs_a_fitted_model_file(service_factory, client_factory, tmp_path) -> None:
    """`hrm serve --model FITTED.toml` (what `hrm diagnose --model-out` writes) runs its effects."""
    effects = Effects(joint_stiffness=0.02, force_bias=(0.0, 0.1, 0.0))
    path = tmp_path / "fitted.toml"
    path.write_text(model_toml(P, effects, "fitted by a test"))
    service_factory("--model", str(path))
    c = client_factory()
    c.wait_ready()
    F = np.array([0.0, 0.3, 0.0])
    c.send_force(F)
    time.sleep(0.05)
    L = command(60.0)
    for _ in range(25):
        c.send_lengths(L)
        shape = c.next_shape()
    assert shape["model"] == "nominal+force_bias+joint_stiffness"
    ref = solve_equilibrium(P, L, F, effects=effects)  # F as read; the model removes the bias
    nominal = solve_equilibrium(P, L, F)
    np.testing.assert_allclose(shape["joint_angles"], ref.joint_angles, atol=1e-5)
    assert np.abs(ref.joint_angles - nominal.joint_angles).max() > 1e-3  # the effects matter


def test_estimates_match_the_converged_model(service_factory, client_factory) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    F = np.array([0.0, 0.3, 0.0])
    fseq = c.send_force(F)
    time.sleep(0.05)
    L = command(45.0, 20.0)
    for _ in range(25):  # the warm-started tracker converges on a held command
        seq = c.send_lengths(L)
        shape = c.next_shape()
        assert shape["input_seq"] == {"cable_lengths": seq, "tip_force": fseq}
    assert SPEC_FIELDS <= set(shape)
    ref = solve_equilibrium(P, L, F)
    # a tick stops at |M| < 1e-6 N·m, which leaves ~1e-6 rad of angle error
    np.testing.assert_allclose(shape["joint_angles"], ref.joint_angles, atol=1e-5)
    np.testing.assert_allclose(shape["tip_position"], ref.tip, atol=2e-7)
    np.testing.assert_allclose(shape["tensions"], ref.tensions, atol=1e-2)
    np.testing.assert_allclose(shape["markers"], ref.markers, atol=2e-7)
    assert np.linalg.norm(np.subtract(shape["tip_position"], command_tip_straight())) > 5e-3
    np.testing.assert_allclose(np.linalg.norm(shape["tip_quaternion"]), 1.0)
    assert shape["status"] == "ok" and shape["moment_residual"] < 1e-6
    assert shape["model"] == "nominal" and shape["solve_time"] > 0
    assert shape["input_t"] >= shape["t"] - 1.0


def test_status_queryable_and_liveliness(service_factory, client_factory, qp) -> None:
    service_factory("--iterations", "3")
    c = client_factory()
    st = c.wait_ready()
    assert c.alive()
    assert st["config"]["max_iterations"] == 3 and st["model"] == "nominal"
    assert st["config"]["qp"] == qp and st["config"]["realtime"] is None
    assert st["params"] == P.to_dict()
    for k in range(5):
        c.send_lengths(command(10.0 * k))
        c.next_shape()
    c.put_raw(c.keys.cable_lengths, b"not msgpack")
    c.next_error()
    st = c.status()
    counters = st["counters"]
    assert counters["received"] == 6 and counters["estimated"] == 5
    assert counters["rejected"] == 1 and counters["dropped"] == 0
    assert st["latency"]["count"] == 5 and 0 < st["latency"]["p50"] <= st["latency"]["max"]
    assert 0 < st["solve_time"]["p50"] < 0.1


def test_every_kind_of_bad_input_is_rejected_and_the_service_goes_on(
    service_factory, client_factory
) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    key = c.keys.cable_lengths
    good = command(20.0).tolist()
    t = time.time()
    c.send_force([0.0, 0.0, 0.1])
    time.sleep(0.05)
    first = c.send_lengths(good)
    assert c.next_shape()["input_seq"]["cable_lengths"] == first
    # (payload builder taking the next seq, expected error words)
    cases = [
        (lambda s: msgpack.packb([1.0, 2.0, 3.0]), "must be a msgpack map"),
        (lambda s: b"\xc1\xc1", "not msgpack"),
        (lambda s: msgpack.packb({"t": t, "seq": s}), "missing field(s) lengths"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": good, "x": 1}), "unknown field"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": "0.1"}), "must be an array"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": good[:3]}), "4 entries"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": [math.nan, *good[1:]]}), "finite"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": [math.inf, *good[1:]]}), "finite"),
        (lambda s: msgpack.packb({"t": "x", "seq": s, "lengths": good}), "t must be"),
        (lambda s: msgpack.packb({"t": t, "seq": s, "lengths": (command(0) - 2e-3).tolist()}),
         "rated"),
        (lambda s: msgpack.packb({"t": t, "seq": first, "lengths": good}), "does not increase"),
    ]
    seq = first + 1
    for build, words in cases:
        c.put_raw(key, build(seq))
        err = c.next_error()
        assert words in err["error"], (words, err)
        assert err["key"] == key
        if words not in ("not msgpack", "must be a msgpack map"):
            assert err["seq"] == (first if words == "does not increase" else seq)
        seq += 1
        ok = c.send_lengths(good, seq=seq)
        shape = c.next_shape()
        assert shape["input_seq"]["cable_lengths"] == ok and shape["status"] == "ok"
        seq += 1
    # a bad tip force is rejected and the previous force is kept
    fseq = c.send_force([0.0, 0.0, 0.2])
    time.sleep(0.05)
    c.send_force([0.0, math.nan, 0.0])
    assert "finite" in c.next_error()["error"]
    c.send_force([0.0, 0.0, 0.0], frame="world")
    assert c.next_error()["key"] == c.keys.tip_force
    c.send_lengths(good, seq=seq)
    assert c.next_shape()["input_seq"]["tip_force"] == fseq
    assert drain(c.errors) == []
    st = c.status()["counters"]
    assert st["rejected_by_key"] == {"cable_lengths": len(cases), "tip_force": 2, "markers": 0}


def test_rated_tension_rejection_keeps_the_state(service_factory, client_factory) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    L = command(60.0)
    for _ in range(10):
        c.send_lengths(L)
        before = c.next_shape()
    c.send_lengths(command(0.0) - 3e-3)
    assert "rated" in c.next_error()["error"]
    c.send_lengths(L)
    after = c.next_shape()
    np.testing.assert_allclose(after["joint_angles"], before["joint_angles"], atol=1e-9)
    assert after["iterations"] == 1  # still converged: the warm start was restored (one Newton step)


def test_a_rejected_command_leaves_the_next_estimates_as_without_it(
        service_factory, client_factory, qp, tmp_path) -> None:
    """With friction (per-hole slides, a friction-free tick beside the estimate) a command
    rejected for the rated tension in the middle of a reversing sweep changes nothing: every
    later shape is bit-identical to an estimator's that never saw it (slides, trust radius,
    predictor and the QP's warm start restored, not only the angles)."""
    effects = Effects(cable_friction=0.1)
    path = tmp_path / "friction.toml"
    path.write_text(model_toml(P, effects, "capstan friction"))
    service_factory("--model", str(path))
    c = client_factory()
    c.wait_ready()
    sweep = [command(60.0 * math.sin(math.pi * k / 12), 15.0) for k in range(30)]
    reference = Estimator(P, effects, step=QP_SOLVERS[qp])
    for k, L in enumerate(sweep):
        if k == 10:
            c.send_lengths(command(0.0) - 3e-3)
            assert "rated" in c.next_error()["error"]
        c.send_lengths(L)
        shape = c.next_shape()
        ref = reference.update(L)
        assert shape["joint_angles"] == ref.joint_angles.tolist(), k
        assert shape["iterations"] == ref.iterations and shape["tensions"] == ref.tensions.tolist()


def test_conflation_keeps_the_newest_input_and_counts_drops(
    service_factory, client_factory
) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    n = 300
    for k in range(n):
        c.send_lengths(command(90.0 * k / n))
    deadline = time.monotonic() + 10
    seqs: list[int] = []
    while time.monotonic() < deadline and (not seqs or seqs[-1] != n - 1):
        seqs.append(c.next_shape()["input_seq"]["cable_lengths"])
    assert seqs[-1] == n - 1
    assert seqs == sorted(set(seqs))  # each input at most once, in order
    time.sleep(0.1)
    counters = c.status()["counters"]
    assert counters["received"] == n
    assert counters["estimated"] + counters["dropped"] == n
    assert counters["estimated"] == len(seqs)


def test_restart_loses_nothing_sent_after_the_service_is_back(
    service_factory, client_factory
) -> None:
    svc = service_factory()
    c = client_factory()
    c.wait_ready()
    c.send_lengths(command(10.0))
    c.next_shape()
    svc.proc.send_signal(signal.SIGKILL)
    svc.proc.wait(5)
    deadline = time.monotonic() + 5  # the token's withdrawal reaches the client asynchronously
    while c.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not c.alive()
    service_factory()
    c.wait_ready()
    deadline = time.monotonic() + 10
    while not c.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    drain(c.shapes)
    sent = []
    for k in range(40):
        sent.append(c.send_lengths(command(k)))
        time.sleep(0.01)
    got = []
    for _ in sent:
        got.append(c.next_shape()["input_seq"]["cable_lengths"])
    assert got == sent


def test_sigterm_shuts_down_cleanly(service_factory, client_factory) -> None:
    svc = service_factory()
    c = client_factory()
    c.wait_ready()
    assert c.alive()
    assert svc.stop() == 0
    assert not c.alive()
    assert "stopped after" in svc.output()


def test_serve_runs_the_long_robot_example(service_factory, client_factory) -> None:
    """`hrm serve --robot-toml examples/long.toml`: 200 joints over Zenoh, estimates of n = 200
    in every shape message that match the converged model, and its 200-point measurements
    taken by the live health (not timed; `hrm bench latency --robot-toml` times it)."""
    from pathlib import Path

    from service import schema
    from solver.model_file import load_model

    path = Path(__file__).resolve().parents[1] / "examples" / "long.toml"
    p = load_model(path)[0]
    assert p.n_joints == 200
    service_factory("--robot-toml", str(path))
    c = client_factory()
    assert c.wait_ready()["params"]["n_joints"] == 200
    L = cable_lengths(p, kinematic_angles(p, math.radians(60.0), math.radians(20.0)))
    for _ in range(25):  # the warm-started tracker converges on a held command
        seq = c.send_lengths(L)
        shape = c.next_shape()
        assert shape["input_seq"]["cable_lengths"] == seq
    assert len(shape["joint_angles"]) == 200 and np.shape(shape["markers"]) == (200, 3)
    assert shape["status"] == "ok"
    ref = solve_equilibrium(p, L, np.zeros(3))
    np.testing.assert_allclose(shape["joint_angles"], ref.joint_angles, atol=1e-5)
    np.testing.assert_allclose(shape["tip_position"], ref.tip, atol=1e-5)
    for k in range(5):  # what a tracker sees: the tip and the 200 markers
        c.put_raw(c.keys.markers, schema.encode_markers(time.time(), k, ref.tip, ref.markers))
    deadline = time.monotonic() + 5.0
    while (st := c.status())["counters"]["received_by_key"]["markers"] < 5:
        assert time.monotonic() < deadline, st["counters"]
        time.sleep(0.05)
    assert st["counters"]["rejected_by_key"]["markers"] == 0
    assert [e for e in drain(c.errors) if e["key"] == c.keys.markers] == []


def test_bad_and_missing_measurements_are_reported(service_factory, client_factory) -> None:
    """sensor/markers comes through a ring: a bad measurement still gets its error (and
    changes nothing), and a gap in its seq is counted as missed."""
    from service import schema

    service_factory()
    c = client_factory()
    c.wait_ready()
    tip = command_tip_straight()
    c.put_raw(c.keys.markers, schema.encode_markers(time.time(), 0, tip))
    c.put_raw(c.keys.markers, msgpack.packb({"t": time.time(), "seq": 1, "tip": [0.0, 0.0]}))
    c.put_raw(c.keys.markers, schema.encode_markers(time.time(), 5, tip))
    err = c.next_error()
    assert err["key"] == c.keys.markers and err["seq"] == 1 and "3 entries" in err["error"]
    deadline = time.monotonic() + 5.0
    while (st := c.status())["counters"]["received_by_key"]["markers"] < 3:
        assert time.monotonic() < deadline, st["counters"]
        time.sleep(0.05)
    counters = st["counters"]
    assert counters["rejected_by_key"]["markers"] == 1
    assert counters["markers_missed"] == 4  # seqs 1 (rejected) to 4 never accepted
