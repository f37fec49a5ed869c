"""TLS, user/password authentication and access control with the shipped example configs.

A router (in this process) runs `examples/zenoh/router.json5`; the service runs
`estimator.json5` as a child process; robot, viewer and intruder sessions use
`robot.json5` / `viewer.json5` or variants without credentials or without TLS.  The
certificates are made per test by `hrm certs` (openssl CLI): a throw-away CA and
CA-signed leaves.  Only the endpoints are replaced (the test's own loopback port).
"""

from __future__ import annotations

import queue
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from clients.certs import make_certs, openssl_available
from service import schema
from service.config import ZenohOptions
from tests.conftest import ROOT, Client, free_port
from tests.test_service_node import command, drain

EXAMPLES = ROOT / "examples" / "zenoh"
ROBOT = "secure0"

pytestmark = pytest.mark.skipif(not openssl_available(),
                                reason="needs the openssl command (Debian package openssl)")


@pytest.fixture
def secure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A TLS + usrpwd + ACL router on a free port, run from a copy of examples/zenoh."""
    for f in EXAMPLES.iterdir():
        shutil.copy(f, tmp_path / f.name)
    make_certs(tmp_path / "certs")
    monkeypatch.chdir(tmp_path)  # the example configs use paths relative to the cwd
    ep = f"tls/127.0.0.1:{free_port()}"
    router = ZenohOptions("router", listen=(ep,), config_file="router.json5").open()
    yield tmp_path, ep
    router.close()


def role(name: str, ep: str) -> ZenohOptions:
    """Client options of examples/zenoh/{name}.json5, connecting to `ep`."""
    return ZenohOptions(mode="client", connect=(ep,), config_file=f"{name}.json5")


def variant(tmp: Path, name: str, drop: str, ep: str) -> ZenohOptions:
    """robot.json5 with the lines containing `drop` removed (credentials or TLS)."""
    text = "\n".join(ln for ln in (tmp / "robot.json5").read_text().splitlines() if drop not in ln)
    (tmp / f"{name}.json5").write_text(text)
    return role(name, ep)


def test_only_authenticated_clients_reach_the_estimator(secure, service_factory) -> None:
    tmp, ep = secure
    svc = service_factory("--mode", "client", "--connect", ep, "--zenoh-config", "estimator.json5",
                          "--stale-timeout", "10",
                          robot=ROBOT, listen=False, cwd=tmp)
    robot = Client(ep, ROBOT, role("robot", ep))
    viewer = Client(ep, ROBOT, role("viewer", ep))
    try:
        st = robot.wait_ready()
        assert st["counters"]["received"] == 0
        # the authenticated robot is estimated, and the viewer may watch
        seq = robot.send_lengths(command(30.0))
        assert robot.next_shape()["input_seq"]["cable_lengths"] == seq
        assert viewer.next_shape()["input_seq"]["cable_lengths"] == seq

        # intruders: no credentials, a wrong password, no TLS (plain TCP to the TLS port)
        (tmp / "wrongpw.json5").write_text(
            (tmp / "robot.json5").read_text().replace("robot-example-password", "guess"))
        intruders = [variant(tmp, "nocreds", "usrpwd", ep), role("wrongpw", ep),
                     ZenohOptions(mode="client", connect=(ep.replace("tls/", "tcp/"),),
                                  config_file="robot.json5")]
        for opts in intruders:
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                opts.open()

        # authenticated but not allowed: the viewer commands, the robot spoofs an estimate
        viewer.send_lengths(command(80.0), seq=1000)
        viewer.put_raw(viewer.keys.tip_force, schema.encode_tip_force(time.time(), 1000, [0, 1, 0]))
        fake = b"\x81\xa4fake\xc3"
        robot.put_raw(robot.keys.shape, fake)
        viewer.put_raw(viewer.keys.shape, fake)
        time.sleep(0.5)
        seq = robot.send_lengths(command(40.0))
        shape = robot.next_shape()
        assert shape["input_seq"] == {"cable_lengths": seq, "tip_force": -1}
        # nothing else reached the estimator: 2 robot commands, no force, nothing rejected
        c = robot.status()["counters"]
        assert c["received_by_key"] == {"cable_lengths": 2, "tip_force": 0, "markers": 0}
        assert c["rejected"] == 0
        # the viewer saw exactly the two real estimates (spoofs are covered below)
        assert [x["input_seq"]["cable_lengths"] for x in drain(viewer.shapes)] == [seq]
        assert robot.errors.empty() and viewer.errors.empty()
    finally:
        robot.close()
        viewer.close()
    assert svc.stop() == 0


def test_only_the_estimator_publishes_estimates(secure) -> None:
    """A subscriber sees a spoofed shape only from the estimator's credentials."""
    _tmp, ep = secure
    seen: queue.Queue = queue.Queue()
    key = schema.Keys(ROBOT).shape
    sessions = {n: role(n, ep).open() for n in ("estimator", "robot", "viewer")}
    watcher = role("viewer", ep).open()
    try:
        sub = watcher.declare_subscriber(key, lambda s: seen.put(s.payload.to_bytes()))
        time.sleep(0.3)
        for name, s in sessions.items():
            s.put(key, name.encode())
        time.sleep(0.5)
        got = []
        while not seen.empty():
            got.append(seen.get())
        assert got == [b"estimator"]
        sub.undeclare()
    finally:
        for s in (*sessions.values(), watcher):
            s.close()


class Tap:
    """A TCP relay on a free loopback port that forwards to `target` and keeps every byte."""

    def __init__(self, target_port: int) -> None:
        self.port, self.seen = free_port(), bytearray()
        self._target = target_port
        self._srv = socket.create_server(("127.0.0.1", self.port))
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self._srv.accept()
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self._target))
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                self.seen += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            dst.close()

    def close(self) -> None:
        self._srv.close()


MARKER = b"PLAINTEXT-MARKER-0123456789"


def _send_through_tap(router_ep: str, client: ZenohOptions, sub_opts: ZenohOptions) -> bytes:
    """Publish MARKER from `client` (dialling the tap) to a subscriber; return the tapped bytes."""
    port = int(router_ep.rsplit(":", 1)[1])
    tap = Tap(port)
    proto = router_ep.split("/", 1)[0]
    client = ZenohOptions(client.mode, connect=(f"{proto}/127.0.0.1:{tap.port}",),
                          config_file=client.config_file)
    got: queue.Queue = queue.Queue()
    sub_s = sub_opts.open()
    pub_s = client.open()
    try:
        key = schema.Keys(ROBOT).cable_lengths
        sub = sub_s.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
        time.sleep(0.3)
        pub_s.put(key, MARKER)
        assert got.get(timeout=2.0) == MARKER  # the link works
        sub.undeclare()
    finally:
        pub_s.close()
        sub_s.close()
        tap.close()
    return bytes(tap.seen)


def test_tls_link_carries_no_plaintext(secure) -> None:
    """On the wire through the TLS router the payload is encrypted; over plain TCP it is not."""
    _tmp, ep = secure
    tapped = _send_through_tap(ep, role("robot", ep), role("estimator", ep))
    assert len(tapped) > 500 and MARKER not in tapped
    # the same check can fail: a plain-TCP router shows the payload in the clear
    plain = f"tcp/127.0.0.1:{free_port()}"
    with ZenohOptions("router", listen=(plain,)).open():
        tapped = _send_through_tap(plain, ZenohOptions("client"),
                                   ZenohOptions("client", connect=(plain,)))
    assert MARKER in tapped
