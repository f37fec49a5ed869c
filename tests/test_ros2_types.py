"""ROS 2 message conversions (service/ros_types.py): every message through CDR and back with
rosbags, checked against the solver's own kinematics, and the input checks."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import yourdfpy

from clients.urdf import robot_urdf
from service import ros_types as rt
from service.schema import SchemaError
from solver.cables import cable_lengths
from solver.kinematics import forward_kinematics, kinematic_angles
from solver.params import RobotParams
from solver.sqp import solve_equilibrium

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


@pytest.fixture(scope="module")
def shape() -> tuple[RobotParams, rt.ShapeFields, object]:
    p = RobotParams()
    L = cable_lengths(p, kinematic_angles(p, 1.0, 0.4))
    est = solve_equilibrium(p, L, np.array([0.05, -0.1, 0.0]))
    return p, rt.ShapeFields.from_estimate(1.7e9 + 0.123456789, 7, est, (5, 3), "nominal"), est


def roundtrip(msg):
    """Serialise to CDR and decode again: what any ROS 2 subscriber would see."""
    payload = rt.serialize(msg)
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    return rt.deserialize(payload, msg.__msgtype__)


def test_joint_names_are_the_two_halves_of_each_rolling_joint():
    assert rt.ros_joint_names(2) == ["joint_1_a", "joint_1_b", "joint_2_a", "joint_2_b"]
    assert len(set(rt.ros_joint_names(10))) == 20


def test_topic_names_under_a_namespace():
    assert rt.RosTopics("").joint_states == "/joint_states"
    assert rt.RosTopics("/").tf == "/tf"
    assert rt.RosTopics("robot1/").cable_lengths == "/robot1/cable_lengths"
    assert rt.RosTopics("/a/b").tip_force == "/a/b/tip_force"
    for bad in ("2robot", "a//b", "a b", "a-b"):
        with pytest.raises(ValueError):
            rt.RosTopics(bad)
    outputs = rt.RosTopics("/r").outputs()
    assert set(outputs) == {"joint_states", "tip_pose", "backbone", "shape_markers", "tf", "diagnostics"}
    assert len({name for name, _ in outputs.values()}) == len(outputs)


def test_stamps_keep_nanoseconds():
    t = 1765000000.123456789
    s = rt.stamp(t)
    assert s.sec == 1765000000 and abs(s.nanosec - 123456789) < 500  # float64 resolution at 1.8e9 s
    assert abs(rt.stamp_seconds(s) - t) < 1e-6


def test_every_output_message_decodes_to_the_estimate(shape):
    p, sh, est = shape
    msgs = {k: roundtrip(m) for k, m in rt.estimate_messages(p, sh).items()}
    assert set(msgs) == set(rt.RosTopics().outputs())
    for k, m in msgs.items():
        assert m.__msgtype__ == rt.RosTopics().outputs()[k][1]
    fk = forward_kinematics(p, est.joint_angles)

    js = msgs["joint_states"]
    assert list(js.name) == rt.ros_joint_names(p.n_joints)
    np.testing.assert_array_equal(js.position[0::2], est.joint_angles / 2)
    np.testing.assert_array_equal(js.position[1::2], est.joint_angles / 2)
    assert rt.stamp_seconds(js.header.stamp) == pytest.approx(sh.stamp, abs=1e-6)

    pose = msgs["tip_pose"].pose
    assert msgs["tip_pose"].header.frame_id == rt.BASE_FRAME
    np.testing.assert_allclose([pose.position.x, pose.position.y, pose.position.z], est.tip, atol=1e-15)
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    np.testing.assert_allclose(q, est.tip_quaternion, atol=1e-15)

    path = [np.array([s.pose.position.x, s.pose.position.y, s.pose.position.z])
            for s in msgs["backbone"].poses]
    np.testing.assert_allclose(path, np.vstack([np.zeros(3), fk.markers, fk.tip]), atol=1e-15)

    tf = {tr.child_frame_id: tr for tr in msgs["tf"].transforms}
    base, segments, tip = rt.ros_frame_names(p.n_joints)
    assert set(tf) == {rt.URDF_ROOT, *segments, tip}
    assert {tr.header.frame_id for tr in tf.values()} == {base}

    def pose_of(name):
        tr = tf[name].transform
        qi = np.array([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w])
        return np.array([tr.translation.x, tr.translation.y, tr.translation.z]), quaternion_matrix(qi)

    o, R = pose_of(rt.URDF_ROOT)
    np.testing.assert_array_equal(o, 0.0)
    np.testing.assert_array_equal(R, np.eye(3))
    for i, name in enumerate(segments):
        o, R = pose_of(name)
        np.testing.assert_allclose(R, fk.R_up[i + 1], atol=1e-12)
        # D_i: the marker is r below it on the segment's axis, U_i = D_i·Tz(-d) its upper frame
        np.testing.assert_allclose(o - p.rolling_radius * R[:, 2], fk.markers[i], atol=1e-15)
        np.testing.assert_allclose(o - p.d * R[:, 2], fk.o_up[i + 1], atol=1e-15)
    o, R = pose_of(tip)
    np.testing.assert_allclose(o, est.tip, atol=1e-15)
    np.testing.assert_allclose(R, est.tip_rotation, atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(q), est.tip_rotation, atol=1e-12)

    markers = msgs["shape_markers"].markers
    assert [(m.ns, m.id) for m in markers] == [("backbone", 0)] + [("cables", j) for j in range(4)]
    assert all(m.type == rt.Marker.LINE_STRIP for m in markers)
    assert len(markers[0].points) == p.n_joints + 2
    assert all(len(m.points) == 2 * p.n_joints for m in markers[1:])
    # the most tensioned cable is drawn the reddest
    assert int(np.argmax([m.color.r for m in markers[1:]])) == int(np.argmax(est.tensions))

    values = rt.diagnostic_values(msgs["diagnostics"])
    assert msgs["diagnostics"].status[0].level == rt.STATUS_LEVELS[est.status]
    assert values["message"] == est.status
    assert float(values["moment_residual"]) == est.moment_residual
    assert [float(values[f"tension_{j}"]) for j in range(4)] == est.tensions.tolist()
    assert (int(values["input_seq_cable_lengths"]), int(values["input_seq_tip_force"])) == (5, 3)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w), written out independently."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_shape_map_and_estimate_give_the_same_messages(shape):
    p, sh, est = shape
    m = {"t": sh.stamp + 3e-4, "seq": 7, "input_seq": {"cable_lengths": 5, "tip_force": 3},
         "input_t": sh.stamp, "joint_angles": est.joint_angles.tolist(), "tip_position": est.tip.tolist(),
         "tip_quaternion": est.tip_quaternion.tolist(), "markers": est.markers.tolist(),
         "tensions": est.tensions.tolist(), "moment_residual": est.moment_residual,
         "iterations": est.iterations, "solve_time": est.solve_time, "status": est.status,
         "model": "nominal"}
    a = rt.estimate_messages(p, sh)
    b = rt.estimate_messages(p, rt.ShapeFields.from_shape(m))
    assert {k: rt.serialize(v) for k, v in a.items()} == {k: rt.serialize(v) for k, v in b.items()}


def test_only_the_wanted_messages_are_built(shape):
    p, sh, _ = shape
    assert set(rt.estimate_messages(p, sh, frozenset({"joint_states", "tf"}))) == {"joint_states", "tf"}


def test_cable_command_names_in_any_order_with_tensions():
    L = np.array([0.1, 0.2, 0.3, 0.4])
    T = np.array([5.0, 6.0, 7.0, 8.0])
    msg = roundtrip(rt.cable_command_message(123.5, L, T))
    perm = [2, 0, 3, 1]
    msg.name = [msg.name[i] for i in perm]
    msg.position = msg.position[perm]  # a copy: the decoded arrays are read-only
    msg.effort = msg.effort[perm]
    cmd = rt.cable_command_from_joint_state(msg, 9, 0.0)
    np.testing.assert_array_equal(cmd.lengths, L)
    np.testing.assert_array_equal(cmd.tensions, T)
    assert (cmd.seq, cmd.t) == (9, pytest.approx(123.5))
    no_effort = roundtrip(rt.cable_command_message(0.0, L))
    cmd = rt.cable_command_from_joint_state(no_effort, 1, 42.0)
    assert cmd.tensions is None and cmd.t == 42.0  # an unset stamp takes the fallback time


@pytest.mark.parametrize("change, words", [
    (lambda m: setattr(m, "name", ["cable_0", "cable_1", "cable_2", "cable_4"]), "once"),
    (lambda m: setattr(m, "name", ["cable_0", "cable_1", "cable_2"]), "once"),
    (lambda m: setattr(m, "name", ["cable_0", "cable_1", "cable_2", "cable_2"]), "once"),
    (lambda m: setattr(m, "position", m.position[:3]), "one position"),
    (lambda m: setattr(m, "effort", m.effort[:2]), "effort"),
    (lambda m: setattr(m, "position", np.array([0.1, np.nan, 0.3, 0.4])), "finite"),
    (lambda m: setattr(m, "effort", np.array([np.inf, 2.0, 3.0, 4.0])), "finite"),
])
def test_bad_cable_commands_are_rejected(change, words):
    msg = roundtrip(rt.cable_command_message(1.0, [0.1, 0.2, 0.3, 0.4], [1.0, 2.0, 3.0, 4.0]))
    change(msg)
    with pytest.raises(SchemaError, match=words) as info:
        rt.cable_command_from_joint_state(msg, 4, 0.0)
    assert info.value.seq == 4


def test_tip_force_frames():
    for frame in ("base", "tip"):
        msg = roundtrip(rt.tip_force_message(2.0, [0.1, -0.2, 0.3], frame))
        f = rt.tip_force_from_wrench(msg, 3, 0.0)
        assert f.frame == frame and f.seq == 3 and f.t == pytest.approx(2.0)
        np.testing.assert_array_equal(f.force, [0.1, -0.2, 0.3])
    msg = roundtrip(rt.tip_force_message(2.0, [1.0, 0.0, 0.0]))
    msg.header.frame_id = ""
    assert rt.tip_force_from_wrench(msg, 0, 0.0).frame == "base"
    msg.header.frame_id = "world"
    with pytest.raises(SchemaError, match="frame_id"):
        rt.tip_force_from_wrench(msg, 0, 0.0)
    msg.header.frame_id = "tip"
    msg.wrench.force.y = float("nan")
    with pytest.raises(SchemaError, match="finite"):
        rt.tip_force_from_wrench(msg, 0, 0.0)


def test_garbage_is_not_cdr():
    with pytest.raises(SchemaError, match="not CDR"):
        rt.deserialize(b"\x00\x01\x00\x00\xff", rt.JOINT_STATE)
    with pytest.raises(SchemaError, match="not CDR"):
        rt.deserialize(b"", rt.WRENCH_STAMPED)


def test_type_hashes_are_rihs01():
    # the hash rmw_zenoh's design document quotes for std_msgs/msg/String
    assert rt.type_hash("std_msgs/msg/String") == (
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    for _, msgtype in [*rt.RosTopics().outputs().values(), *rt.RosTopics().inputs().values()]:
        h = rt.type_hash(msgtype)
        assert h.startswith("RIHS01_") and len(h) == 7 + 64


def test_time_of_now_roundtrips():
    t = time.time()
    assert abs(rt.stamp_seconds(rt.stamp(t)) - t) < 1e-6


def test_joint_states_and_tf_agree_with_the_urdf(shape):
    """`hrm urdf` read by yourdfpy, driven by our JointState (its names and positions): every
    estimate/segment_i and estimate/tip frame of our TF is the URDF's segment_i and tip link."""
    p, sh, _ = shape
    urdf = yourdfpy.URDF.load(io.StringIO(robot_urdf(p)), build_scene_graph=True, load_meshes=False)
    wanted = rt.estimate_messages(p, sh, frozenset({"joint_states", "tf"}))
    msgs = {k: roundtrip(m) for k, m in wanted.items()}
    js = msgs["joint_states"]
    cfg = dict(zip(js.name, js.position.tolist(), strict=True))
    urdf.update_cfg({k: v for k, v in cfg.items() if k in urdf.actuated_joint_names})
    tf = {tr.child_frame_id: tr.transform for tr in msgs["tf"].transforms}
    _, segments, tip = rt.ros_frame_names(p.n_joints)
    for link, frame in [*((f"segment_{i}", name) for i, name in enumerate(segments, 1)), ("tip", tip)]:
        T = urdf.get_transform(link, rt.URDF_ROOT)
        tr = tf[frame]
        q = np.array([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w])
        o = [tr.translation.x, tr.translation.y, tr.translation.z]
        np.testing.assert_allclose(o, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quaternion_matrix(q), T[:3, :3], atol=1e-12)


def test_fuzzed_ros_inputs_raise_only_schema_errors():
    """Random, corrupted, truncated and huge-length CDR: every outcome is a valid input or a
    SchemaError (what the service turns into an error message), nothing else."""
    rng = np.random.default_rng(10)
    seeds = {rt.JOINT_STATE: rt.serialize(rt.cable_command_message(1.0, [0.1, 0.2, 0.3, 0.4], [1, 2, 3, 4])),
             rt.WRENCH_STAMPED: rt.serialize(rt.tip_force_message(1.0, [0.1, 0.2, 0.3], "tip"))}
    convert = {rt.JOINT_STATE: rt.cable_command_from_joint_state, rt.WRENCH_STAMPED: rt.tip_force_from_wrench}
    outcomes = {"ok": 0, "rejected": 0}
    for i in range(4000):
        msgtype = rt.JOINT_STATE if i % 2 else rt.WRENCH_STAMPED
        b = bytearray(seeds[msgtype])
        kind = i % 4
        if kind == 0:
            b = bytearray(rng.integers(0, 256, rng.integers(0, 80), dtype=np.uint8).tobytes())
        elif kind == 1:
            for _ in range(rng.integers(1, 6)):
                b[rng.integers(0, len(b))] = rng.integers(0, 256)
        elif kind == 2:
            b = b[: rng.integers(0, len(b))]
        else:  # a sequence or string length of ~4 G
            pos = rng.integers(4, len(b) - 4)
            b[pos:pos + 4] = (0xFFFFFFF0).to_bytes(4, "little")
        try:
            convert[msgtype](rt.deserialize(bytes(b), msgtype), 1, 0.0)
            outcomes["ok"] += 1
        except SchemaError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 2000 and sum(outcomes.values()) == 4000
