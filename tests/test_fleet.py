"""A fleet through one Zenoh router: estimators per robot id, a fleet-wide status query,
a duplicate estimator that stands by and takes over when the active one is killed.

Every session is a Zenoh client of the router (this process holds the router session).
A fleet query must ask for no consolidation: every estimator replies on its own key, but
an active and a standby estimator of one robot reply on the *same* key.
"""

from __future__ import annotations

import time
from typing import Any

import zenoh

from service import schema
from service.config import ZenohOptions
from tests.conftest import Client, free_port
from tests.test_service_node import command, drain

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

FLEET_STATUS = "hrm/*/estimator/status"


def fleet_status(session: zenoh.Session, timeout: float = 2.0) -> list[dict[str, Any]]:
    """Every live estimator's status reply (no consolidation)."""
    replies = session.get(FLEET_STATUS, timeout=timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return [schema.decode_map(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def roles(statuses: list[dict[str, Any]]) -> list[tuple[str, str]]:
    return sorted((st["config"]["robot"], st["role"]) for st in statuses)


def wait_for(pred: Any, timeout: float = 10.0, step: float = 0.05) -> float:
    """Seconds until pred() is true (AssertionError after `timeout`)."""
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout, "condition not met in time"
        time.sleep(step)
    return time.monotonic() - t0


def test_fleet_through_a_router(tmp_path, service_factory) -> None:
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    as_client = ZenohOptions("client", connect=(router_ep,))
    with ZenohOptions("router", listen=(router_ep,)).open() as router:
        via = ("--mode", "client", "--connect", router_ep, "--stale-timeout", "30")
        first_a = service_factory(*via, robot="fleetA", listen=False)
        service_factory(*via, robot="fleetB", listen=False)
        robots = {r: Client(router_ep, r, as_client) for r in ("fleetA", "fleetB")}
        try:
            for c in robots.values():
                c.wait_ready()
            time.sleep(0.5)
            second_a = service_factory(*via, robot="fleetA", listen=False)  # a duplicate
            # three answer, and the duplicate has verified the first's token and stood by (a
            # status query of its own, slow on a loaded machine)
            expected = [("fleetA", "active"), ("fleetA", "standby"), ("fleetB", "active")]
            wait_for(lambda: roles(fleet_status(router)) == expected, timeout=30.0)
            sts = fleet_status(robots["fleetB"].session)
            assert roles(sts) == expected
            assert len({st["pid"] for st in sts}) == 3

            # each robot gets exactly one estimate per command, from its own estimator
            for name, c in robots.items():
                for k in range(20):
                    seq = c.send_lengths(command(20.0 + 5 * k))
                    assert c.next_shape()["input_seq"]["cable_lengths"] == seq
                time.sleep(0.3)
                assert drain(c.shapes) == [], f"{name}: an estimate was published twice"
            standby = next(st for st in fleet_status(router) if st["role"] == "standby")
            assert standby["pid"] == second_a.proc.pid
            assert standby["counters"]["estimated"] > 0  # hot: it tracked the commands too

            # the active estimator of fleetA dies; the standby takes over
            a = robots["fleetA"]
            first_a.kill()
            took = wait_for(lambda: roles(fleet_status(router, 1.0))
                            == [("fleetA", "active"), ("fleetB", "active")])
            print(f"\nfleet: standby took over {took:.2f} s after kill -9 (including query time)")
            assert a.alive()
            for _ in range(3):  # a jump back from 115° to 33°: ok after a tick or two
                seq = a.send_lengths(command(33.0))
                shape = a.next_shape()
                assert shape["input_seq"]["cable_lengths"] == seq
            assert shape["status"] == "ok"
            assert a.status()["pid"] == second_a.proc.pid
        finally:
            for c in robots.values():
                c.close()
