"""TLS, user/password authentication and access control with the shipped example configs.

A router (in this process) runs `examples/zenoh/router.json5`; the service runs
`estimator.json5` as a child process; robot, viewer and intruder sessions use
`robot.json5` / `viewer.json5` or variants without credentials or without TLS.  The
certificates are made per test by `hrm certs` (openssl CLI): a throw-away CA and
CA-signed leaves.  Only the endpoints are replaced (the test's own loopback port).

Mutual TLS runs `examples/zenoh/mtls/` the same way: every session presents its own leaf
(CN = role), the router refuses sessions without a certificate of the CA, and access
control goes by the certificate's common name.
"""

from __future__ import annotations

import queue
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.certs import DEFAULT_CLIENTS, make_certs, openssl_available
from clients.health import query
from clients.sim import RobotPublisher
from service import schema
from service.config import ZenohOptions
from solver.kinematics import forward_kinematics
from solver.params import RobotParams
from tests.conftest import ROOT, Client, free_port, publish_paired
from tests.test_service_node import command, drain

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

EXAMPLES = ROOT / "examples" / "zenoh"
ROBOT = "secure0"

pytestmark = pytest.mark.skipif(not openssl_available(),
                                reason="needs the openssl command (Debian package openssl)")


@pytest.fixture
def secure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A TLS + usrpwd + ACL router on a free port, run from a copy of examples/zenoh."""
    for f in EXAMPLES.iterdir():
        if f.is_file():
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


def assert_received_only(client: Client, cable_lengths: int, tip_force: int) -> None:
    """The service's counters: exactly these inputs reached it, none of them rejected."""
    c = client.status()["counters"]
    assert c["received_by_key"] == {"cable_lengths": cable_lengths, "tip_force": tip_force, "markers": 0}
    assert c["rejected"] == 0


def test_only_authenticated_clients_reach_the_estimator(secure, service_factory) -> None:
    tmp, ep = secure
    svc = service_factory("--mode", "client", "--connect", ep, "--zenoh-config", "estimator.json5",
                          "--stale-timeout", "10",
                          robot=ROBOT, listen=False, cwd=tmp)
    robot = Client(ep, ROBOT, role("robot", ep))
    viewer = Client(ep, ROBOT, role("viewer", ep))
    traffic: queue.Queue = queue.Queue()  # what `hrm record` as viewer subscribes to
    sub = viewer.session.declare_subscriber(viewer.keys.all, lambda s: traffic.put(str(s.key_expr)))
    try:
        st = robot.wait_ready()
        assert st["counters"]["received"] == 0
        # the authenticated robot is estimated, and the viewer may watch (inputs included)
        seq = robot.send_lengths(command(30.0))
        assert robot.next_shape()["input_seq"]["cable_lengths"] == seq
        assert viewer.next_shape()["input_seq"]["cable_lengths"] == seq
        time.sleep(0.2)
        assert {robot.keys.cable_lengths, robot.keys.shape} <= set(drain(traffic))

        # intruders: no credentials, a wrong password, no TLS (plain TCP to the TLS port)
        (tmp / "wrongpw.json5").write_text(
            (tmp / "robot.json5").read_text().replace("robot-example-password", "guess"))
        intruders = [variant(tmp, "nocreds", "usrpwd", ep), role("wrongpw", ep),
                     ZenohOptions(mode="client", connect=(ep.replace("tls/", "tcp/"),),
                                  config_file="robot.json5")]
        for opts in intruders:
            with pytest.raises(ValueError, match="Unable to connect"):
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
        assert_received_only(robot, cable_lengths=2, tip_force=0)
        # the viewer saw exactly the two real estimates (spoofs are covered below); the
        # second may reach it after it reached the robot
        assert viewer.next_shape()["input_seq"]["cable_lengths"] == seq
        time.sleep(0.2)
        assert drain(viewer.shapes) == []
        assert robot.errors.empty() and viewer.errors.empty()
    finally:
        sub.undeclare()
        robot.close()
        viewer.close()
    assert svc.stop() == 0


@pytest.mark.parametrize("router", ["secure", "mtls"])
def test_only_operators_capture_or_reload_and_only_estimators_stand_for_election(
        router, request, service_factory) -> None:
    """Access control on the control surface, with the user/password and the mutual-TLS
    examples: a viewer's (or robot's) candidate token never reaches the estimator, nor do
    its capture and reload queries, while status answers it; the operator's capture and
    reload act."""
    tmp, ep = request.getfixturevalue(router)
    (tmp / "models").mkdir()
    (tmp / "models" / "robot.toml").write_text(RobotParams().to_toml())
    svc = service_factory("--mode", "client", "--connect", ep, "--zenoh-config", "estimator.json5",
                          "--stale-timeout", "10", "--model", "models/robot.toml",
                          "--model-dir", "models", "--capture-dir", "captures",
                          robot=ROBOT, listen=False, cwd=tmp)
    robot, viewer, operator = (Client(ep, ROBOT, role(n, ep)) for n in ("robot", "viewer", "operator"))
    tokens = []
    try:
        robot.wait_ready(timeout=60)
        pub = RobotPublisher(robot.session, ROBOT)
        tip = forward_kinematics(RobotParams(), np.zeros(10)).tip
        publish_paired(pub, command(30.0), tip, 30)  # so a capture has rows
        prefix = f"hrm/{ROBOT}/estimator/candidate"
        for c in (viewer, robot):
            tokens.append(c.session.liveliness().declare_token(f"{prefix}/0"))
        for c in (viewer, robot):
            for key in (c.keys.capture, c.keys.reload):
                assert query(c.session, key, {"seconds": 1.0}, 2.0) is None, (key, "answered")
            assert c.status() is not None  # status stays discoverable
        st = operator.status()
        assert st["role"] == "active" and st["ignored_candidates"] == {}  # never saw the tokens
        assert st["reloads"] == 0 and st["health"]["captures"] == []
        assert not (tmp / "captures").exists()
        cap = query(operator.session, operator.keys.capture, {"seconds": 5.0}, 10.0)
        assert cap["ok"] and Path(cap["path"]).parent == (tmp / "captures").resolve(), cap
        rel = query(operator.session, operator.keys.reload, {"model": "robot"}, 10.0)
        assert rel["ok"] and rel["reloads"] == 1, rel
        drain(robot.shapes)
        seq = robot.send_lengths(command(40.0), seq=1000)  # past the publisher's seqs
        assert robot.next_shape()["input_seq"]["cable_lengths"] == seq
    finally:
        for tok in tokens:
            tok.undeclare()
        for c in (robot, viewer, operator):
            c.close()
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


# --- mutual TLS (examples/zenoh/mtls): certificates instead of passwords, ACL by common name ---

MTLS = EXAMPLES / "mtls"
#: a leaf of the fleet's own CA whose CN no access-control subject lists
INTRUDER = "intruder"
REFUSED = "Unable to connect"


@pytest.fixture
def mtls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The mutual-TLS router of examples/zenoh/mtls on a free port, run from a copy of that directory.

    The certificates are those of `hrm certs certs --client estimator --client robot --client
    viewer --client intruder`; `intruder.json5` is robot.json5 presenting the intruder leaf.
    """
    for f in MTLS.iterdir():
        shutil.copy(f, tmp_path / f.name)
    make_certs(tmp_path / "certs", clients=(*DEFAULT_CLIENTS, INTRUDER))
    monkeypatch.chdir(tmp_path)
    rewrite(tmp_path, "robot", INTRUDER, replace=("certs/robot.", f"certs/{INTRUDER}."))
    ep = f"tls/127.0.0.1:{free_port()}"
    router = ZenohOptions("router", listen=(ep,), config_file="router.json5").open()
    yield tmp_path, ep
    router.close()


def rewrite(tmp: Path, src: str, dst: str, drop: tuple[str, ...] = (),
            replace: tuple[str, str] | None = None) -> None:
    """{dst}.json5: {src}.json5 without the lines containing any of `drop`, `replace` applied."""
    lines = [ln for ln in (tmp / f"{src}.json5").read_text().splitlines()
             if not any(d in ln for d in drop)]
    text = "\n".join(lines)
    if replace is not None:
        assert replace[0] in text
        text = text.replace(*replace)
    (tmp / f"{dst}.json5").write_text(text)


def tls_only_router(tmp: Path) -> tuple[zenoh.Session, str]:
    """The mTLS router.json5 without `enable_mtls` (plain server-side TLS) on another free port."""
    rewrite(tmp, "router", "router-tls-only", drop=("enable_mtls",))
    ep = f"tls/127.0.0.1:{free_port()}"
    return ZenohOptions("router", listen=(ep,), config_file="router-tls-only.json5").open(), ep


def test_mtls_estimator_and_robot_exchange_commands_and_estimates(mtls, service_factory) -> None:
    """The service (`--zenoh-config estimator.json5`) and a robot, each with its own leaf."""
    tmp, ep = mtls
    svc = service_factory("--mode", "client", "--connect", ep, "--zenoh-config", "estimator.json5",
                          "--stale-timeout", "10", robot=ROBOT, listen=False, cwd=tmp)
    robot = Client(ep, ROBOT, role("robot", ep))
    viewer = Client(ep, ROBOT, role("viewer", ep))
    commands: queue.Queue = queue.Queue()  # what `hrm record` as viewer would see of the inputs
    sub = viewer.session.declare_subscriber(
        viewer.keys.cable_lengths, lambda s: commands.put(schema.decode_cable_lengths(s.payload.to_bytes())))
    try:
        st = robot.wait_ready()  # the status queryable answers through the router
        assert st["counters"]["received"] == 0
        fseq = robot.send_force([0.0, 0.2, 0.0])
        time.sleep(0.1)
        for bx in (30.0, 45.0):
            seq = robot.send_lengths(command(bx))
            shape = robot.next_shape()
            assert shape["input_seq"] == {"cable_lengths": seq, "tip_force": fseq}
            assert viewer.next_shape()["input_seq"]["cable_lengths"] == seq
            assert commands.get(timeout=2.0).seq == seq
        assert robot.alive()
        assert_received_only(robot, cable_lengths=2, tip_force=1)
        assert robot.errors.empty() and viewer.errors.empty()
    finally:
        sub.undeclare()
        robot.close()
        viewer.close()
    assert svc.stop() == 0


def test_mtls_client_without_certificate_is_refused(mtls) -> None:
    """robot.json5 without its certificate: refused by the mTLS router, accepted by plain TLS."""
    tmp, ep = mtls
    rewrite(tmp, "robot", "nocert", drop=("enable_mtls", "connect_certificate", "connect_private_key"))
    with pytest.raises(ValueError, match=REFUSED):
        role("nocert", ep).open()
    # the same client is fine where client certificates are not required: the refusal is mTLS's
    router, plain_ep = tls_only_router(tmp)
    try:
        role("nocert", plain_ep).open().close()
    finally:
        router.close()


def test_mtls_certificate_of_another_ca_is_refused(mtls) -> None:
    """A `robot` leaf (same CN) signed by another CA: refused, although it trusts the router."""
    tmp, ep = mtls
    make_certs(tmp / "rogue")
    rewrite(tmp, "robot", "rogue", replace=("certs/robot.", "rogue/robot."))
    assert (tmp / "rogue" / "ca.pem").read_bytes() != (tmp / "certs" / "ca.pem").read_bytes()
    with pytest.raises(ValueError, match=REFUSED):
        role("rogue", ep).open()
    router, plain_ep = tls_only_router(tmp)
    try:
        role("rogue", plain_ep).open().close()
    finally:
        router.close()


def test_mtls_unlisted_common_name_cannot_command_the_estimator(mtls, service_factory) -> None:
    """A valid leaf of the CA with CN `intruder` connects, but its inputs never reach the service,
    nor do the `viewer`'s; it receives no estimate either.  The robot's do, before and after."""
    tmp, ep = mtls
    svc = service_factory("--mode", "client", "--connect", ep, "--zenoh-config", "estimator.json5",
                          "--stale-timeout", "10", robot=ROBOT, listen=False, cwd=tmp)
    robot = Client(ep, ROBOT, role("robot", ep))
    viewer = Client(ep, ROBOT, role("viewer", ep))
    intruder = Client(ep, ROBOT, role(INTRUDER, ep))  # TLS succeeds: the CN is what is refused
    try:
        robot.wait_ready()
        viewer.wait_ready()  # its subscription is declared before the first estimate goes out
        seq = robot.send_lengths(command(30.0))
        # a loaded machine (CI, load average ~6) once took over 5 s to estimate the first command
        assert robot.next_shape(timeout=30.0)["input_seq"] == {"cable_lengths": seq, "tip_force": -1}
        assert intruder.status(timeout=0.5) is None  # no status for an unlisted CN
        for i, c in enumerate((intruder, viewer)):
            c.send_lengths(command(80.0), seq=1000 + i)
            c.send_force([0.0, 1.0, 0.0], seq=1000 + i)
        time.sleep(0.5)
        seq = robot.send_lengths(command(40.0))
        assert robot.next_shape()["input_seq"] == {"cable_lengths": seq, "tip_force": -1}
        assert_received_only(robot, cable_lengths=2, tip_force=0)
        # the viewer sees both estimates (the second may reach it after the robot), no other
        assert viewer.next_shape()["input_seq"]["cable_lengths"] == 0
        assert viewer.next_shape()["input_seq"]["cable_lengths"] == seq
        time.sleep(0.2)
        assert drain(viewer.shapes) == []
        assert drain(intruder.shapes) == [] and intruder.errors.empty()
    finally:
        for c in (robot, viewer, intruder):
            c.close()
    assert svc.stop() == 0


@pytest.mark.parametrize(("key", "allowed"), [(schema.Keys(ROBOT).shape, "estimator"),
                                               (schema.Keys(ROBOT).cable_lengths, "robot")])
def test_mtls_publish_rights_follow_the_certificate_cn(mtls, key: str, allowed: str) -> None:
    """Every certificate puts on `key`; a viewer session sees only the one whose CN may."""
    _tmp, ep = mtls
    seen: queue.Queue = queue.Queue()
    sessions = {n: role(n, ep).open() for n in (*DEFAULT_CLIENTS, INTRUDER)}
    watcher = role("viewer", ep).open()
    try:
        sub = watcher.declare_subscriber(key, lambda s: seen.put(s.payload.to_bytes()))
        time.sleep(0.3)
        for name, s in sessions.items():
            s.put(key, name.encode())
        time.sleep(0.5)
        assert drain(seen) == [allowed.encode()]
        sub.undeclare()
    finally:
        for s in (*sessions.values(), watcher):
            s.close()
