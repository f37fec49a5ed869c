"""The service against careless or hostile inputs (issue 17 items 4-8, 11), as a user would
reproduce them against `hrm serve`: bad model files on SIGHUP and reload, loads beyond the
cable rating, clocks that lie, oversized payloads, seqs far ahead."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np

from clients.health import query
from solver.cables import cable_lengths
from solver.kinematics import kinematic_angles
from solver.params import RobotParams
from tests.test_service_node import drain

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
