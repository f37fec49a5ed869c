"""The service against careless or hostile inputs (issue 17 items 4-8, 11), as a user would
reproduce them against `hrm serve`: bad model files on SIGHUP and reload, loads beyond the
cable rating, clocks that lie, oversized payloads, seqs far ahead."""

from __future__ import annotations

import math
import queue
import signal
import time
from pathlib import Path

import msgpack
import numpy as np

from clients.health import query
from clients.sim import RobotPublisher
from service import schema
from service.inputs import MAX_ERROR_CHARS
from solver.cables import cable_lengths
from solver.kinematics import forward_kinematics, kinematic_angles
from solver.params import RobotParams
from tests.conftest import publish_paired
from tests.test_service_node import drain

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
#: seconds a service may take to answer its first status query on the loaded machine
START = 60.0


def command(bx_deg: float, by_deg: float = 0.0) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, math.radians(bx_deg), math.radians(by_deg)))


def errors_containing(c, text: str, timeout: float = 10.0) -> dict:
    """The first message on `errors` whose text holds `text` (others skipped)."""
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        try:
            err = c.next_error(timeout=max(deadline - time.monotonic(), 0.01))
        except Exception:
            break
        if text in err["error"]:
            return err
        seen.append(err["error"][:200])
    raise AssertionError(f"no error with {text!r} on errors; seen {seen}")


def status_once(c, done, timeout: float = 10.0) -> dict:
    """The service's status once `done(status)` holds (or at the deadline): its statistics
    and counters are updated after the estimate is published, and a conflated command is
    validated between ticks, so a status read at once may not count the last input yet."""
    deadline = time.monotonic() + timeout
    while not done(st := c.status()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return st


def estimates_of(c, L: np.ndarray, n: int = 3) -> list[dict]:
    """Send command L n times and return the n estimates."""
    out = []
    for _ in range(n):
        seq = c.send_lengths(L)
        shape = c.next_shape(timeout=10.0)
        assert shape["input_seq"]["cable_lengths"] == seq
        out.append(shape)
    return out


# -- item 5: reload is all or nothing ------------------------------------------------------
def test_sighup_with_a_bad_model_file_keeps_the_service_and_its_model(
        service_factory, client_factory, tmp_path: Path) -> None:
    """SIGHUP re-reads --model; a file that became `effects = 5`, or a geometry that cannot
    estimate (all cables at one angle), is refused: the process lives, says why on
    `errors` (file and line) and goes on estimating with the old model."""
    model = tmp_path / "robot.toml"
    model.write_text("n_joints = 10\n")
    svc = service_factory("--model", str(model))
    c = client_factory()
    c.wait_ready(START)
    L = command(40.0)
    before = estimates_of(c, L)[-1]
    for bad, says in (("effects = 5\n", "effects"),
                      ("cable_angles = [0.0, 0.0, 0.0, 0.0]\n", "line 1")):
        model.write_text(bad)
        drain(c.errors)
        svc.proc.send_signal(signal.SIGHUP)
        err = errors_containing(c, "reload failed")
        assert str(model) in err["error"] and says in err["error"], err
        assert err["error"].endswith("is kept") and err["key"] == c.keys.reload
        assert svc.proc.poll() is None
        after = estimates_of(c, L)[-1]
        assert after["model"] == before["model"] == "nominal"
        np.testing.assert_allclose(after["joint_angles"], before["joint_angles"], atol=1e-9)
    st = c.status()
    assert st["reloads"] == 0 and st["model_path"] == str(model)


def test_reload_of_a_model_that_cannot_hold_the_current_load_is_refused(
        service_factory, client_factory, tmp_path: Path) -> None:
    """A model that parses but whose equilibrium at the current inputs needs more than its
    own rated tension is test-solved and refused; the reply and `errors` say why, the
    old model stays; a model that can hold the load is then swapped in."""
    models = tmp_path / "models"
    models.mkdir()
    (models / "weak.toml").write_text("cable_rated_tension = 12.0\n")
    (models / "fine.toml").write_text("cable_rated_tension = 60.0\n")
    service_factory("--model-dir", str(models))
    c = client_factory()
    c.wait_ready(START)
    c.send_force([0.0, 1.0, 0.0])
    time.sleep(0.1)
    L = command(30.0)
    shape = estimates_of(c, L)[-1]
    assert max(shape["tensions"]) > 12.0  # the weak model's rating is below the load
    drain(c.errors)
    rel = query(c.session, c.keys.reload, {"model": "weak"}, 30.0)
    assert not rel["ok"] and "weak.toml" in rel["error"] and "rated" in rel["error"], rel
    assert "not swapped in" in rel["error"]
    assert "weak.toml" in errors_containing(c, "reload failed")["error"]
    st = c.status()
    assert st["reloads"] == 0 and st["params"]["cable_rated_tension"] == P.cable_rated_tension
    estimates_of(c, L)
    rel = query(c.session, c.keys.reload, {"model": "fine"}, 30.0)
    assert rel["ok"] and rel["reloads"] == 1, rel
    assert c.status()["params"]["cable_rated_tension"] == 60.0


# -- item 7: the rated tension for every load ----------------------------------------------
def test_loads_beyond_the_rating_are_rejected_whatever_the_tick_status(
        service_factory, client_factory) -> None:
    """1e6 N of compression and a 1e300 N side load are rejected on `errors` (the tick
    status does not matter); the next good command is estimated as before."""
    service_factory()
    c = client_factory()
    c.wait_ready(START)
    L = command(50.0)
    before = estimates_of(c, L, 10)[-1]
    for F in ([0.0, 0.0, -1e6], [1e300, 0.0, 0.0]):
        drain(c.errors)
        drain(c.shapes)
        c.send_force(F)
        time.sleep(0.1)
        seq = c.send_lengths(L)
        err = errors_containing(c, "rejected, state kept")
        assert err["seq"] == seq and err["key"] == c.keys.cable_lengths
        assert drain(c.shapes) == []  # nothing published for it
    c.send_force([0.0, 0.0, 0.0])
    time.sleep(0.1)
    after = estimates_of(c, L, 10)[-1]
    assert after["status"] == "ok"
    np.testing.assert_allclose(after["joint_angles"], before["joint_angles"], atol=1e-6)
    assert max(after["tensions"]) <= P.cable_rated_tension


# -- item 4: clocks --------------------------------------------------------------------------
def test_a_measurement_an_hour_ahead_no_longer_disables_captures(
        service_factory, client_factory, tmp_path: Path) -> None:
    """A measurement stamped an hour ahead is rejected on `errors` and never reaches the
    capture ring: a capture afterwards holds the measurements sent since."""
    svc = service_factory("--capture-dir", str(tmp_path / "captures"))
    c = client_factory()
    c.wait_ready(START)
    pub = RobotPublisher(c.session, c.keys.robot)
    L0 = np.full(4, P.cable_length)
    tip = forward_kinematics(P, np.zeros(P.n_joints)).tip
    pub.markers(tip, None, t=time.time() + 3600.0)
    err = errors_containing(c, "ahead of the service's clock")
    assert err["key"] == c.keys.markers
    publish_paired(pub, L0, tip, 40)
    deadline = time.monotonic() + 20
    while c.status()["health"]["samples"] < 20:
        assert time.monotonic() < deadline, c.status()["health"]
        time.sleep(0.2)
    rep = query(c.session, c.keys.capture, {"seconds": 30}, 20)
    assert rep["ok"] and rep["rows"] >= 20, rep
    assert svc.proc.poll() is None
    pub.undeclare()


def test_sender_clocks_that_lie_do_not_set_the_statistics(service_factory, client_factory) -> None:
    """A command stamped at t = 1e308 is rejected (ahead); one stamped in 1970 is estimated,
    its latency taken from its receipt (counted as clock_behind): the latency statistics
    stay those of the machine."""
    service_factory()
    c = client_factory()
    c.wait_ready(START)
    L = command(20.0)
    estimates_of(c, L, 5)
    c.put_raw(c.keys.cable_lengths, schema.encode_cable_lengths(1e308, 100, L))
    assert errors_containing(c, "ahead of the service's clock")["seq"] == 100
    c.put_raw(c.keys.cable_lengths, schema.encode_cable_lengths(1.0, 101, L))
    assert c.next_shape(timeout=10.0)["input_seq"]["cable_lengths"] == 101
    st = status_once(c, lambda st: st["latency"]["count"] >= 6)
    assert st["latency"]["count"] == 6 and st["latency"]["max"] < 5.0, st["latency"]
    assert st["counters"]["clock_behind"] == 1
    assert st["counters"]["rejected_by_key"]["cable_lengths"] == 1


# -- items 6 and 11: memory bounded in bytes, short error messages ---------------------------
def rss_mib(pid: int) -> float:
    """Resident memory of process `pid` (MiB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_oversized_payloads_are_dropped_undecoded_and_memory_stays_bounded(
        service_factory, client_factory) -> None:
    """Two bursts of 150 payloads of 4 MB on every input are counted as oversized and said
    on `errors` in a short message; the service's resident memory does not grow by the
    bursts' size (600 MB each), nor ratchet up from one burst to the next; estimation goes on."""
    svc = service_factory()
    c = client_factory()
    c.wait_ready(START)
    L = command(10.0)
    estimates_of(c, L, 5)
    blob = b"\x00" * (4 << 20)
    keys = (c.keys.cable_lengths, c.keys.tip_force, c.keys.markers)
    rss = [rss_mib(svc.proc.pid)]
    for _ in range(2):
        for k in range(150):
            c.put_raw(keys[k % 3], blob)
        # every payload that arrived is counted; Zenoh itself may drop a few sent under load
        seen, still = -1, 0
        while still < 10:
            n = sum(c.status()["counters"]["oversized_by_key"].values())
            still, seen = (still + 1, n) if n == seen else (0, n)
            time.sleep(0.3)
        rss.append(rss_mib(svc.proc.pid))
    print(f"\nRSS (MiB) before, after burst 1, after burst 2: {[round(r) for r in rss]}; "
          f"{seen} of 300 payloads arrived and were dropped undecoded")
    assert seen >= 0.9 * 300
    assert rss[1] - rss[0] < 300 and rss[2] - rss[1] < 100, rss
    time.sleep(0.5)  # the last errors in flight
    errs = drain(c.errors)
    assert sum("dropped undecoded" in e["error"] for e in errs) == seen
    assert all(len(e["error"]) < 300 for e in errs), [e["error"][:100] for e in errs]
    assert estimates_of(c, L, 3)[-1]["status"] == "ok"
    assert svc.proc.poll() is None


def test_a_2_mb_bad_payload_gives_a_short_error(service_factory, client_factory) -> None:
    """Under a size limit raised to let it through, a 2 MB command of strings is rejected
    with a message of a few hundred characters, not one quoting the whole input."""
    service_factory("--max-payload", str(4 << 20))
    c = client_factory()
    c.wait_ready(START)
    estimates_of(c, command(0.0), 2)
    c.put_raw(c.keys.cable_lengths, msgpack.packb(
        {"t": time.time(), "seq": 100, "lengths": ["x" * 500_000] * 4}))  # quoted in the error
    err = errors_containing(c, "lengths must hold only numbers")
    assert len(err["error"]) <= MAX_ERROR_CHARS + 60, len(err["error"])
    assert "characters, cut" in err["error"]


# -- item 8: seq far ahead ------------------------------------------------------------------
def test_seq_far_ahead_beside_a_good_publisher_locks_nothing_out(
        service_factory, client_factory) -> None:
    """A peer sending seq = 2**64-1 once every five commands (20/s beside 100/s) costs the
    real publisher nothing: at least 95 % of its commands are estimated (in fact all).  The
    seq timeout is long: a key quiet for it takes any seq (a restarted publisher), and on a
    loaded machine the publisher, which waits for each estimate, once paused past 1 s."""
    service_factory("--seq-timeout", "60")
    c = client_factory()
    bad = client_factory()
    c.wait_ready(START)
    bad.wait_ready(START)  # its session knows the service's subscriber: its first put arrives
    L = command(15.0)
    estimates_of(c, L, 1)  # the real stream runs before the first stray seq (else it starts one)
    good = estimated = 0
    for k in range(200):
        if k % 5 == 0:
            bad.put_raw(bad.keys.cable_lengths, schema.encode_cable_lengths(time.time(), 2**64 - 1, L))
        seq = c.send_lengths(L)
        good += 1
        try:
            while c.next_shape(timeout=5.0)["input_seq"]["cable_lengths"] != seq:
                pass
            estimated += 1
        except queue.Empty:
            pass
    print(f"\n{estimated} of {good} good commands estimated beside 40 with seq 2**64-1")
    assert estimated >= 0.95 * good
    st = status_once(c, lambda st: st["counters"]["rejected_by_key"]["cable_lengths"] >= 40)
    assert st["counters"]["rejected_by_key"]["cable_lengths"] == 40, st["counters"]
