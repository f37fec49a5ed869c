"""rosbag2 / MCAP: bags hrm writes are ROS 2 bags another decoder reads; bags another writer
wrote (rosbags' own rosbag2 Writer, ROS 2 streams at their own rates) are read and aligned in time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import StoragePlugin, Writer

from clients import bag
from clients.bag import BagTopics, read_bag, sample_at
from clients.cli import main
from service import ros_types as ros
from solver import Estimator, RobotParams, cable_lengths, kinematic_angles

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

T0 = 1.765e9  # epoch seconds, as real header stamps are
TOPICS = BagTopics.of("hrm0")


def lengths_at(t: np.ndarray) -> np.ndarray:
    """Cable commands linear in time (m): interpolation between any two samples is exact."""
    return 0.0607 + np.outer(t - T0, [1e-3, -2e-3, 0.5e-3, 3e-3])


def force_at(t: np.ndarray) -> np.ndarray:
    return np.outer(t - T0, [0.01, -0.2, 0.05])


def tip_at(t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.sin(t - T0), np.cos(t - T0), t - T0]) * 1e-2


def _foreign_bag(path: Path, storage: StoragePlugin = StoragePlugin.MCAP,
                 n_markers: int = 4) -> dict[str, np.ndarray]:
    """A rosbag2 directory written by rosbags' own Writer (MCAP or sqlite3 storage) with typical ROS 2
    streams: commands 100 Hz (with tensions), force 50 Hz, tracker tip 30 Hz and markers
    30 Hz, each with header stamps, received (log time) 3 ms later, the tracker starting
    before the commands; one malformed command; the force silent for 1 s."""
    ts = ros.TYPESTORE
    t_cmd = T0 + 0.2 + np.arange(200) / 100.0
    t_force = T0 + 0.205 + np.arange(100) / 50.0
    t_force = t_force[(t_force < T0 + 1.0) | (t_force > T0 + 2.0)]  # a silence
    t_tip = T0 + 0.1 + 0.0071 + np.arange(60) / 30.0  # starts before the first command
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {role: w.add_connection(topic, typ, typestore=ts) for role, topic, typ in (
            ("cmd", TOPICS.cable_lengths, ros.JOINT_STATE),
            ("force", TOPICS.tip_force, ros.WRENCH_STAMPED),
            ("tip", TOPICS.tip_measured, bag.POINT_STAMPED),
            ("markers", TOPICS.markers_measured, bag.POSE_ARRAY),
            ("other", "/camera/info", "std_msgs/msg/String"))}
        msgs = []
        for t, L in zip(t_cmd, lengths_at(t_cmd), strict=True):
            msgs.append((t, "cmd", ros.cable_command_message(t, L[[2, 0, 3, 1]], L[[2, 0, 3, 1]] * 100)))
        for m in msgs:  # the names in another order than cable_0..3: the reader maps them by name
            m[2].name = ["cable_2", "cable_0", "cable_3", "cable_1"]
        bad = ros.cable_command_message(T0 + 0.5005, np.zeros(4))
        bad.name = ["a", "b", "c", "d"]
        msgs.append((T0 + 0.5005, "cmd", bad))
        msgs += [(t, "force", ros.tip_force_message(t, F))
                 for t, F in zip(t_force, force_at(t_force), strict=True)]
        for t, p in zip(t_tip, tip_at(t_tip), strict=True):
            msgs.append((t, "tip", bag.tip_measured_message(t, p)))
            m = np.tile(p, (n_markers, 1)) * np.arange(1, n_markers + 1)[:, None]
            m[1] = np.nan if t > T0 + 1.5 else m[1]  # a marker out of view
            msgs.append((t + 0.0004, "markers", bag.markers_measured_message(t + 0.0004, m)))
        msgs.append((T0 + 0.3, "other", ts.types["std_msgs/msg/String"](data="not ours")))
        for t, role, msg in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[role], round((t + 0.003) * 1e9), ts.serialize_cdr(msg, msg.__msgtype__))
    return {"cmd": t_cmd, "force": t_force, "tip": t_tip}


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_bag_from_another_writer_is_aligned_at_the_measurement_times(tmp_path: Path, storage) -> None:
    times = _foreign_bag(tmp_path / "ros_bag", storage)
    rec, how = read_bag(tmp_path / "ros_bag", TOPICS)
    # one sample per tip message after the first command; the 3 before it are dropped
    expected_t = times["tip"][times["tip"] >= times["cmd"][0]]
    assert len(expected_t) == len(times["tip"]) - 3
    np.testing.assert_array_equal(rec.t, expected_t)  # the header stamps, not the log times
    # commands and force are linear in time, so interpolating them at the tip times is exact
    np.testing.assert_allclose(rec.L, lengths_at(rec.t), atol=1e-9, rtol=0)  # stamps: ns
    np.testing.assert_allclose(rec.T, lengths_at(rec.t) * 100, atol=1e-7, rtol=0)
    np.testing.assert_allclose(rec.tip, tip_at(rec.t), atol=1e-15)
    # across the force's 1 s silence the last force holds (a publisher that sends on change)
    silent = (rec.t > T0 + 1.0) & (rec.t < T0 + 2.0)
    last = times["force"][times["force"] < T0 + 1.0][-1]
    np.testing.assert_allclose(rec.F[silent], np.tile(force_at(np.array([last])), (silent.sum(), 1)),
                               atol=1e-12)
    np.testing.assert_allclose(rec.F[~silent], force_at(rec.t[~silent]), atol=1e-7, rtol=0)
    # markers, stamped 0.4 ms after the tip, matched to it; the one out of view is NaN
    assert rec.markers.shape == (len(rec), 4, 3)
    np.testing.assert_allclose(rec.markers[:, 2], 3 * tip_at(rec.t), atol=1e-15)
    assert np.isnan(rec.markers[rec.t > T0 + 1.5, 1]).all() and np.isfinite(rec.markers[:, [0, 2, 3]]).all()
    # and it says what it did
    d = how.details
    assert d["samples"] == len(rec) and d["dropped"]["before_first_command"] == 3
    assert d["streams"]["cable_lengths"]["rejected"] == 1
    assert d["streams"]["cable_lengths"]["rate_hz"] == pytest.approx(100, rel=0.01)
    assert d["streams"]["tip_measured"]["rate_hz"] == pytest.approx(30, rel=0.01)
    assert 0 < d["interpolated"]["tip_force"] < d["interpolated"]["cable_lengths"] == len(rec)
    assert "interpolated linearly" in how.text and "3 before the first command" in how.text
    assert "1 rejected" in how.text and "cable_0" in how.text


def test_the_mcap_file_inside_a_bag_directory_reads_the_same(tmp_path: Path) -> None:
    _foreign_bag(tmp_path / "ros_bag")
    a, _ = read_bag(tmp_path / "ros_bag", TOPICS)
    b, _ = read_bag(tmp_path / "ros_bag" / "ros_bag.mcap", TOPICS)
    for name in ("t", "L", "F", "tip", "T"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_sample_at_interpolates_holds_and_knows_before() -> None:
    s = bag.Stream("/x", ros.JOINT_STATE, np.array([0.0, 1.0, 2.0, 30.0]),
                   np.array([[0.0], [1.0], [4.0], [5.0]]))
    at = np.array([-1.0, 0.0, 0.5, 1.5, 10.0, 31.0])
    v, interp, before = sample_at(s, at)
    assert np.isnan(v[0, 0]) and before.tolist() == [True, False, False, False, False, False]
    assert v[1:, 0].tolist() == [0.0, 0.5, 2.5, 4.0, 5.0]  # 2 -> 30 is a silence: 4 holds
    assert interp.tolist() == [False, False, True, True, False, False]
    held, interp, _ = sample_at(s, at, interpolate=False)  # the newest message at or before
    assert held[1:, 0].tolist() == [0.0, 0.0, 1.0, 4.0, 5.0] and not interp.any()


def test_topics_options_and_errors(tmp_path: Path) -> None:
    t = BagTopics.of("robot_a", ["tip_measured=/tracker/tip", "tip_force=ft_sensor/wrench"])
    assert (t.cable_lengths, t.tip_measured, t.tip_force) == (
        "/robot_a/cable_lengths", "/tracker/tip", "/ft_sensor/wrench")
    with pytest.raises(ValueError, match="ROLE=TOPIC"):
        BagTopics.of("", ["tip=/x"])
    _foreign_bag(tmp_path / "ros_bag")
    with pytest.raises(ValueError, match=r"no cable commands on /other/cable_lengths.*/hrm0/cable_lengths"):
        read_bag(tmp_path / "ros_bag", BagTopics.of("other"))
    with pytest.raises(ValueError, match="is sensor_msgs/msg/JointState, expected"):
        read_bag(tmp_path / "ros_bag", BagTopics.of("hrm0", [f"tip_measured={TOPICS.cable_lengths}"]))
    bad = ros.cable_command_message(T0, np.zeros(4))
    bad.name = ["x"] * 4
    bag.write_messages(tmp_path / "bad.mcap", [(T0, TOPICS.cable_lengths, bad)])
    with pytest.raises(ValueError, match="no valid cable_lengths message on /hrm0/cable_lengths: 1 rejected"):
        read_bag(tmp_path / "bad.mcap", TOPICS)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match="not a readable rosbag2/MCAP"):
        read_bag(junk, TOPICS)


def test_tip_frame_forces_are_refused_for_the_diagnosis(tmp_path: Path) -> None:
    msgs = [(T0 + k / 10, TOPICS.cable_lengths, ros.cable_command_message(T0 + k / 10, np.full(4, 0.06)))
            for k in range(5)]
    msgs += [(T0, TOPICS.tip_force, ros.tip_force_message(T0, np.zeros(3), "tip")),
             (T0 + 0.25, TOPICS.tip_measured, bag.tip_measured_message(T0 + 0.25, np.zeros(3)))]
    bag.write_messages(tmp_path / "b.mcap", msgs)
    with pytest.raises(ValueError, match="tip-frame forces"):
        read_bag(tmp_path / "b.mcap", TOPICS)


def test_hrm_bags_decode_with_another_ros2_decoder(tmp_path: Path) -> None:
    """What `hrm record` writes (mcap + rosbags CDR) decoded by mcap_ros2's own CDR decoder."""
    p = RobotParams()
    L = cable_lengths(p, kinematic_angles(p, 0.6, 0.2))
    est = Estimator(p).update(L, np.array([0.0, -0.1, 0.0]))
    shape = ros.ShapeFields.from_estimate(T0 + 0.01, 7, est, (3, 2), "nominal")
    out = ros.RosTopics("hrm0").outputs()
    msgs = [(T0, TOPICS.cable_lengths, ros.cable_command_message(T0, L, np.full(4, 5.0))),
            (T0, TOPICS.tip_force, ros.tip_force_message(T0, np.array([0.0, -0.1, 0.0]))),
            (T0 + 0.02, TOPICS.tip_measured, bag.tip_measured_message(T0 + 0.02, est.tip)),
            (T0 + 0.02, TOPICS.markers_measured, bag.markers_measured_message(T0 + 0.02, est.markers))]
    msgs += [(T0 + 0.01, out[k][0], m) for k, m in ros.estimate_messages(p, shape).items()]
    assert bag.write_messages(tmp_path / "hrm.mcap", msgs) == 10
    with open(tmp_path / "hrm.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        got = {ch.topic: (sc.name, sc.encoding, ch.message_encoding, m.log_time, m.publish_time, d)
               for sc, ch, m, d in reader.iter_decoded_messages()}
    assert set(got) == {t for _, t, _ in msgs}
    for _, topic, msg in msgs:
        assert got[topic][:3] == (msg.__msgtype__, "ros2msg", "cdr")
    cmd = got[TOPICS.cable_lengths][5]
    assert list(cmd.name) == list(ros.CABLE_NAMES) and list(cmd.position) == L.tolist()
    assert got[TOPICS.cable_lengths][4] == round(T0 * 1e9)  # publish time = the header stamp
    js = got[out["joint_states"][0]][5]
    assert list(js.position) == np.repeat(est.joint_angles / 2, 2).tolist()
    pose = got[out["tip_pose"][0]][5].pose.position
    assert [pose.x, pose.y, pose.z] == pytest.approx(est.tip.tolist(), abs=1e-15)
    marks = got[TOPICS.markers_measured][5]
    assert [[q.position.x, q.position.y, q.position.z] for q in marks.poses] == est.markers.tolist()
    assert got[TOPICS.tip_measured][5].header.frame_id == bag.TRACKER_FRAME


def test_cli_help_explains_bags(capsys) -> None:
    for cmd in ("record", "replay", "diagnose"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = capsys.readouterr().out
        assert ".mcap" in out and "--ros-namespace" in out
    assert "--topics" in out and "tip_measured" in out


def test_a_bag_with_markers_only_and_no_force(tmp_path: Path) -> None:
    """Without a tip topic the markers set the samples (tip NaN); without a force topic F = 0."""
    t_cmd = T0 + np.arange(20) / 100.0
    t_m = T0 + 0.0123 + np.arange(5) / 30.0
    msgs = [(t, TOPICS.cable_lengths, ros.cable_command_message(t, L))
            for t, L in zip(t_cmd, lengths_at(t_cmd), strict=True)]
    markers = np.arange(5 * 6 * 3, dtype=float).reshape(5, 6, 3) * 1e-3
    msgs += [(t, TOPICS.markers_measured, bag.markers_measured_message(t, m))
             for t, m in zip(t_m, markers, strict=True)]
    bag.write_messages(tmp_path / "m.mcap", msgs)
    rec, how = read_bag(tmp_path / "m.mcap", TOPICS)
    np.testing.assert_array_equal(rec.t, t_m)
    np.testing.assert_array_equal(rec.markers, markers)
    assert np.isnan(rec.tip).all() and not rec.F.any() and rec.T is None
    np.testing.assert_allclose(rec.L, lengths_at(t_m), atol=1e-9, rtol=0)
    assert "one sample per markers_measured message" in how.text and "the force is zero" in how.text


def test_the_hrm_command_loads_rosbags_only_for_a_bag() -> None:
    import subprocess
    import sys
    code = ("import sys, clients.cli; clients.cli.build_parser(); "
            "print('rosbags' in sys.modules, 'clients.bag' in sys.modules, 'mcap' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False", "False"]
