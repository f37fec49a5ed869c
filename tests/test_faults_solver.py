"""Solver faults: joint limits, slack cables, near-buckling loads, 90° jumps, absurd magnitudes.

For every fault the estimate holds no NaN or inf, the status is honest (`ok` only when
max |M| <= TICK_TOLERANCE, never `ok` above it), the angles respect the joint limits, and
the next reasonable input recovers: `ok` within RECOVERY_TICKS ticks and equal to the
converged equilibrium.  The same inputs through the live service: every one gets a
finite, honest estimate or (beyond the rated tension) a message on `errors`.
"""

from __future__ import annotations

import math
import queue
import time

import numpy as np
import pytest

from solver.cables import cable_lengths
from solver.sqp import TICK_TOLERANCE, Estimate, Estimator, solve_equilibrium
from tests.conftest import Client
from tests.test_service_node import P, command

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

L0 = cable_lengths(P, np.zeros(P.n_joints))
LIMIT_BEND_DEG = math.degrees(P.joint_limit * P.n_joints / 2)  # every joint on its stop
NONE = np.zeros(3)
#: ticks (at the service's default 2 iterations) to be back to `ok` after any fault below
RECOVERY_TICKS = 6
#: ticks the fault input is held (the first ones show the transient, the last the settled state)
HOLD_TICKS = 15

FAULTS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "at the joint limits": (command(LIMIT_BEND_DEG), NONE),
    "beyond the limits, pan 150°": (command(150.0), NONE),
    "beyond the limits, diagonal 180°+180°": (command(180.0, 180.0), NONE),
    "all cables slack": (L0 + 0.01, NONE),
    "all cables slack, with a side load": (L0 + 0.01, np.array([0.0, 0.5, 0.0])),
    "jump of 90° pan in one tick": (command(90.0), NONE),
    "jump of -90° tilt in one tick": (command(0.0, -90.0), NONE),
    "axial compression 5 N (near buckling)": (command(0.0), np.array([0.0, 0.0, -5.0])),
    "axial compression 20 N, bent 5°": (command(5.0), np.array([0.0, 0.0, -20.0])),
    "side load 1e9 N": (command(30.0), np.array([1e9, 0.0, 0.0])),
    "side load 1e300 N": (command(30.0), np.array([1e300, 0.0, 0.0])),
    "cables paid out by 1 km": (L0 + 1e3, NONE),
    "cables hauled in by 5 cm, opposing": (L0 + np.array([-0.05, 0.05, -0.05, 0.05]), NONE),
}


def assert_sane(e: Estimate) -> None:
    """Finite everywhere, inside the limits, and a status that tells the truth."""
    for name in ("joint_angles", "tip", "markers", "tensions", "moments"):
        assert np.all(np.isfinite(getattr(e, name))), name
    assert math.isfinite(e.moment_residual)
    assert np.all(np.abs(e.joint_angles) <= P.joint_limit + 1e-9)
    assert e.status in ("ok", "not_converged", "degraded")
    if e.status == "ok":
        assert e.moment_residual <= TICK_TOLERANCE
    if e.moment_residual > TICK_TOLERANCE:
        assert e.status != "ok"


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_is_flagged_honestly_and_recovers(name: str) -> None:
    L, F = FAULTS[name]
    est = Estimator(P, max_iterations=2)
    for k in range(3):  # converge on a normal pose first
        est.update(command(20.0 * k), NONE)
    statuses = []
    for _ in range(HOLD_TICKS):
        e = est.update(L, F)
        assert_sane(e)
        statuses.append(e.status)
    good = command(30.0)
    ticks = next(k + 1 for k in range(50) if est.update(good, NONE).status == "ok")
    assert ticks <= RECOVERY_TICKS, f"{name}: {ticks} ticks to recover ({statuses})"
    for _ in range(5):
        e = est.update(good, NONE)
    np.testing.assert_allclose(e.joint_angles, solve_equilibrium(P, good, NONE).joint_angles,
                               atol=1e-5)


def test_a_jump_across_the_range_is_not_reported_ok_on_its_first_tick() -> None:
    """The first tick after a -90° → 90° jump has not converged and says so; a few ticks
    later it has.  (From straight to 90° the predictor's tangent already lands within two
    iterations of the equilibrium.)"""
    est = Estimator(P, max_iterations=2)
    for _ in range(3):
        est.update(command(-90.0), NONE)
    first = est.update(command(90.0), NONE)
    assert first.status == "not_converged" and first.moment_residual > TICK_TOLERANCE
    later = [est.update(command(90.0), NONE).status for _ in range(RECOVERY_TICKS)]
    assert "ok" in later


def shape_or_error(c: Client, timeout: float = 5.0) -> tuple[str, dict]:
    """The next estimate ("shape", msg) or error ("error", msg), whichever comes first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for kind, q in (("shape", c.shapes), ("error", c.errors)):
            try:
                return kind, q.get_nowait()
            except queue.Empty:
                pass
        time.sleep(0.001)
    raise TimeoutError("neither an estimate nor an error")


@pytest.mark.parametrize("qp", ["structured", "osqp"])
def test_live_service_under_solver_faults(service_factory, client_factory, qp) -> None:
    service_factory("--qp", qp)
    c = client_factory()
    c.wait_ready()
    rejected = 0
    for L, F in FAULTS.values():
        fseq = c.send_force(F)
        time.sleep(0.05)  # force and command travel on different keys: no order between them
        for _ in range(3):
            seq = c.send_lengths(L)
            kind, shape = shape_or_error(c)
            if kind == "error":  # no estimate: rejected with a message, beyond the rating
                assert shape["seq"] == seq and "rated" in shape["error"]
                rejected += 1
                continue
            assert shape["input_seq"] == {"cable_lengths": seq, "tip_force": fseq}
            vals = np.concatenate([shape["joint_angles"], shape["tip_position"],
                                   np.ravel(shape["markers"]), shape["tensions"],
                                   [shape["moment_residual"]]])
            assert np.all(np.isfinite(vals))
            if shape["moment_residual"] > TICK_TOLERANCE:
                assert shape["status"] != "ok"
    assert rejected > 0  # the near-buckling and 1e9 N loads need more than the rated tension
    c.send_force(NONE)
    good = command(30.0)
    for _ in range(RECOVERY_TICKS):
        c.send_lengths(good)
        shape = c.next_shape()
    assert shape["status"] == "ok"
    np.testing.assert_allclose(shape["joint_angles"],
                               solve_equilibrium(P, good, NONE).joint_angles, atol=1e-5)
