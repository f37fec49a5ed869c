"""ROS 2 messages of the estimator: topic names, types and pure conversions (no Zenoh).

Everything a ROS 2 user sees of the estimator is defined here once: the topic names
(`RosTopics`), the message type of each, the joint and frame names (`ros_joint_names`,
`ros_frame_names`) and the conversions

    estimate (solver.sqp.Estimate or an `estimate/shape` map) ─► `estimate_messages`
        joint_states   sensor_msgs/msg/JointState     joint_{i}_a, joint_{i}_b = θ_i/2 (rad)
        tip_pose       geometry_msgs/msg/PoseStamped  tip position (m) and orientation, frame "base"
        backbone       nav_msgs/msg/Path              base, the n markers, the tip (frame "base")
        shape_markers  visualization_msgs/msg/MarkerArray  backbone and the 4 cables (by tension)
        tf             tf2_msgs/msg/TFMessage         base -> segment_0 (identity), base ->
                                                      estimate/segment_1..n, base -> estimate/tip
        diagnostics    diagnostic_msgs/msg/DiagnosticArray  status, residual, tensions, seq

    ROS inputs ─► the service's own input messages (validated as the msgpack ones are)
        cable_lengths  sensor_msgs/msg/JointState     names cable_0..cable_3, position = path
                                                      length (m), optional effort = tensions (N)
        tip_force      geometry_msgs/msg/WrenchStamped  force (N); frame_id "base" or "" = base
                                                      frame, "tip" = tip frame; torque ignored

Payloads are CDR (little-endian, the ROS 2 default) serialised by `rosbags` with the ROS 2
Jazzy message definitions (`TYPESTORE`); `type_hash` gives each type's RIHS01 hash.
Times are `builtin_interfaces/Time` stamps of the message time t (s since the UNIX epoch).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from solver.kinematics import forward_kinematics
from solver.params import RobotParams

from . import schema
from .schema import CableCommand, SchemaError, TipForce
from .viz import backbone_points, cable_paths, rotation_quaternions, tension_colours

#: the ROS 2 distribution whose message definitions (and so CDR layouts and hashes) are used
ROS_DISTRO = "jazzy"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"

#: frame names: the robot base (SPEC §2 base frame {s} = {0_up}), the tip
BASE_FRAME = "base"
TIP_FRAME = "tip"
#: the root link of `hrm urdf` ({0_up}): the TF joins it to BASE_FRAME by an identity
URDF_ROOT = "segment_0"
#: names of the four cables in a cable-command JointState, in cable order j = 0..3
CABLE_NAMES = ("cable_0", "cable_1", "cable_2", "cable_3")
#: the ROS frame_id of each tip-force frame ("" is the base frame, as an unset frame_id)
FORCE_FRAMES = {"": "base", BASE_FRAME: "base", TIP_FRAME: "tip"}
#: diagnostic level of each estimate status
STATUS_LEVELS = {"ok": 0, "not_converged": 1, "degraded": 2}  # OK, WARN, ERROR

_t = TYPESTORE.types
Time, Header = _t["builtin_interfaces/msg/Time"], _t["std_msgs/msg/Header"]
Duration = _t["builtin_interfaces/msg/Duration"]
Point, Quaternion, Vector3 = (_t["geometry_msgs/msg/Point"], _t["geometry_msgs/msg/Quaternion"],
                              _t["geometry_msgs/msg/Vector3"])
Pose, Transform = _t["geometry_msgs/msg/Pose"], _t["geometry_msgs/msg/Transform"]
TransformStamped, Wrench = _t["geometry_msgs/msg/TransformStamped"], _t["geometry_msgs/msg/Wrench"]
ColorRGBA = _t["std_msgs/msg/ColorRGBA"]
Marker = _t["visualization_msgs/msg/Marker"]
KeyValue, DiagnosticStatus = _t["diagnostic_msgs/msg/KeyValue"], _t["diagnostic_msgs/msg/DiagnosticStatus"]
MESH_FILE = _t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8))
NO_TEXTURE = _t["sensor_msgs/msg/CompressedImage"](
    header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), format="",
    data=np.zeros(0, dtype=np.uint8))


def ros_joint_names(n: int) -> list[str]:
    """URDF/JointState joint names of an n-joint robot: rolling joint i (1..n) is the two
    half-angle revolutes `joint_{i}_a` and `joint_{i}_b`, each turning θ_i/2."""
    return list(_joint_names(n))


@lru_cache(maxsize=8)
def _joint_names(n: int) -> tuple[str, ...]:
    return tuple(f"joint_{i}_{half}" for i in range(1, n + 1) for half in ("a", "b"))


def ros_frame_names(n: int) -> tuple[str, list[str], str]:
    """The estimate's TF frames: the base, `estimate/segment_1..n` and `estimate/tip`.

    `estimate/segment_{i}` is {i_down} = D_i (SPEC §2: the centre of segment i's lower
    rolling surface, the pose of `hrm urdf`'s link `segment_{i}`), `estimate/tip` the tip
    point with the tip orientation (the pose of its link `tip`).  They are named apart from
    the URDF's links so that robot_state_publisher's tree and this one never give one frame
    two parents; the TF also holds base -> segment_0 (identity), which hangs the URDF's tree
    on the base, so both show side by side and coincide.
    """
    return BASE_FRAME, [f"estimate/segment_{i}" for i in range(1, n + 1)], "estimate/tip"


@dataclass(frozen=True)
class RosTopics:
    """The ROS 2 topic names, fully qualified under `namespace` ("" or "/" = none)."""

    namespace: str = ""

    def __post_init__(self) -> None:
        ns = self.namespace.strip("/")
        if ns and not all(p and (p[0].isalpha() or p[0] == "_") and
                          all(c.isalnum() or c == "_" for c in p) for p in ns.split("/")):
            raise ValueError(f"ROS namespace must be /-separated tokens of letters, digits and "
                             f"underscores, not starting with a digit, got {self.namespace!r}")
        object.__setattr__(self, "namespace", f"/{ns}" if ns else "")

    def name(self, relative: str) -> str:
        """The fully qualified name of `relative` under the namespace."""
        return f"{self.namespace}/{relative}"

    # -- out --------------------------------------------------------------------------------
    @property
    def joint_states(self) -> str:
        return self.name("joint_states")

    @property
    def tip_pose(self) -> str:
        return self.name("tip_pose")

    @property
    def backbone(self) -> str:
        return self.name("backbone")

    @property
    def shape_markers(self) -> str:
        return self.name("shape_markers")

    @property
    def tf(self) -> str:
        return self.name("tf")

    @property
    def diagnostics(self) -> str:
        return self.name("diagnostics")

    # -- in ---------------------------------------------------------------------------------
    @property
    def cable_lengths(self) -> str:
        return self.name("cable_lengths")

    @property
    def tip_force(self) -> str:
        return self.name("tip_force")

    def outputs(self) -> dict[str, tuple[str, str]]:
        """Per output (the keys of `estimate_messages`): (topic name, message type)."""
        return {"joint_states": (self.joint_states, JOINT_STATE),
                "tip_pose": (self.tip_pose, POSE_STAMPED),
                "backbone": (self.backbone, PATH),
                "shape_markers": (self.shape_markers, MARKER_ARRAY),
                "tf": (self.tf, TF_MESSAGE),
                "diagnostics": (self.diagnostics, DIAGNOSTIC_ARRAY)}

    def inputs(self) -> dict[str, tuple[str, str]]:
        """Per input (named as the msgpack inputs): (topic name, message type)."""
        return {"cable_lengths": (self.cable_lengths, JOINT_STATE),
                "tip_force": (self.tip_force, WRENCH_STAMPED)}


def type_hash(msgtype: str) -> str:
    """RIHS01 type hash of a message type, e.g. `RIHS01_df668c74...` for std_msgs/msg/String."""
    return TYPESTORE.hash_rihs01(msgtype)


def serialize(msg: Any) -> bytes:
    """CDR bytes (with the little-endian encapsulation header) of a message object."""
    return bytes(TYPESTORE.serialize_cdr(msg, msg.__msgtype__))


def deserialize(payload: bytes, msgtype: str) -> Any:
    """The message object of CDR bytes; SchemaError if they are not a `msgtype`."""
    try:
        return TYPESTORE.deserialize_cdr(payload, msgtype)
    except Exception as exc:  # rosbags raises several types on truncated or garbage CDR
        raise SchemaError(f"payload is not CDR of {msgtype}: {type(exc).__name__}: {exc}") from None


# -- time ---------------------------------------------------------------------------------
def stamp(t: float) -> Any:
    """builtin_interfaces/Time of t (s since the UNIX epoch), nanosecond resolution."""
    ns = round(t * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_seconds(s: Any) -> float:
    """t (s) of a builtin_interfaces/Time."""
    return s.sec + s.nanosec * 1e-9


def _header(t: float, frame_id: str = BASE_FRAME) -> Any:
    return Header(stamp=stamp(t), frame_id=frame_id)


# -- estimate -> ROS ----------------------------------------------------------------------
@dataclass(frozen=True)
class ShapeFields:
    """What the ROS outputs show of one estimate (SI units): the fields of SPEC §5's
    `estimate/shape`, from `from_estimate` (in the service) or `from_shape` (a decoded map).

    `stamp` is the time the estimate is of: its `input_t`, the t of the newest input it used
    (s since the epoch); every ROS header carries it, so a TF lookup at a command's time
    finds the shape that command produced.  `seq` is the estimate's own seq.
    """

    stamp: float
    seq: int
    input_seq: tuple[int, int]
    joint_angles: np.ndarray
    tip: np.ndarray
    tip_quaternion: np.ndarray
    tensions: np.ndarray
    moment_residual: float
    iterations: int
    solve_time: float
    status: str
    model_name: str  # the wire field `model`

    @classmethod
    def from_estimate(cls, input_t: float, seq: int, est: Any, input_seq: tuple[int, int],
                      model_name: str) -> ShapeFields:
        """From a `solver.sqp.Estimate` of the inputs `input_seq` (newest t `input_t`)."""
        return cls(input_t, seq, input_seq, est.joint_angles, est.tip, est.tip_quaternion,
                   np.asarray(est.tensions, dtype=float),
                   float(est.moment_residual), int(est.iterations), float(est.solve_time),
                   est.status, model_name)

    @classmethod
    def from_shape(cls, shape: dict[str, Any]) -> ShapeFields:
        """From a decoded `estimate/shape` map (`schema.decode_shape`)."""
        s = shape["input_seq"]
        return cls(float(shape["input_t"]), int(shape["seq"]), (int(s["cable_lengths"]), int(s["tip_force"])),
                   np.asarray(shape["joint_angles"], dtype=float),
                   np.asarray(shape["tip_position"], dtype=float),
                   np.asarray(shape["tip_quaternion"], dtype=float),
                   np.asarray(shape["tensions"], dtype=float), float(shape["moment_residual"]),
                   int(shape["iterations"]), float(shape["solve_time"]), shape["status"],
                   shape["model"])


def _pose(p: list[float], q: list[float]) -> Any:
    """geometry_msgs/Pose of a position [x, y, z] and a quaternion [x, y, z, w] (floats)."""
    return Pose(position=Point(x=p[0], y=p[1], z=p[2]),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _points(P: np.ndarray) -> list[Any]:
    return [Point(x=x, y=y, z=z) for x, y, z in P.tolist()]


def _color(rgb: np.ndarray) -> Any:
    r, g, b = (np.asarray(rgb, dtype=float) / 255.0).tolist()
    return ColorRGBA(r=r, g=g, b=b, a=1.0)


def _line_strip(t: float, ident: int, ns: str, points: np.ndarray, width: float, rgb: np.ndarray) -> Any:
    return Marker(
        header=_header(t), ns=ns, id=ident, type=Marker.LINE_STRIP, action=Marker.ADD,
        pose=_pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
        scale=Vector3(x=width, y=0.0, z=0.0), color=_color(rgb),
        lifetime=Duration(sec=0, nanosec=0), frame_locked=False, points=_points(points),
        colors=[], texture_resource="", texture=NO_TEXTURE, uv_coordinates=[], text="",
        mesh_resource="", mesh_file=MESH_FILE, mesh_use_embedded_materials=False)


def joint_state(t: float, joint_angles: np.ndarray) -> Any:
    """sensor_msgs/JointState of joint angles θ (n,) rad: both halves carry θ_i/2."""
    n = len(joint_angles)
    half = np.repeat(0.5 * np.asarray(joint_angles, dtype=float), 2)
    return _t[JOINT_STATE](header=_header(t, ""), name=ros_joint_names(n), position=half,
                           velocity=np.zeros(0), effort=np.zeros(0))


def joint_angles_from_joint_state(msg: Any, n: int) -> np.ndarray:
    """θ (n,) rad of an estimate's JointState: the sum of each rolling joint's two halves."""
    pos = dict(zip(msg.name, np.asarray(msg.position, dtype=float).tolist(), strict=True))
    return np.array([pos[f"joint_{i}_a"] + pos[f"joint_{i}_b"] for i in range(1, n + 1)])


def estimate_messages(params: RobotParams, shape: ShapeFields,
                      which: frozenset[str] | None = None) -> dict[str, Any]:
    """The ROS messages of one estimate, keyed as `RosTopics.outputs()` (all of them, or
    those in `which`).  Every header is stamped with `shape.stamp`; frames are named
    by `ros_frame_names`, positions in m, orientations as unit quaternions (x, y, z, w)."""
    want = frozenset(RosTopics().outputs()) if which is None else which
    t = shape.stamp
    out: dict[str, Any] = {}
    if "joint_states" in want:
        out["joint_states"] = joint_state(t, shape.joint_angles)
    if "tip_pose" in want:
        pose = _pose(shape.tip.tolist(), shape.tip_quaternion.tolist())
        out["tip_pose"] = _t[POSE_STAMPED](header=_header(t), pose=pose)
    if "diagnostics" in want:
        out["diagnostics"] = diagnostics(shape)
    if not want & {"backbone", "shape_markers", "tf"}:
        return out
    fk = forward_kinematics(params, shape.joint_angles)
    q_up = rotation_quaternions(fk.R_up)  # (n+1, 4): {0_up} = base .. {n_up}
    base, segments, tip = ros_frame_names(params.n_joints)
    if "backbone" in want:
        points = np.vstack([fk.o_up[:1], fk.markers, fk.tip[None]]).tolist()
        quats = np.vstack([q_up[:1], q_up[1:], q_up[-1:]]).tolist()
        out["backbone"] = _t[PATH](header=_header(t), poses=[
            _t[POSE_STAMPED](header=_header(t), pose=_pose(p, q))
            for p, q in zip(points, quats, strict=True)])
    if "shape_markers" in want:
        rated = params.cable_rated_tension
        colours = tension_colours(shape.tensions, rated)
        backbone_colour = tension_colours(np.array([shape.tensions.max()]), rated)[0]
        markers = [_line_strip(t, 0, "backbone", backbone_points(fk), 1e-3, backbone_colour)]
        markers += [_line_strip(t, j, "cables", path, 3e-4, colours[j])
                    for j, path in enumerate(cable_paths(params, fk))]
        out["shape_markers"] = _t[MARKER_ARRAY](markers=markers)
    if "tf" in want:
        D = fk.o_up[1:] + params.d * fk.R_up[1:, :, 2]  # D_i = U_i·Tz(d)
        origins = np.vstack([np.zeros(3), D, fk.tip]).tolist()
        quats = np.vstack([[0.0, 0.0, 0.0, 1.0], q_up[1:], q_up[-1:]]).tolist()
        header = _header(t, base)  # one header object serves every transform (same stamp, frame)
        out["tf"] = _t[TF_MESSAGE](transforms=[
            TransformStamped(header=header, child_frame_id=name, transform=Transform(
                translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
            for name, (x, y, z), (qx, qy, qz, qw) in zip([URDF_ROOT, *segments, tip], origins, quats,
                                                         strict=True)])
    return out


def diagnostics(shape: ShapeFields, hardware_id: str = "") -> Any:
    """diagnostic_msgs/DiagnosticArray with one status: level OK / WARN / ERROR for the
    estimate status ok / not_converged / degraded, message = the status, and values
    (text, SI units): seq, input_seq_cable_lengths, input_seq_tip_force, moment_residual
    (N·m), iterations, solve_time (s), tension_0..3 (N), model."""
    values = {"seq": shape.seq, "input_seq_cable_lengths": shape.input_seq[0],
              "input_seq_tip_force": shape.input_seq[1],
              "moment_residual": repr(shape.moment_residual), "iterations": shape.iterations,
              "solve_time": repr(shape.solve_time),
              **{f"tension_{j}": repr(float(x)) for j, x in enumerate(shape.tensions)},
              "model": shape.model_name}
    status = DiagnosticStatus(
        level=STATUS_LEVELS[shape.status], name="hrm_estimator", message=shape.status,
        hardware_id=hardware_id, values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    return _t[DIAGNOSTIC_ARRAY](header=_header(shape.stamp, ""), status=[status])


def diagnostic_values(msg: Any) -> dict[str, str]:
    """The key/value pairs of a DiagnosticArray's first status, plus its `message`."""
    st = msg.status[0]
    return {"message": st.message, **{kv.key: kv.value for kv in st.values}}


# -- service inputs <-> ROS ---------------------------------------------------------------
def cable_command_message(t: float, lengths: np.ndarray, tensions: np.ndarray | None = None) -> Any:
    """A cable command as sensor_msgs/JointState: names cable_0..3, position = path lengths
    (m), effort = measured tensions (N) or empty."""
    effort = np.zeros(0) if tensions is None else np.asarray(tensions, dtype=float)
    return _t[JOINT_STATE](header=_header(t, ""), name=list(CABLE_NAMES),
                           position=np.asarray(lengths, dtype=float), velocity=np.zeros(0),
                           effort=effort)


def tip_force_message(t: float, force: np.ndarray, frame: str = "base") -> Any:
    """A tip force (3,) N in `frame` ("base" or "tip") as geometry_msgs/WrenchStamped
    (frame_id = the frame's name, torque zero)."""
    f = np.asarray(force, dtype=float)
    return _t[WRENCH_STAMPED](header=_header(t, BASE_FRAME if frame == "base" else TIP_FRAME),
                              wrench=Wrench(force=Vector3(x=float(f[0]), y=float(f[1]), z=float(f[2])),
                                            torque=Vector3(x=0.0, y=0.0, z=0.0)))


def message_time(header: Any, fallback: float) -> float:
    """The message time t (s): the header stamp, or `fallback` when the stamp is zero
    (unset, as `ros2 topic pub` sends it)."""
    t = stamp_seconds(header.stamp)
    return t if t != 0.0 else fallback


def cable_command_from_joint_state(msg: Any, seq: int, t_fallback: float) -> CableCommand:
    """The validated cable command of a sensor_msgs/JointState (names cable_0..cable_3 in
    any order, position = path lengths m, effort = tensions N or empty); SchemaError
    (with `seq`) on missing, unknown or repeated names, wrong lengths or non-finite values."""
    names = list(msg.name)
    unknown = sorted(set(names) - set(CABLE_NAMES))
    missing = [c for c in CABLE_NAMES if c not in names]
    if unknown or missing or len(names) != len(set(names)):
        raise SchemaError(f"cable command JointState must name each of {', '.join(CABLE_NAMES)} "
                          f"once; got {names!r}", seq)
    if len(msg.position) != len(names):
        raise SchemaError(f"cable command JointState needs one position (path length, m) per "
                          f"name, got {len(msg.position)} for {len(names)} names", seq)
    if len(msg.effort) not in (0, len(names)):
        raise SchemaError(f"cable command JointState effort (tensions, N) must be empty or one "
                          f"per name, got {len(msg.effort)} for {len(names)} names", seq)
    order = [names.index(c) for c in CABLE_NAMES]
    lengths = np.asarray(msg.position, dtype=float)[order]
    tensions = np.asarray(msg.effort, dtype=float)[order] if len(msg.effort) else None
    t = message_time(msg.header, t_fallback)
    # the msgpack decoder's own checks (finite values, t) give the same errors for both paths
    return schema.decode_cable_lengths(schema.encode_cable_lengths(t, seq, lengths, tensions))


def tip_force_from_wrench(msg: Any, seq: int, t_fallback: float) -> TipForce:
    """The validated tip force of a geometry_msgs/WrenchStamped (force N; frame_id "base"
    or "" = base frame, "tip" = tip frame; the torque is ignored); SchemaError otherwise."""
    frame = FORCE_FRAMES.get(msg.header.frame_id)
    if frame is None:
        raise SchemaError(f"tip force frame_id must be 'base', '' (base) or 'tip', got "
                          f"{msg.header.frame_id!r}", seq)
    f = msg.wrench.force
    t = message_time(msg.header, t_fallback)
    return schema.decode_tip_force(schema.encode_tip_force(t, seq, np.array([f.x, f.y, f.z]), frame))

