"""`hrm serve --ros2` over real Zenoh sessions: a plain Zenoh session subscribes to the
rmw_zenoh data keys, rosbags decodes the CDR, and the values equal the msgpack estimate;
ROS inputs give estimates; bad ROS input gives an error and no change of state; the graph
tokens are there for `ros2 node list` / `ros2 topic list`."""

from __future__ import annotations

import queue
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from service import ros2
from service import ros_types as rt
from solver.cables import cable_lengths
from solver.kinematics import kinematic_angles
from solver.params import RobotParams

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
NS = "/lab/snake"
DOMAIN = 7


def command(bend_x: float, bend_y: float = 0.0) -> np.ndarray:
    return cable_lengths(P, kinematic_angles(P, bend_x, bend_y))


class RosPeer:
    """A ROS 2 participant written without this project's ROS code: it builds the keys from
    the rmw_zenoh layout by hand, decodes with rosbags' own typestore and records
    every sample's attachment."""

    def __init__(self, client: Any) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.session: zenoh.Session = client.session
        self.received: dict[str, queue.Queue] = {}
        self._subs: list[Any] = []

    def key(self, topic: str, msgtype: str) -> str:
        pkg, kind, name = msgtype.split("/")
        return f"{DOMAIN}/{topic.lstrip('/')}/{pkg}::{kind}::dds_::{name}_/{self.store.hash_rihs01(msgtype)}"

    def subscribe(self, topic: str, msgtype: str) -> queue.Queue:
        q: queue.Queue = queue.Queue()

        def on_sample(s: zenoh.Sample) -> None:
            att = None if s.attachment is None else s.attachment.to_bytes()
            q.put((self.store.deserialize_cdr(s.payload.to_bytes(), msgtype), att))

        self._subs.append(self.session.declare_subscriber(self.key(topic, msgtype), on_sample))
        self.received[topic] = q
        return q

    def publish(self, topic: str, msg: Any, seq: int) -> None:
        att = seq.to_bytes(8, "little", signed=True) + time.time_ns().to_bytes(8, "little") + \
            bytes([16]) + bytes(range(16))
        self.session.put(self.key(topic, msg.__msgtype__),
                         bytes(self.store.serialize_cdr(msg, msg.__msgtype__)), attachment=att)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@pytest.fixture
def ros_service(service_factory, client_factory):
    # a long stale timeout: no "input stale" error between a test's messages on a loaded machine
    svc = service_factory("--ros2", "--ros-domain", str(DOMAIN), "--ros-namespace", NS,
                          "--stale-timeout", "60")
    client = client_factory()
    status = client.wait_ready()
    peer = RosPeer(client)
    wait_tokens(client.session, 9)
    yield svc, client, peer, status
    peer.close()


def wait_tokens(session: zenoh.Session, count: int, timeout: float = 10.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while True:
        keys = sorted(str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=1.0)
                      if r.ok is not None)
        if len(keys) >= count or time.monotonic() > deadline:
            return keys
        time.sleep(0.1)


def eventually(condition, timeout: float = 5.0) -> bool:
    """Poll `condition()` until it holds (the service counts just after it publishes)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def next_matching(q: queue.Queue, predicate, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while True:
        item = q.get(timeout=max(0.01, deadline - time.monotonic()))
        if predicate(item):
            return item


def test_every_topic_decodes_to_the_msgpack_estimate(ros_service):
    _, client, peer, status = ros_service
    topics = rt.RosTopics(NS)
    assert status["ros2"]["namespace"] == NS and status["ros2"]["domain"] == DOMAIN
    qs = {name: peer.subscribe(topic, msgtype) for name, (topic, msgtype) in topics.outputs().items()}
    time.sleep(0.5)  # the subscriptions reach the service
    seq = client.send_lengths(command(1.2, 0.3))
    shape = client.next_shape()
    assert shape["input_seq"]["cable_lengths"] == seq
    stamp = shape["input_t"]

    def of_this(item):
        msg = item[0]
        header = msg.markers[0].header if msg.__msgtype__ == rt.MARKER_ARRAY else (
            msg.transforms[0].header if msg.__msgtype__ == rt.TF_MESSAGE else msg.header)
        return abs(rt.stamp_seconds(header.stamp) - stamp) < 1e-6

    got = {name: next_matching(q, of_this) for name, q in qs.items()}
    for name, (_, att) in got.items():
        seq_, t_ns, length, gid = att[:8], att[8:16], att[16], att[17:]
        assert len(att) == 33 and length == 16 and len(gid) == 16, name
        assert int.from_bytes(seq_, "little", signed=True) >= 1
        assert abs(int.from_bytes(t_ns, "little") * 1e-9 - time.time()) < 10.0
    gids = {att[17:] for _, att in got.values()}
    assert len(gids) == len(got)  # one GID per publisher

    theta = np.array(shape["joint_angles"])
    js = got["joint_states"][0]
    assert list(js.name) == rt.ros_joint_names(P.n_joints)
    np.testing.assert_allclose(rt.joint_angles_from_joint_state(js, P.n_joints), theta, atol=1e-15)
    pose = got["tip_pose"][0].pose
    np.testing.assert_allclose([pose.position.x, pose.position.y, pose.position.z],
                               shape["tip_position"], atol=1e-15)
    np.testing.assert_allclose([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                                pose.orientation.w], shape["tip_quaternion"], atol=1e-12)
    path = got["backbone"][0].poses
    points = [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in path[1:-1]]
    np.testing.assert_allclose(points, shape["markers"], atol=1e-15)
    tf = {tr.child_frame_id: tr.transform.translation for tr in got["tf"][0].transforms}
    tip = tf["estimate/tip"]
    np.testing.assert_allclose([tip.x, tip.y, tip.z], shape["tip_position"], atol=1e-15)
    assert len(got["shape_markers"][0].markers) == 5
    values = rt.diagnostic_values(got["diagnostics"][0])
    assert values["message"] == shape["status"]
    assert int(values["input_seq_cable_lengths"]) == seq
    np.testing.assert_allclose([float(values[f"tension_{j}"]) for j in range(4)], shape["tensions"])


def test_ros_inputs_give_estimates(ros_service):
    _, client, peer, _ = ros_service
    topics = rt.RosTopics(NS)
    L = command(0.8, -0.2)
    msg = rt.cable_command_message(time.time(), L[[2, 0, 3, 1]], None)
    msg.name = [msg.name[i] for i in (2, 0, 3, 1)]  # names in any order
    peer.publish(topics.cable_lengths, msg, 1)
    shape = client.next_shape()
    # the shape with no tip force, then the same command under a tip force in the tip frame
    ref = np.array(shape["joint_angles"])
    peer.publish(topics.tip_force, rt.tip_force_message(time.time(), [0.0, 0.2, 0.0], "tip"), 1)
    time.sleep(0.3)
    peer.publish(topics.cable_lengths, rt.cable_command_message(time.time(), L), 2)
    loaded = client.next_shape()
    assert loaded["input_seq"]["tip_force"] >= 0
    assert np.abs(np.array(loaded["joint_angles"]) - ref).max() > 1e-3  # the force bent it
    st = client.status()
    assert st["ros2"]["inputs"]["cable_lengths"]["forwarded"] == 2
    assert st["ros2"]["inputs"]["tip_force"]["forwarded"] == 1
    assert eventually(lambda: client.status()["counters"]["estimated"] == 2)


@pytest.mark.parametrize("bad", ["missing name", "nan", "garbage", "huge", "frame", "repeated seq"])
def test_bad_ros_input_is_an_error_and_changes_nothing(ros_service, bad):
    _, client, peer, _ = ros_service
    topics = rt.RosTopics(NS)
    L = command(0.5)
    peer.publish(topics.cable_lengths, rt.cable_command_message(time.time(), L), 10)
    before = client.next_shape()
    if bad == "missing name":
        msg = rt.cable_command_message(time.time(), command(1.4))
        msg.name, msg.position = msg.name[:3], msg.position[:3]
        peer.publish(topics.cable_lengths, msg, 11)
    elif bad == "nan":
        peer.publish(topics.cable_lengths, rt.cable_command_message(time.time(), [np.nan, *L[1:]]), 11)
    elif bad == "garbage":
        client.session.put(peer.key(topics.cable_lengths, rt.JOINT_STATE), b"\x00\x01\x00\x00garbage")
    elif bad == "huge":  # over the ROS input limit: rejected before it is decoded
        client.session.put(peer.key(topics.cable_lengths, rt.JOINT_STATE),
                           b"\x00\x01\x00\x00" + bytes(ros2.ROS_INPUT_LIMIT))
    elif bad == "frame":
        msg = rt.tip_force_message(time.time(), [0.0, 0.5, 0.0])
        msg.header.frame_id = "world"
        peer.publish(topics.tip_force, msg, 1)
    else:
        peer.publish(topics.cable_lengths, rt.cable_command_message(time.time(), command(1.4)), 10)
    err = client.next_error()
    assert err["key"].startswith(f"{DOMAIN}/lab/snake/")
    assert ("over the limit" in err["error"]) == (bad == "huge"), err
    assert client.status()["ros2"]["inputs"][
        "tip_force" if bad == "frame" else "cable_lengths"]["rejected"] == 1
    # no change of state: the same command as before gives the same shape
    peer.publish(topics.cable_lengths, rt.cable_command_message(time.time(), L), 12)
    after = client.next_shape()
    np.testing.assert_allclose(after["joint_angles"], before["joint_angles"], atol=1e-9)
    assert after["input_seq"]["tip_force"] == -1
    assert eventually(lambda: client.status()["counters"]["estimated"] == 2)
    assert client.errors.empty()


def test_graph_tokens(ros_service):
    _, client, _, status = ros_service
    keys = wait_tokens(client.session, 9)
    zid = status["ros2"]["node_token"].split("/")[2]
    prefix = f"@ros2_lv/{DOMAIN}/{zid}/0/"
    assert f"{prefix}0/NN/%/%lab%snake/hrm_estimator" in keys
    topics = rt.RosTopics(NS)
    expected = {(ros2.PUBLISHER, topic, t) for topic, t in topics.outputs().values()}
    expected |= {(ros2.SUBSCRIPTION, topic, t) for topic, t in topics.inputs().values()}
    found = set()
    for k in keys:
        parts = k.split("/")
        if parts[5] in (ros2.PUBLISHER, ros2.SUBSCRIPTION):
            assert parts[:4] == ["@ros2_lv", str(DOMAIN), zid, "0"]
            assert parts[6:9] == ["%", "%lab%snake", "hrm_estimator"]
            assert parts[12] == "::,10:,:,:,,"
            msgtype = "/".join(parts[10].removesuffix("_").split("::")[i] for i in (0, 1, 3))
            assert parts[11] == rt.type_hash(msgtype)
            found.add((parts[5], parts[9].replace("%", "/"), msgtype))
    assert found == expected
    ids = [int(k.split("/")[4]) for k in keys]
    assert len(set(ids)) == len(ids) == 9


def test_without_ros2_nothing_of_it_is_loaded():
    """--ros2 off costs nothing: the service modules import neither rosbags nor the bridge."""
    import subprocess
    import sys

    from tests.conftest import ROOT

    code = ("import sys, service.serve as s; a = s.argparse.ArgumentParser(); s.add_arguments(a); "
            "c = s.config_from_args(a.parse_args([])); "
            "print(c.ros2, 'rosbags' in sys.modules, 'service.ros2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.split() == ["None", "False", "False"], out.stderr


def test_only_the_active_estimator_is_in_the_ros_graph(service_factory, endpoint):
    """Two estimators for one robot id through a router: the ROS graph shows one node, the
    active one's; when it is killed the standby's node appears."""
    from service.config import ZenohOptions
    from service.schema import decode_map
    from tests.conftest import Client

    via = ("--mode", "client", "--connect", endpoint, "--ros2", "--stale-timeout", "60")
    with ZenohOptions("router", listen=(endpoint,)).open():
        services = [service_factory(*via, listen=False)]
        client = Client(endpoint, "test", ZenohOptions("client", connect=(endpoint,)))
        try:
            client.wait_ready()
            services.append(service_factory(*via, listen=False))

            def statuses() -> dict[str, dict]:
                replies = client.session.get(client.keys.status, timeout=2.0,
                                             consolidation=zenoh.ConsolidationMode.NONE)
                return {st["role"]: st for st in (decode_map(r.ok.payload.to_bytes()) for r in replies
                                                   if r.ok is not None)}

            def nodes() -> set[str]:
                return {k.split("/")[2] for k in wait_tokens(client.session, 0, timeout=0.0)
                        if k.split("/")[5] == ros2.NODE}

            assert eventually(lambda: set(statuses()) == {"active", "standby"}, timeout=15.0)
            active = statuses()["active"]
            zid = active["ros2"]["node_token"].split("/")[2]
            assert nodes() == {zid}
            assert len(wait_tokens(client.session, 9)) == 9  # the standby adds none
            next(s for s in services if s.proc.pid == active["pid"]).kill()
            assert eventually(lambda: len(nodes()) == 1 and zid not in nodes(), timeout=15.0)
            assert len(wait_tokens(client.session, 9)) == 9
        finally:
            client.close()


def test_bench_latency_with_ros2(tmp_path):
    """`hrm bench latency --ros2`: the same rate without and with --ros2 (ROS topics received at
    their rate caps) and again with the commands sent as ROS 2 JointStates, all estimated."""
    import json
    import subprocess
    import sys

    from tests.conftest import free_port

    out = tmp_path / "bench.json"
    run = subprocess.run(
        [sys.executable, "-m", "clients.cli", "bench", "latency", "--ros2", "--rates", "200",
         "--duration", "1", "--pings", "50", "--port", str(free_port()), "--json", str(out)],
        capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    assert "what --ros2 costs" in run.stdout
    res = json.loads(out.read_text())
    for rows in (res["rates"], res["ros2"]["rates"], res["ros2"]["ros_commands"]):
        (row,) = rows
        assert row["sent"] == 200 and row["estimated"] >= 100
        assert row["estimated"] + row["dropped"] + row["lost"] == row["sent"]
    per_s = res["ros2"]["rates"][0]["ros_per_s"]
    assert set(per_s) == set(rt.RosTopics().outputs())
    # capped at --ros-rate 100 Hz and --ros-viz-rate 30 Hz (the window is a little longer than 1 s)
    assert 5 <= per_s["joint_states"] <= 110 and 2 <= per_s["diagnostics"] <= 35


def test_serve_options(monkeypatch):
    """--ros-domain defaults to $ROS_DOMAIN_ID (else 0); bad values are refused."""
    import argparse

    from service import serve

    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)

    def options(*argv: str):
        return serve.ros2_options(parser.parse_args(list(argv)))

    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert options() is None
    o = options("--ros2", "--ros-namespace", "/r1")
    assert (o.domain, o.namespace, o.rate, o.viz_rate) == (0, "/r1", 100.0, 30.0)
    monkeypatch.setenv("ROS_DOMAIN_ID", "4")
    assert options("--ros2").domain == 4
    assert options("--ros2", "--ros-domain", "2").domain == 2
    for bad in (["--ros-domain", "300"], ["--ros-namespace", "9lives"], ["--ros-rate", "0"]):
        with pytest.raises(ValueError):
            options("--ros2", *bad)


def test_ros_estimates_carry_the_reloaded_model(service_factory, client_factory, tmp_path):
    """After a reload (`estimator/reload`) the ROS estimates say the new model's name, as the
    msgpack ones do, and their geometry is the new robot's (the backbone ends at the
    msgpack tip of the longer robot)."""
    from clients.health import query
    from solver.effects import NOMINAL, Effects
    from solver.model_file import model_toml

    nominal, fitted = tmp_path / "nominal.toml", tmp_path / "fitted.toml"
    nominal.write_text(model_toml(P, NOMINAL, "nominal"))
    longer = P.replace(segment_height=1.1 * P.segment_height)
    fitted.write_text(model_toml(longer, Effects(cable_friction=0.1), "fitted"))
    service_factory("--ros2", "--ros-domain", str(DOMAIN), "--ros-namespace", NS,
                    "--stale-timeout", "60", "--model", str(nominal), "--model-dir", str(tmp_path))
    client = client_factory()
    client.wait_ready()
    peer = RosPeer(client)
    wait_tokens(client.session, 9)
    outputs = rt.RosTopics(NS).outputs()
    diag, backbone = peer.subscribe(*outputs["diagnostics"]), peer.subscribe(*outputs["backbone"])
    time.sleep(0.5)  # the subscriptions reach the service

    def shown(bend: float) -> tuple[dict, dict, list[float]]:
        client.send_lengths(command(bend))
        shape = client.next_shape()

        def of_this(item):
            return abs(rt.stamp_seconds(item[0].header.stamp) - shape["input_t"]) < 1e-6

        end = next_matching(backbone, of_this)[0].poses[-1].pose.position
        return shape, rt.diagnostic_values(next_matching(diag, of_this)[0]), [end.x, end.y, end.z]
    try:
        shape, values, end = shown(0.4)
        assert shape["model"] == values["model"] == "nominal"
        np.testing.assert_allclose(end, shape["tip_position"], atol=1e-12)
        rel = query(client.session, client.keys.reload, {"model": fitted.stem}, 10.0)
        assert rel["ok"], rel
        time.sleep(0.3)  # past the outputs' period
        shape, values, end = shown(0.6)
        assert shape["model"] == values["model"] == "nominal+cable_friction"
        assert shape["tip_position"][2] > 1.05 * P.straight_tip_z * np.cos(0.6)  # the longer robot
        np.testing.assert_allclose(end, shape["tip_position"], atol=1e-12)
    finally:
        peer.close()
