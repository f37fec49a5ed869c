"""An rmw_zenoh participant this project did not write: zenoh-ros2-sdk (PyPI), run as a
process of its own by tests/test_ros2_sdk.py.

    python tests/ros2_sdk_probe.py PORT DOMAIN NAMESPACE COMMANDS_JSON

It connects to the service on 127.0.0.1:PORT, lists the ROS graph's topics
(`ros2 topic list`), subscribes to every output topic with its own key expressions, type
hashes (computed from the message definitions) and liveliness tokens, publishes each cable
command of COMMANDS_JSON (lists of 4 path lengths, m) as a JointState with its own
publisher and attachments, one tip force WrenchStamped first, and prints one JSON object:
{"topics": [[name, [types]]...], "hashes": {type: hash}, "received": {topic: [values...]}}.
The SDK needs .msg files; they are written from rosbags' Jazzy definitions (no network).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from rosbags.typesys import Stores, get_typestore

OUTPUTS = {
    "joint_states": "sensor_msgs/msg/JointState", "tip_pose": "geometry_msgs/msg/PoseStamped",
    "backbone": "nav_msgs/msg/Path", "shape_markers": "visualization_msgs/msg/MarkerArray",
    "tf": "tf2_msgs/msg/TFMessage", "diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


def write_definitions(store, msgtypes: list[str], root: Path) -> None:
    """<root>/<pkg>/msg/<Type>.msg for each type and everything it uses."""
    for msgtype in msgtypes:
        text = store.generate_msgdef(msgtype, ros_version=2)[0]
        sections = text.split("=" * 80 + "\n")
        files = {msgtype: sections[0]}
        for sec in sections[1:]:
            head, body = sec.split("\n", 1)
            pkg, name = head.removeprefix("MSG: ").split("/")[0], head.split("/")[-1]
            files[f"{pkg}/msg/{name}"] = body
        for name, body in files.items():
            path = root / f"{name}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body)


def summary(name: str, msg) -> dict:
    """The values the test compares, from the SDK's decoded message."""
    if name == "joint_states":
        return {"stamp": stamp(msg.header), "name": list(msg.name), "position": msg.position.tolist()}
    if name == "tip_pose":
        p = msg.pose.position
        return {"stamp": stamp(msg.header), "position": [p.x, p.y, p.z]}
    if name == "backbone":
        return {"stamp": stamp(msg.header),
                "points": [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in msg.poses]}
    if name == "shape_markers":
        return {"stamp": stamp(msg.markers[0].header), "markers": len(msg.markers),
                "points": [len(m.points) for m in msg.markers]}
    if name == "tf":
        return {"stamp": stamp(msg.transforms[0].header),
                "frames": {t.child_frame_id: [t.transform.translation.x, t.transform.translation.y,
                                              t.transform.translation.z] for t in msg.transforms}}
    return {"stamp": stamp(msg.header), "message": msg.status[0].message,
            "values": {kv.key: kv.value for kv in msg.status[0].values}}


def stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def main() -> None:
    port, domain, ns, commands = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
    store = get_typestore(Stores.ROS2_JAZZY)
    root = Path(tempfile.mkdtemp())
    inputs = {"cable_lengths": "sensor_msgs/msg/JointState", "tip_force": "geometry_msgs/msg/WrenchStamped"}
    write_definitions(store, [*OUTPUTS.values(), *inputs.values()], root)

    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, get_registry, get_topic_names_and_types

    get_registry(str(root))
    received: dict[str, list] = {name: [] for name in OUTPUTS}

    def keep(name: str):
        return lambda m: received[name].append(summary(name, m))

    subs = [ROS2Subscriber(f"{ns}/{name}", msgtype, keep(name), node_name="sdk_probe",
                           domain_id=domain, router_port=port)
            for name, msgtype in OUTPUTS.items()]
    hashes = {s.msg_type: s.type_hash for s in subs}
    cables = ROS2Publisher(f"{ns}/cable_lengths", inputs["cable_lengths"], node_name="sdk_probe",
                           domain_id=domain, router_port=port)
    force = ROS2Publisher(f"{ns}/tip_force", inputs["tip_force"], node_name="sdk_probe",
                          domain_id=domain, router_port=port)
    hashes.update({p.msg_type: p.type_hash for p in (cables, force)})
    time.sleep(1.0)  # the declarations reach the service
    topics = get_topic_names_and_types(domain_id=domain, router_port=port, timeout=1.0)
    Time, Header = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    V3 = store.types["geometry_msgs/msg/Vector3"]
    now = Time(sec=int(time.time()), nanosec=0)
    force.publish(header=Header(stamp=now, frame_id="base"), wrench=store.types["geometry_msgs/msg/Wrench"](
        force=V3(x=0.0, y=0.1, z=0.0), torque=V3(x=0.0, y=0.0, z=0.0)))
    time.sleep(0.3)
    import numpy as np

    for lengths in commands:
        t = time.time()
        cables.publish(header=Header(stamp=Time(sec=int(t), nanosec=int((t % 1) * 1e9)), frame_id=""),
                       name=["cable_0", "cable_1", "cable_2", "cable_3"], position=np.array(lengths),
                       velocity=np.zeros(0), effort=np.zeros(0))
        time.sleep(0.4)  # longer than 1 / --ros-viz-rate, so every output shows every estimate
    print(json.dumps({"topics": topics, "hashes": hashes, "received": received}), flush=True)
    os._exit(0)  # the SDK's shared session keeps threads that would hold the exit


if __name__ == "__main__":
    main()
