"""`hrm urdf`: the URDF's kinematics, read by an independent URDF library (yourdfpy), equal SPEC §2's."""

import io
import subprocess
import sys
from xml.etree import ElementTree as ET

import numpy as np
import pytest
import yourdfpy
from scipy.spatial.transform import Rotation

from clients.cli import main
from clients.urdf import robot_urdf
from service import ros_types as ros
from service.ros_types import URDF_ROOT, ros_joint_names
from solver import Estimator, RobotParams, cable_lengths, forward_kinematics, kinematic_angles

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

RNG = np.random.default_rng(10)


def _load(text: str) -> yourdfpy.URDF:
    return yourdfpy.URDF.load(io.StringIO(text), build_scene_graph=True, load_meshes=False)


@pytest.mark.parametrize("n", [10, 20])
def test_forward_kinematics_equal_the_solvers(n):
    p = RobotParams(n_joints=n, tip_offset=12e-3, rolling_radius=6.5e-3)
    urdf = _load(robot_urdf(p))
    assert urdf.validate(), urdf.errors
    # the library sees one actuated joint per rolling joint: the b halves follow by their mimic
    assert urdf.actuated_joint_names == ros_joint_names(n)[0::2]
    # and its revolutes are the joints the estimator's joint_states topic names
    assert [j for j in urdf.joint_names if urdf.joint_map[j].type == "revolute"] == ros_joint_names(n)
    for trial in range(5):
        theta = RNG.uniform(-p.joint_limit, p.joint_limit, n)
        if trial == 0:
            theta = np.where(RNG.random(n) < 0.5, -p.joint_limit, p.joint_limit)  # at the limits
        urdf.update_cfg({f"joint_{i}_a": theta[i - 1] / 2 for i in range(1, n + 1)})
        fk = forward_kinematics(p, theta)
        T = urdf.get_transform("tip", "segment_0")
        assert np.abs(T[:3, 3] - fk.tip).max() < 1e-12
        assert np.abs(T[:3, :3] - fk.tip_rotation).max() < 1e-12
        for i in range(1, n + 1):
            M = urdf.get_transform(f"marker_{i}", "segment_0")
            assert np.abs(M[:3, 3] - fk.markers[i - 1]).max() < 1e-12, f"marker {i}"
            # segment i's frame is {i_down} = D_i = U_i·Tz(d), as the ROS tf topic's estimate/segment_i
            S = urdf.get_transform(f"segment_{i}", "segment_0")
            assert np.abs(S[:3, 3] - (fk.o_up[i] + p.d * fk.R_up[i][:, 2])).max() < 1e-12
            assert np.abs(S[:3, :3] - fk.R_up[i]).max() < 1e-12
            if i < n:  # its cylinder is centred between its contact points, at its centre of mass
                centre = S @ urdf.link_map[f"segment_{i}"].visuals[0].origin[:, 3]
                assert np.abs(centre[:3] - fk.com[i - 1]).max() < 1e-12


def test_the_ros_topics_draw_this_urdf():
    """joint_states set in the URDF put every link where the tf topic's estimate frames are."""
    p = RobotParams()
    urdf = _load(robot_urdf(p))
    est = Estimator(p).update(cable_lengths(p, kinematic_angles(p, 0.9, -0.4)), np.array([0.0, 0.05, 0.0]))
    msgs = ros.estimate_messages(p, ros.ShapeFields.from_estimate(1.0, 0, est, (0, 0), "nominal"))
    js = msgs["joint_states"]
    urdf.update_cfg({name: q for name, q in zip(js.name, js.position, strict=True)
                     if name in urdf.actuated_joint_names})
    tf = {x.child_frame_id: x for x in msgs["tf"].transforms}
    assert tf[URDF_ROOT].header.frame_id == ros.BASE_FRAME
    _, segments, tip = ros.ros_frame_names(p.n_joints)
    for link, frame in [*((f"segment_{i + 1}", s) for i, s in enumerate(segments)), ("tip", tip)]:
        T = urdf.get_transform(link, URDF_ROOT)
        tr = tf[frame].transform
        assert np.abs(T[:3, 3] - [tr.translation.x, tr.translation.y, tr.translation.z]).max() < 1e-12
        q = [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]
        assert np.abs(T[:3, :3] - Rotation.from_quat(q).as_matrix()).max() < 1e-12, frame


def test_straight_pose_and_limits():
    p = RobotParams()
    urdf = _load(robot_urdf(p))
    urdf.update_cfg(np.zeros(p.n_joints))
    assert urdf.get_transform("tip", "segment_0")[:3, 3] == pytest.approx([0, 0, p.straight_tip_z], abs=1e-15)
    for name in ros_joint_names(p.n_joints):
        limit = urdf.joint_map[name].limit
        assert limit.lower == -p.joint_limit / 2 and limit.upper == p.joint_limit / 2
        assert urdf.joint_map[name].axis.tolist() == ([1, 0, 0] if int(name.split("_")[1]) % 2 else [0, 1, 0])


def test_urdf_is_valid_xml_with_unique_names_and_masses():
    p = RobotParams(n_joints=4, segment_mass=2e-4, tip_mass=1e-3, gravity=(0, -9.81, 0))
    root = ET.fromstring(robot_urdf(p, name="snake", body_radius=2e-3))
    assert root.tag == "robot" and root.get("name") == "snake"
    links = [e.get("name") for e in root.iter("link")]
    joints = [e.get("name") for e in root.iter("joint")]
    assert len(set(links)) == len(links) and len(set(joints)) == len(joints)
    assert len(set(links) & set(joints)) == 0
    assert {"segment_0", "segment_4", "tip", "marker_1", "marker_4", "contact_1"} <= set(links)
    # a tree: every link but the root is the child of exactly one joint
    children = [e.find("child").get("link") for e in root.iter("joint")]
    assert sorted(children) == sorted(set(links) - {"segment_0"})
    masses = {e.get("name"): float(e.find("inertial/mass").get("value"))
              for e in root.iter("link") if e.find("inertial") is not None}
    assert masses == {**{f"segment_{i}": 2e-4 for i in range(5)}, "tip": 1e-3}
    inertia = root.find("link[@name='segment_2']/inertial/inertia")
    assert float(inertia.get("izz")) == pytest.approx(2e-4 * 2e-3**2 / 2)
    assert float(inertia.get("ixx")) == pytest.approx(2e-4 * (3 * 2e-3**2 + p.segment_height**2) / 12)
    radii = {float(c.get("radius")) for c in root.iter("cylinder")}
    assert radii == {2e-3}
    # the default robot is massless: no inertial element at all
    assert next(ET.fromstring(robot_urdf(RobotParams())).iter("inertial"), None) is None


def test_cli_writes_the_urdf_of_a_robot_file(tmp_path, capsys):
    robot = tmp_path / "robot.toml"
    robot.write_text("n_joints = 6\nrolling_radius = 6e-3\n")
    assert main(["urdf", str(robot)]) == 0
    text = capsys.readouterr().out
    assert text == robot_urdf(RobotParams.from_toml(robot))
    assert len(_load(text).actuated_joint_names) == 6
    out = tmp_path / "robot.urdf"
    assert main(["urdf", str(robot), "-o", str(out)]) == 0
    assert out.read_text() == text
    robot.write_text("n_joints = 5\n")
    assert main(["urdf", str(robot)]) == 2
    assert "n_joints must be even" in capsys.readouterr().err


def test_help_explains():
    out = subprocess.run([sys.executable, "-m", "clients.cli", "urdf", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for words in ("joint_{i}_a", "mimic", "segment_{i}", "marker_{i}", "tip", "--body-radius"):
        assert words in out
