"""Process faults: `kill -9` of the service mid-stream, and the loss of the publisher.

The clients keep their sessions through the crash (they dial the service's endpoint and
Zenoh reconnects them); the restarted service starts from the kinematic guess and is
back on the converged equilibrium within RESTART_TICKS ticks.  A publisher that goes
quiet makes the service flag the input stale after --stale-timeout s.
"""

from __future__ import annotations

import time

import numpy as np

from solver.sqp import solve_equilibrium
from tests.test_service_node import P, command, drain

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

#: ticks after a restart (from the kinematic guess) to be `ok` and on the equilibrium again
RESTART_TICKS = 5
NONE = np.zeros(3)
F = np.array([0.0, 0.3, 0.0])  # a side load on the tip: the equilibrium is far from the guess


def test_kill_9_and_restart_recovers_without_restarting_clients(
        endpoint, service_factory, client_factory) -> None:
    robot = client_factory()  # publishes commands
    viewer = client_factory()  # only subscribes: must not need a restart either
    svc = service_factory()
    robot.wait_ready()
    L = command(90.0, 30.0)
    ref = solve_equilibrium(P, L, F)
    robot.send_force(F)
    time.sleep(0.05)
    for _ in range(10):
        robot.send_lengths(L)
        robot.next_shape()
    pid = svc.proc.pid
    svc.kill()
    time.sleep(0.3)
    assert not robot.alive()

    svc2 = service_factory()
    st = robot.wait_ready()  # the same client session reaches the new process
    assert st["pid"] != pid and st["counters"]["estimated"] == 0
    drain(robot.shapes)
    drain(viewer.shapes)
    robot.send_force(F, seq=0)  # the robot's sensor republishes its reading (no history kept)
    time.sleep(0.05)
    ticks = []
    for k in range(1, 16):
        seq = robot.send_lengths(L, seq=k)  # a fresh service accepts any seq
        shape = robot.next_shape()
        assert shape["input_seq"]["cable_lengths"] == seq
        err = np.max(np.abs(np.subtract(shape["joint_angles"], ref.joint_angles)))
        ticks.append((k, shape["status"], err))
    first_ok = next(k for k, status, err in ticks if status == "ok" and err < 1e-5)
    print(f"\nrestart: on the equilibrium (|Δθ| < 1e-5 rad, ok) at tick {first_ok}: "
          f"{[(k, s, f'{e:.1e}') for k, s, e in ticks[:first_ok]]}")
    assert first_ok <= RESTART_TICKS
    assert all(status == "ok" and err < 1e-5 for _, status, err in ticks[first_ok:])
    time.sleep(0.3)  # the viewer's copies travel on their own
    got = drain(viewer.shapes)  # the viewer saw the new service's estimates too
    assert len(got) >= 10 and got[-1]["input_seq"]["cable_lengths"] == 15
    assert robot.alive()
    assert svc2.stop() == 0


def test_lost_publisher_is_flagged_stale(service_factory, client_factory) -> None:
    service_factory("--stale-timeout", "0.3")
    c = client_factory()
    st = c.wait_ready()
    assert st["input"]["state"] == "waiting" and st["config"]["stale_timeout"] == 0.3
    for k in range(5):
        c.send_lengths(command(10.0 * k))
        c.next_shape()
    st = c.status()
    assert st["input"]["state"] == "fresh" and not st["input"]["stale"]
    time.sleep(0.6)  # the publisher is gone
    st = c.status()
    assert st["input"]["state"] == "stale" and st["input"]["stale"]
    assert st["input"]["age"] > 0.3 and st["input"]["last_seq"] == 4
    err = c.next_error(timeout=1.0)
    assert "stale" in err["error"] and err["seq"] == 4 and err["key"] == c.keys.cable_lengths
    assert c.shapes.empty()  # nothing is republished as if it were new
    c.send_lengths(command(5.0))  # the publisher comes back
    c.next_shape()
    st = c.status()
    assert st["input"]["state"] == "fresh" and st["input"]["stale_events"] == 1
    assert c.errors.empty()  # one message per stale episode, not one per poll
