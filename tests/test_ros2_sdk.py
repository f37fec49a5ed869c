"""An independent rmw_zenoh client (zenoh-ros2-sdk from PyPI, in a process of its own) sees
`hrm serve --ros2` as ROS 2 sees it: the topic list, every output decoded equal to the msgpack
estimate, its own RIHS01 hashes equal ours, and its publishers' commands estimated."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys

import numpy as np
import pytest

from service import ros_types as rt
from service.config import ZenohOptions
from solver.cables import cable_lengths
from solver.kinematics import kinematic_angles
from solver.params import RobotParams
from tests.conftest import ROOT, free_port

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

pytest.importorskip("zenoh_ros2_sdk", reason="zenoh-ros2-sdk (dev extra) is not installed")

P = RobotParams()
NS = "/bench/snake"
DOMAIN = 5


@pytest.mark.parametrize("via_router", [False, True], ids=["peer", "router"])
def test_an_independent_rmw_zenoh_client_decodes_every_topic(service_factory, client_factory, endpoint,
                                                            via_router):
    """Directly (the SDK connects to the service) and as docs/ros2.md sets it up: a Zenoh router
    (rmw_zenohd's role), the service a peer of it that also listens, the SDK a peer of the router."""
    ros = ("--ros2", "--ros-domain", str(DOMAIN), "--ros-namespace", NS, "--stale-timeout", "60")
    with contextlib.ExitStack() as stack:
        if via_router:
            stack.enter_context(ZenohOptions("router", listen=(endpoint,)).open())
            service_factory(*ros, "--connect", endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}",
                            listen=False)
        else:
            service_factory(*ros)
        check_sdk_client(client_factory(), endpoint)


def check_sdk_client(client, endpoint: str) -> None:
    client.wait_ready()
    commands = [cable_lengths(P, kinematic_angles(P, b, 0.2)).tolist() for b in (0.3, 0.9, 1.3)]
    port = endpoint.rsplit(":", 1)[1]
    out = subprocess.run([sys.executable, str(ROOT / "tests" / "ros2_sdk_probe.py"), port, str(DOMAIN), NS,
                          json.dumps(commands)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    probe = json.loads(out.stdout.strip().splitlines()[-1])
    shapes = []
    while not client.shapes.empty():
        shapes.append(client.shapes.get())
    assert len(shapes) == len(commands)  # each SDK-published command was estimated once

    topics = rt.RosTopics(NS)
    listed = {name: types for name, types in probe["topics"]}
    for topic, msgtype in [*topics.outputs().values(), *topics.inputs().values()]:
        assert msgtype in listed[topic]
    for msgtype, h in probe["hashes"].items():  # the SDK hashes the .msg text itself
        assert h == rt.type_hash(msgtype)

    got = probe["received"]
    for shape in shapes:
        stamp = shape["input_t"]

        def at(name, shape_stamp=stamp):
            matches = [m for m in got[name] if abs(m["stamp"] - shape_stamp) < 1e-6]
            assert matches, f"{name}: no message stamped {shape_stamp}"
            return matches[0]

        theta = np.array(shape["joint_angles"])
        js = at("joint_states")
        assert js["name"] == rt.ros_joint_names(P.n_joints)
        np.testing.assert_allclose(js["position"], np.repeat(theta / 2, 2), atol=1e-15)
        np.testing.assert_allclose(at("tip_pose")["position"], shape["tip_position"], atol=1e-15)
        np.testing.assert_allclose(at("backbone")["points"][1:-1], shape["markers"], atol=1e-15)
        np.testing.assert_allclose(at("tf")["frames"]["estimate/tip"], shape["tip_position"], atol=1e-15)
        assert at("shape_markers")["points"] == [P.n_joints + 2] + [2 * P.n_joints] * 4
        diag = at("diagnostics")
        assert diag["message"] == shape["status"]
        assert int(diag["values"]["input_seq_tip_force"]) == shape["input_seq"]["tip_force"] >= 0
    st = client.status()["ros2"]["inputs"]
    assert st["cable_lengths"]["forwarded"] == len(commands) and st["tip_force"]["forwarded"] == 1
    assert st["cable_lengths"]["rejected"] == 0
