"""The fleet across hosts: network namespaces joined by veth pairs, each with its own address.

    robot ns (10.77.2.2) ── veth ── router ns (10.77.2.1 | 10.77.1.1) ── veth ── service ns (10.77.1.2)
                                                                      └─ veth ── standby ns (10.77.3.2)

The router runs in its namespace, an estimator in another, a second estimator for the
same robot id in a third and the robot in a fourth; there is no IP route between the
leaves, so everything goes through the router.  The robot is a script in its namespace
that prints a JSON report.  Needs root and `ip` (Debian iproute2); skipped otherwise.
All addresses are private and exist only inside the namespaces this test creates.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from tests.conftest import ROOT

LAYER = "system"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

PORT = 7447
PREFIX = f"hrm{os.getpid() % 100000}"
NS = {"router": f"{PREFIX}r", "service": f"{PREFIX}s", "standby": f"{PREFIX}b", "robot": f"{PREFIX}c"}
LINKS = {"service": "10.77.1", "robot": "10.77.2", "standby": "10.77.3"}  # /24 per link


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def can_make_namespaces() -> str | None:
    """None if namespaces can be made here, else why not."""
    if shutil.which("ip") is None:
        return "needs the ip command (Debian package iproute2)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    probe = f"{PREFIX}probe"
    try:
        ip("netns", "add", probe)
        ip("netns", "del", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot create network namespaces here: {exc}"
    return None


pytestmark = pytest.mark.skipif((why := can_make_namespaces()) is not None, reason=str(why))


@pytest.fixture
def hosts() -> Iterator[dict[str, str]]:
    """The namespaces and links; every namespace is deleted at teardown."""
    made: list[str] = []
    try:
        for ns in NS.values():
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for leaf, net in LINKS.items():
            a, b = f"{PREFIX}{leaf[:2]}0", f"{PREFIX}{leaf[:2]}1"
            ip("link", "add", a, "netns", NS["router"], "type", "veth", "peer", "name", b,
               "netns", NS[leaf])
            ip("-n", NS["router"], "addr", "add", f"{net}.1/24", "dev", a)
            ip("-n", NS[leaf], "addr", "add", f"{net}.2/24", "dev", b)
            ip("-n", NS["router"], "link", "set", a, "up")
            ip("-n", NS[leaf], "link", "set", b, "up")
        yield NS
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def in_ns(ns: str, *cmd: str, log: str) -> subprocess.Popen:
    out = open(log, "w")
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *cmd], cwd=ROOT,
                            stdout=out, stderr=subprocess.STDOUT)


ROBOT_SCRIPT = r"""
import json, sys, time
from tests.conftest import Client
from tests.test_fleet import fleet_status, roles, wait_for
from tests.test_service_node import command
from service.config import ZenohOptions
ep = sys.argv[1]
c = Client(ep, "net0", ZenohOptions("client", connect=(ep,)))
c.wait_ready(30)
wait_for(lambda: roles(fleet_status(c.session)) == [("net0", "active"), ("net0", "standby")], 20)
report = {"fleet": [[st["config"]["robot"], st["role"], st["config"]["zenoh"]["connect"]]
                    for st in fleet_status(c.session)]}
for k in range(10):
    seq = c.send_lengths(command(3.0 * k))
    assert c.next_shape()["input_seq"]["cable_lengths"] == seq
report["estimated"] = 10
print("READY", flush=True)
sys.stdin.readline()  # the test kills the active estimator, then says go on
t0 = time.monotonic()
wait_for(lambda: roles(fleet_status(c.session, 1.0)) == [("net0", "active")], 20)
report["takeover_s"] = time.monotonic() - t0
for _ in range(3):
    seq = c.send_lengths(command(30.0))
    shape = c.next_shape()
report["after"] = [shape["input_seq"]["cable_lengths"] == seq, shape["status"]]
print("REPORT " + json.dumps(report), flush=True)
c.close()
"""


@pytest.mark.parametrize("loss", ["kill", "partition"])
def test_fleet_across_namespaces(hosts: dict[str, str], tmp_path, loss: str) -> None:
    """The active estimator's host is lost, by `kill -9` (its connections reset at once) or
    by cutting its network link (nothing is closed: the router notices only when the
    link's lease runs out, `service.config.DEFAULT_LEASE`); the standby takes over and
    the robot's next commands are estimated."""
    router_ep = f"tcp/{LINKS['service']}.1:{PORT}"
    procs = [in_ns(hosts["router"], "-m", "clients.router", *[
        a for net in LINKS.values() for a in ("--listen", f"tcp/{net}.1:{PORT}")],
        log=str(tmp_path / "router.log"))]
    try:
        time.sleep(1.0)
        via = ["--robot", "net0", "--mode", "client", "--stale-timeout", "60"]
        active = in_ns(hosts["service"], "-m", "service", *via, "--connect", router_ep,
                       log=str(tmp_path / "service.log"))
        procs.append(active)
        time.sleep(1.5)  # the first estimator is active before the second one starts
        procs.append(in_ns(hosts["standby"], "-m", "service", *via,
                           "--connect", f"tcp/{LINKS['standby']}.1:{PORT}",
                           log=str(tmp_path / "standby.log")))
        robot = subprocess.Popen(
            ["ip", "netns", "exec", hosts["robot"], sys.executable, "-c", ROBOT_SCRIPT,
             f"tcp/{LINKS['robot']}.1:{PORT}"],
            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        procs.append(robot)
        assert robot.stdout is not None and robot.stdin is not None
        lines = []
        for line in robot.stdout:
            lines.append(line)
            if line.startswith("READY"):
                break
        assert lines and lines[-1].startswith("READY"), "".join(lines)
        if loss == "kill":
            active.kill()  # kill -9 of the active estimator on its host
        else:  # the estimator's host drops off the network, its process still running
            ip("-n", hosts["service"], "link", "set", f"{PREFIX}se1", "down")
        robot.stdin.write("go\n")
        robot.stdin.flush()
        out, _ = robot.communicate(timeout=60)
        report_line = [ln for ln in out.splitlines() if ln.startswith("REPORT ")]
        assert report_line, "".join(lines) + out
        report = json.loads(report_line[0][len("REPORT "):])
        print(f"\nnetns fleet: {report}")
        assert sorted(r[:2] for r in report["fleet"]) == [["net0", "active"], ["net0", "standby"]]
        assert {r[2][0] for r in report["fleet"]} == {router_ep, f"tcp/{LINKS['standby']}.1:{PORT}"}
        assert report["estimated"] == 10
        assert report["after"] == [True, "ok"]
        # a reset connection is seen at once; a silent one within the 2 s lease (plus the
        # status query's own second), where Zenoh's default 10 s lease would take 10 s
        assert report["takeover_s"] < (1.5 if loss == "kill" else 4.5)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
