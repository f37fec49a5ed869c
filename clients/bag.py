"""rosbag2 recordings (MCAP): the robot's traffic as ROS 2 messages, and a ROS 2 bag as a `Recording`.

Topics (under an optional namespace, `--ros-namespace`): the inputs and outputs are the live
ROS 2 topics (names, types and conversions from `service.ros_types`); the two measured
topics are this module's:

    cable_lengths      sensor_msgs/msg/JointState       in: names cable_0..cable_3, position = path
                                                        length m, effort = measured tension N or empty
    tip_force          geometry_msgs/msg/WrenchStamped  in: force N; frame_id "base"/"" or "tip"
    tip_measured       geometry_msgs/msg/PointStamped   measured tip m, tracker frame (PoseStamped
                                                        is read too)
    markers_measured   geometry_msgs/msg/PoseArray      measured markers 1..n in order, m, tracker
                                                        frame (position NaN = not seen)
    joint_states, tip_pose, backbone, shape_markers, tf, diagnostics: out, the estimate (docs/ros2.md)

Message time: the header stamp, or the bag's log (receive) time when the stamp is zero.

Reading a bag for the diagnosis (`read_bag`) makes one sample per measurement (a
`tip_measured` message; without that topic, a `markers_measured` one) and aligns the inputs
to it (`--align`):

- `interpolate` (default, for ROS 2 streams at their own rates): the cable commands (and
  their tensions) and the tip force are interpolated linearly between the two messages
  around the measurement time; across a silence longer than `HOLD_AFTER` times a stream's
  median spacing and after its last message the previous value holds;
- `hold`: the newest command and force at or before the measurement time, as the rows of
  `hrm record`'s CSV are made; right for inputs published only on change (`hrm replay` and
  `hrm sim` send the force only when it changes).

Measurements before the first command (or the first force, when there is a force topic)
are dropped and counted; without a force topic the force is zero. Markers are matched to
the tip message nearest in time within half the median tip spacing, else NaN.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from clients.bag_options import ALIGNMENTS, ROLES
from service import ros_types as ros
from service.schema import SchemaError
from solver.recording import Recording

POINT_STAMPED = "geometry_msgs/msg/PointStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
#: the frame_id of measured positions (SPEC §6: the tracker's frame)
TRACKER_FRAME = "tracker"
#: a silence longer than this many median spacings of a stream holds its last value
HOLD_AFTER = 10.0
#: QoS rosbag2 records for each topic (reliable, keep last 10, volatile), so `ros2 bag play` offers it
_QOS = ("- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n"
        "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
        "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false\n")


@dataclass(frozen=True)
class BagTopics:
    """The topic of each role (`ROLES`)."""

    cable_lengths: str
    tip_force: str
    tip_measured: str
    markers_measured: str

    @classmethod
    def of(cls, namespace: str = "", overrides: Iterable[str] = ()) -> BagTopics:
        """The documented topics under `namespace`, with `ROLE=TOPIC` overrides."""
        t = ros.RosTopics(namespace)
        names = {"cable_lengths": t.cable_lengths, "tip_force": t.tip_force,
                 "tip_measured": t.name("tip_measured"), "markers_measured": t.name("markers_measured")}
        for spec in overrides:
            role, sep, topic = spec.partition("=")
            if not sep or role not in names or not topic:
                raise ValueError(f"--topics takes ROLE=TOPIC with ROLE one of {', '.join(ROLES)}, "
                                 f"got {spec!r}")
            names[role] = topic if topic.startswith("/") else f"/{topic}"
        return cls(**names)


def bag_topics(args: argparse.Namespace) -> BagTopics:
    """The `BagTopics` of parsed `add_bag_arguments` options."""
    return BagTopics.of(args.ros_namespace, args.topics)


# -- measured positions <-> ROS ----------------------------------------------------------------
def tip_measured_message(t: float, tip: np.ndarray) -> Any:
    """geometry_msgs/PointStamped of a measured tip (3,) m in the tracker frame."""
    x, y, z = np.asarray(tip, dtype=float).tolist()
    return ros.TYPESTORE.types[POINT_STAMPED](
        header=ros.Header(stamp=ros.stamp(t), frame_id=TRACKER_FRAME), point=ros.Point(x=x, y=y, z=z))


def markers_measured_message(t: float, markers: np.ndarray) -> Any:
    """geometry_msgs/PoseArray of measured markers (n, 3) m (NaN where not seen), identity orientations."""
    identity = ros.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    return ros.TYPESTORE.types[POSE_ARRAY](
        header=ros.Header(stamp=ros.stamp(t), frame_id=TRACKER_FRAME),
        poses=[ros.Pose(position=ros.Point(x=x, y=y, z=z), orientation=identity)
               for x, y, z in np.asarray(markers, dtype=float).reshape(-1, 3).tolist()])


def measured_point(msg: Any) -> np.ndarray:
    """The position (3,) m of a PointStamped or PoseStamped."""
    p = msg.point if hasattr(msg, "point") else msg.pose.position
    return np.array([p.x, p.y, p.z])


def measured_markers(msg: Any) -> np.ndarray:
    """The marker positions (n, 3) m of a PoseArray."""
    return np.array([[q.position.x, q.position.y, q.position.z] for q in msg.poses]).reshape(-1, 3)


# -- writing --------------------------------------------------------------------------------------
class BagWriter:
    """A rosbag2 MCAP file (profile ros2, CDR messages, ros2msg schemas) written with the
    `mcap` library; messages are serialised by `service.ros_types.serialize`."""

    def __init__(self, path: str | Path) -> None:
        self._fh = open(path, "wb")  # closed by close()
        self._writer = Writer(self._fh)
        self._writer.start(profile="ros2", library="hrm-estimator")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.count = 0

    def _channel(self, topic: str, msgtype: str) -> int:
        if topic not in self._channels:
            if msgtype not in self._schemas:
                msgdef, _ = ros.TYPESTORE.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._writer.register_schema(msgtype, "ros2msg", msgdef.encode())
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", self._schemas[msgtype], {"offered_qos_profiles": _QOS})
            self._seq[topic] = 0
        return self._channels[topic]

    def write(self, topic: str, msg: Any, log_time: float) -> None:
        """Add `msg` on `topic`, logged (received) at `log_time` s; published at its stamp if it has one."""
        channel = self._channel(topic, msg.__msgtype__)
        log_ns = round(log_time * 1e9)
        header = getattr(msg, "header", None)
        publish_ns = log_ns if header is None else ros.stamp_seconds(header.stamp) * 1e9
        self._writer.add_message(channel, log_ns, ros.serialize(msg), round(publish_ns), self._seq[topic])
        self._seq[topic] += 1
        self.count += 1

    def close(self) -> None:
        self._writer.finish()
        self._fh.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading --------------------------------------------------------------------------------------
@dataclass
class Stream:
    """The messages of one topic in time order: t (N,) s, values (N, k), and per message extras."""

    topic: str
    msgtype: str
    t: np.ndarray
    values: np.ndarray
    frames: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def rate(self) -> float:
        """Messages per second over the stream's span (0 for fewer than two)."""
        return (len(self) - 1) / float(np.ptp(self.t)) if len(self) > 1 and np.ptp(self.t) > 0 else 0.0


def _decode(role: str, msg: Any, seq: int, log_time: float) -> tuple[float, np.ndarray, str]:
    """(t, values, frame) of one message of `role`; SchemaError when it breaks the contract."""
    if role == "cable_lengths":
        cmd = ros.cable_command_from_joint_state(msg, seq, log_time)
        T = np.full(4, np.nan) if cmd.tensions is None else cmd.tensions
        return cmd.t, np.concatenate([cmd.lengths, T]), ""
    if role == "tip_force":
        f = ros.tip_force_from_wrench(msg, seq, log_time)
        return f.t, f.force, f.frame
    t = ros.message_time(msg.header, log_time)
    if role == "markers_measured" and not msg.poses:
        raise SchemaError("a markers PoseArray without poses")
    return t, (measured_point(msg) if role == "tip_measured" else measured_markers(msg).ravel()), ""


_TYPES = {"cable_lengths": (ros.JOINT_STATE,), "tip_force": (ros.WRENCH_STAMPED,),
          "tip_measured": (POINT_STAMPED, ros.POSE_STAMPED), "markers_measured": (POSE_ARRAY,)}


def read_streams(path: str | Path, topics: BagTopics) -> dict[str, Stream]:
    """The streams of every role whose topic the bag (MCAP file, or a rosbag2 directory of any
    storage) holds; ValueError naming the bag's topics when it has no cable commands."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as exc:  # rosbags raises its own error types for a file that is not a bag
        raise ValueError(f"{path}: not a readable rosbag2/MCAP file: {exc}") from None
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        wanted = {role: getattr(topics, role) for role in ROLES}
        for role, topic in wanted.items():
            if topic in available and available[topic] not in _TYPES[role]:
                raise ValueError(f"{path}: topic {topic} ({role}) is {available[topic]}, expected "
                                 f"{' or '.join(_TYPES[role])}")
        if wanted["cable_lengths"] not in available:
            listing = ", ".join(f"{k} ({v})" for k, v in sorted(available.items())) or "none"
            raise ValueError(f"{path}: no cable commands on {wanted['cable_lengths']}; the bag's topics: "
                             f"{listing}; name them with --topics ROLE=TOPIC")
        raw: dict[str, list[tuple[float, np.ndarray, str]]] = {}
        rejected: dict[str, list[str]] = {}
        role_of = {topic: role for role, topic in wanted.items() if topic in available}
        conns = [c for c in reader.connections if c.topic in role_of]
        for conn, log_ns, data in reader.messages(connections=conns):
            role = role_of[conn.topic]
            seq = len(raw.setdefault(role, [])) + len(rejected.setdefault(role, []))
            try:
                raw[role].append(_decode(role, reader.deserialize(data, conn.msgtype), seq, log_ns * 1e-9))
            except (SchemaError, ValueError, AnyReaderError) as exc:
                rejected[role].append(str(exc))
    finally:
        reader.close()
    streams = {}
    for role, items in raw.items():
        if not items:
            raise ValueError(f"{path}: no valid {role} message on {wanted[role]}: "
                             f"{len(rejected[role])} rejected, the first: {rejected[role][0]}")
        items.sort(key=lambda x: x[0])
        widths = {len(v) for _, v, _ in items}
        if len(widths) > 1:
            raise ValueError(f"{path}: {wanted[role]} messages differ in size ({sorted(widths)} values)")
        values = np.array([v for _, v, _ in items], dtype=float).reshape(len(items), -1)
        streams[role] = Stream(wanted[role], available[wanted[role]], np.array([t for t, _, _ in items]),
                               values, [f for _, _, f in items], rejected.get(role, []))
    return streams


def sample_at(s: Stream, t: np.ndarray,
              interpolate: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stream `s` at times t (M,): (values (M, k), interpolated (M,) bool, before_first (M,) bool).

    With `interpolate`, linear interpolation between the messages around each t when they
    are at most `HOLD_AFTER` median spacings apart; otherwise, and after the last message,
    the newest message at or before t holds. Rows before the first message are NaN."""
    k = np.searchsorted(s.t, t, side="right") - 1
    before = k < 0
    k0 = np.clip(k, 0, len(s) - 1)
    k1 = np.minimum(k0 + 1, len(s) - 1)
    gap = s.t[k1] - s.t[k0]
    spacing = float(np.median(np.diff(s.t))) if len(s) > 1 else 0.0
    interp = interpolate & ~before & (k1 > k0) & (gap <= HOLD_AFTER * spacing) & (gap > 0)
    w = np.where(interp, (t - s.t[k0]) / np.where(gap > 0, gap, 1.0), 0.0)
    v = s.values[k0] + w[:, None] * (s.values[k1] - s.values[k0])
    v[before] = np.nan
    return v, interp & (w > 0), before


def nearest_index(ts: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the time in increasing ts (N >= 1,) nearest to each t (M,)."""
    if len(ts) == 1:
        return np.zeros(len(t), dtype=int)
    j = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    return np.where(t - ts[j - 1] <= ts[j] - t, j - 1, j)


@dataclass(frozen=True)
class Alignment:
    """What `read_bag` did: the streams it read and how the samples were made."""

    text: str
    details: dict[str, Any]


def _describe(role: str, s: Stream | None) -> str:
    if s is None:
        return f"{role}: none"
    extra = f", {len(s.rejected)} rejected (first: {s.rejected[0]})" if s.rejected else ""
    return f"{role}: {s.topic} ({s.msgtype.split('/')[-1]}) {len(s)} messages at {s.rate:.1f} Hz{extra}"


def recording_of_streams(streams: dict[str, Stream],
                         align: str = "interpolate") -> tuple[Recording, Alignment]:
    """The SPEC §6 samples of a bag's streams, one per measurement, inputs aligned by `align`
    (one of `ALIGNMENTS`; see the module docstring)."""
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    interpolate = align == "interpolate"
    cmd, force = streams["cable_lengths"], streams.get("tip_force")
    tip, marks = streams.get("tip_measured"), streams.get("markers_measured")
    meas = tip if tip is not None else marks
    if meas is None or len(meas) == 0:
        raise ValueError("the bag has no measurements: no tip_measured or markers_measured messages "
                         "(name their topics with --topics)")
    if force is not None and any(f == "tip" for f in force.frames):
        raise ValueError(f"{force.topic}: tip-frame forces (frame_id 'tip') cannot be diagnosed: a "
                         "recording holds base-frame forces (SPEC §6)")
    t, first = np.unique(meas.t, return_index=True)  # one sample per measurement time
    duplicates = len(meas) - len(t)
    L, L_interp, no_cmd = sample_at(cmd, t, interpolate)
    if force is not None:
        F, F_interp, no_force = sample_at(force, t, interpolate)
    else:
        F, F_interp, no_force = np.zeros((len(t), 3)), np.zeros(len(t), bool), np.zeros(len(t), bool)
    keep = ~no_cmd & ~no_force
    n_keep = int(keep.sum())
    if n_keep == 0:
        raise ValueError("no measurement falls after the first cable command (and tip force)")
    tip_xyz = meas.values[first] if tip is not None else np.full((len(t), 3), np.nan)
    markers = None
    matched = 0
    if marks is not None and len(marks):
        n = marks.values.shape[1] // 3
        if tip is None:
            markers, matched = marks.values[first].reshape(-1, n, 3), len(t)
        else:
            j = nearest_index(marks.t, t)
            tol = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else np.inf
            near = np.abs(marks.t[j] - t) <= tol
            markers = np.where(near[:, None], marks.values[j], np.nan).reshape(-1, n, 3)
            matched = int(near[keep].sum())
    T = L[:, 4:]
    T = None if np.isnan(T).all() else T
    rec = Recording(t[keep], L[keep, :4], F[keep], tip_xyz[keep], None if T is None else T[keep],
                    None if markers is None else markers[keep])
    role = "tip_measured" if tip is not None else "markers_measured"
    lines = ["bag streams: " + "; ".join(_describe(r, streams.get(r)) for r in ROLES),
             f"time alignment ({align}): one sample per {role} message ({n_keep} of {len(meas)}); "
             + (f"cable commands{' and tip force' if force is not None else ''} interpolated linearly "
                f"at each measurement time ({int(L_interp[keep].sum())} commands"
                + (f" and {int(F_interp[keep].sum())} forces" if force is not None else "")
                + f" between two messages; the others at a message's own time, after a silence > "
                f"{HOLD_AFTER:g} spacings or after the last message: held)" if interpolate else
                "the newest cable command and tip force at or before each measurement time")]
    dropped = []
    if no_cmd.any():
        dropped.append(f"{int(no_cmd.sum())} before the first command")
    if (no_force & ~no_cmd).any():
        dropped.append(f"{int((no_force & ~no_cmd).sum())} before the first force")
    if duplicates:
        dropped.append(f"{duplicates} repeating a measurement time")
    if dropped:
        lines.append("dropped measurements: " + ", ".join(dropped))
    if force is None:
        lines.append("no tip force topic: the force is zero")
    if marks is not None and tip is not None:
        lines.append(f"markers: {matched} of {n_keep} samples matched to a markers message within half a "
                     f"tip spacing, the rest NaN")
    details = {
        "streams": {r: ({"topic": s.topic, "type": s.msgtype, "messages": len(s), "rate_hz": s.rate,
                         "rejected": len(s.rejected)} if (s := streams.get(r)) is not None else None)
                    for r in ROLES},
        "samples_from": role, "samples": n_keep, "align": align,
        "method": (f"linear interpolation of the inputs at each measurement time; hold across a silence "
                   f"> {HOLD_AFTER:g} median spacings" if interpolate else
                   "the newest input at or before each measurement time"),
        "interpolated": {"cable_lengths": int(L_interp[keep].sum()),
                         "tip_force": int(F_interp[keep].sum()) if force is not None else None},
        "dropped": {"before_first_command": int(no_cmd.sum()),
                    "before_first_force": int((no_force & ~no_cmd).sum()), "repeated_time": duplicates},
    }
    return rec, Alignment("\n".join(lines), details)


def read_bag(path: str | Path, topics: BagTopics, align: str = "interpolate") -> tuple[Recording, Alignment]:
    """A rosbag2/MCAP bag as a SPEC §6 `Recording` (inputs aligned by `align`), and what the
    time alignment did."""
    streams = read_streams(path, topics)
    try:
        return recording_of_streams(streams, align)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_messages(path: str | Path, messages: Sequence[tuple[float, str, Any]]) -> int:
    """Write (log time s, topic, message) triples to an MCAP bag in log-time order; returns their number."""
    with BagWriter(path) as w:
        for log_time, topic, msg in tqdm(sorted(messages, key=lambda m: m[0]), desc=f"writing {path}",
                                         unit="msg", file=sys.stderr, disable=len(messages) < 10000,
                                         mininterval=0.5):
            w.write(topic, msg, log_time)
        return w.count
