"""ROS 2 over the service's own Zenoh session, as rmw_zenoh maps ROS 2 onto Zenoh.

`hrm serve --ros2` makes the service one ROS 2 node (`hrm_estimator`) that a ROS 2 system
running `RMW_IMPLEMENTATION=rmw_zenoh_cpp` sees and talks to with no bridge.  The mapping
follows rmw_zenoh's design document (docs/design.md of ros2/rmw_zenoh) point by point:

- data key expression of a topic: `<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`
  (the name without its leading slash, the DDS type name `pkg::msg::dds_::Type_`, the
  RIHS01 hash), e.g. `0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...`;
- every publication carries an attachment: the sequence number (int64, little-endian), the
  source timestamp (int64 ns since the UNIX epoch, little-endian), one byte for the GID's
  length (16) and the 16-byte publisher GID;
- liveliness tokens for the graph: the node
  `@ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node_name>`
  and each publisher (MP) and subscription (MS)
  `@ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<kind>/<enclave>/<namespace>/<node_name>/<qualified_name>/<type_name>/<type_hash>/<qos>`,
  names mangled (`/` -> `%`; `%` for an unset enclave or namespace), the QoS in rmw_zenoh's
  compact form (`qos_keyexpr`: each field left empty when it has rmw_zenoh's default);
- the GID of an entity is the XXH3-128 hash of its liveliness key expression (as
  rmw_zenoh_cpp computes it), low 64 bits first, little-endian.

Payloads are CDR, serialised by `service.ros_types` (rosbags).  Outputs are published by a
thread of their own from the newest estimate (latest wins, so it never holds back the
msgpack fast path); inputs are decoded and validated on arrival and then enter the msgpack
input rings through a session-local publication, so they take exactly the estimator path
the msgpack inputs take.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import xxhash
import zenoh

from solver.params import RobotParams

from . import ros_types as rt
from . import schema
from .conflation import oversized_error
from .schema import Keys, SchemaError

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
#: rmw enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1
#: RMW_DURATION_INFINITE as (sec, nsec)
INFINITE = (9223372036, 854775807)
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")  # sequence number, source timestamp (ns), GID length, GID

#: default size limit (bytes) of a ROS 2 input payload: a JointState of 4 cables or a
#: WrenchStamped is a few hundred bytes; names and frame ids leave room up to this
ROS_INPUT_LIMIT = 65536


@dataclass(frozen=True)
class QoS:
    """A ROS 2 QoS profile (rmw enum values; durations as (sec, nsec)).  The defaults are
    rmw_zenoh's: reliable, volatile, keep last 42, infinite deadline, lifespan and lease,
    automatic liveliness."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = INFINITE


#: what every topic of the estimator uses: rclcpp's default profile (reliable, volatile,
#: keep last 10); on Zenoh a reliable keep-last publisher drops under congestion
TOPIC_QOS = QoS(depth=10)


def qos_keyexpr(qos: QoS) -> str:
    """rmw_zenoh's compact QoS text (`qos_to_keyexpr`):
    `<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:`
    `<liveliness>,<lease s>,<ns>`, each field empty when it equals rmw_zenoh's default."""
    d = QoS()

    def f(value: int, default: int) -> str:
        return "" if value == default else str(value)

    return (f"{f(qos.reliability, d.reliability)}:{f(qos.durability, d.durability)}:"
            f"{f(qos.history, d.history)},{f(qos.depth, d.depth)}:"
            f"{f(qos.deadline[0], d.deadline[0])},{f(qos.deadline[1], d.deadline[1])}:"
            f"{f(qos.lifespan[0], d.lifespan[0])},{f(qos.lifespan[1], d.lifespan[1])}:"
            f"{f(qos.liveliness, d.liveliness)},{f(qos.lease[0], d.lease[0])},{f(qos.lease[1], d.lease[1])}")


def mangle(name: str) -> str:
    """A name as a liveliness token chunk: every `/` replaced by `%`."""
    return name.replace("/", "%")


def dds_type_name(msgtype: str) -> str:
    """The DDS type name of a ROS type: `std_msgs/msg/String` -> `std_msgs::msg::dds_::String_`."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def data_keyexpr(domain: int, topic: str, msgtype: str) -> str:
    """`<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>` of a topic."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{rt.type_hash(msgtype)}"


@dataclass(frozen=True)
class Node:
    """A ROS 2 node in a Zenoh session: domain, session id (the zid), node id, namespace
    ("" or "/ns"), name and SROS enclave ("" = none)."""

    domain: int
    session_id: str
    node_id: int
    namespace: str
    name: str
    enclave: str = ""

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain}/{self.session_id}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave or '/')}/{mangle(self.namespace or '/')}/{mangle(self.name)}")

    def token(self) -> str:
        """The node's liveliness key expression (entity id = node id, kind NN)."""
        return self._prefix(self.node_id, NODE)

    def entity_token(self, entity_id: int, kind: str, topic: str, msgtype: str, qos: QoS) -> str:
        """The liveliness key expression of a publisher (MP) or subscription (MS)."""
        return (f"{self._prefix(entity_id, kind)}/{mangle(topic)}/{mangle(dds_type_name(msgtype))}/"
                f"{mangle(rt.type_hash(msgtype))}/{qos_keyexpr(qos)}")


def gid(token: str) -> bytes:
    """The 16-byte GID of the entity with liveliness key expression `token`:
    XXH3-128 of the text, low 64 bits then high 64 bits, each little-endian."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


def attachment(seq: int, t_ns: int, source_gid: bytes) -> bytes:
    """The attachment of a publication: seq (int64 LE), source timestamp (int64 ns LE),
    GID length (one byte, 16), GID (16 bytes)."""
    return ATTACHMENT.pack(seq, t_ns, len(source_gid), source_gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(seq, source timestamp ns, GID) of an attachment; SchemaError if it is not one."""
    if len(data) < 17 or data[16] != len(data) - 17:
        raise SchemaError(f"ROS attachment must be seq (8 bytes), timestamp (8), GID length (1) "
                          f"and the GID; got {len(data)} bytes")
    seq, t_ns = struct.unpack_from("<qq", data)
    return seq, t_ns, bytes(data[17:])


@dataclass(frozen=True)
class Ros2Options:
    """`hrm serve --ros2` options: ROS domain id, namespace ("" = none), node name, the most
    messages per second on joint_states, tip_pose and tf (`rate`) and on backbone,
    shape_markers and diagnostics (`viz_rate`)."""

    domain: int = 0
    namespace: str = ""
    node_name: str = "hrm_estimator"
    rate: float = 100.0
    viz_rate: float = 30.0

    def __post_init__(self) -> None:
        if not 0 <= self.domain <= 232:
            raise ValueError(f"ROS domain id must be 0..232, got {self.domain}")
        if self.rate <= 0 or self.viz_rate <= 0:
            raise ValueError("ROS publication rates must be > 0 Hz")
        rt.RosTopics(self.namespace)  # validates the namespace

    def describe(self) -> dict[str, Any]:
        return {"domain": self.domain, "namespace": rt.RosTopics(self.namespace).namespace,
                "node": self.node_name, "rate": self.rate, "viz_rate": self.viz_rate,
                "distro": rt.ROS_DISTRO}


#: outputs limited by Ros2Options.rate, the others by viz_rate
FAST_OUTPUTS = frozenset({"joint_states", "tip_pose", "tf"})


@dataclass
class _Output:
    topic: str
    msgtype: str
    key: str
    token: str
    publisher: Any = None
    gid: bytes = b""
    period: float = 0.0
    next_t: float = 0.0
    seq: int = 0


@dataclass
class _Input:
    name: str  # the msgpack input it becomes: "cable_lengths" or "tip_force"
    topic: str
    msgtype: str
    key: str
    token: str
    received: int = 0
    rejected: int = 0
    forwarded: int = 0
    seq: int = 0  # the seq of the msgpack message it is forwarded as
    last: dict[bytes, tuple[int, float]] = field(default_factory=dict)  # per GID (seq, monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)


class RosBridge:
    """The service's ROS 2 node on its Zenoh session: declare with `start()`, hold the graph
    tokens while active (`set_active`), `submit` each published estimate, `close()`."""

    def __init__(self, session: zenoh.Session, options: Ros2Options, params: RobotParams,
                 keys: Keys, model_name: str, seq_timeout: float,
                 reject: Callable[[str, str, SchemaError], None],
                 max_bytes: int | None = None) -> None:
        self.options = options
        #: an input payload over this many bytes is rejected undecoded (`--max-payload`)
        self.max_bytes = ROS_INPUT_LIMIT if max_bytes is None else max_bytes
        #: the robot (the messages' geometry) and model name of the estimates, swapped whole on a reload
        self.robot_and_model_name: tuple[RobotParams, str] = (params, model_name)
        self.topics = rt.RosTopics(options.namespace)
        self._session = session
        self._keys = keys
        self._seq_timeout = seq_timeout
        self._reject = reject
        self.node = Node(options.domain, str(session.info.zid()), 0, self.topics.namespace,
                         options.node_name)
        ids = iter(range(1, 100))  # entity ids within the node, as rmw_zenoh counts them

        def entity(kind: str, topic: str, msgtype: str) -> tuple[str, str, str, str]:
            return (topic, msgtype, data_keyexpr(options.domain, topic, msgtype),
                    self.node.entity_token(next(ids), kind, topic, msgtype, TOPIC_QOS))

        self.outputs = {name: _Output(*entity(PUBLISHER, topic, msgtype))
                        for name, (topic, msgtype) in self.topics.outputs().items()}
        self.inputs = {name: _Input(name, *entity(SUBSCRIPTION, topic, msgtype))
                       for name, (topic, msgtype) in self.topics.inputs().items()}
        self._tokens: list[Any] = []
        self._declared: list[Any] = []
        self._forward: dict[str, Any] = {}
        self._pending: tuple[Any, ...] | None = None
        self._wake = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._next_due = 0.0  # monotonic time when the first output is due again
        self.published = 0  # estimates shown on ROS
        self.replaced = 0  # estimates due but replaced by a newer one before the thread took them

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> RosBridge:
        s = self._session
        for name, out in self.outputs.items():
            out.publisher = s.declare_publisher(out.key, congestion_control=zenoh.CongestionControl.DROP)
            out.gid = gid(out.token)
            out.period = 1.0 / (self.options.rate if name in FAST_OUTPUTS else self.options.viz_rate)
            self._declared.append(out.publisher)
        for name, inp in self.inputs.items():
            # into the msgpack input ring of the same name, within this session only
            key = self._keys.cable_lengths if name == "cable_lengths" else self._keys.tip_force
            self._forward[name] = s.declare_publisher(
                key, express=True, priority=zenoh.Priority.REAL_TIME,
                allowed_destination=zenoh.Locality.SESSION_LOCAL)
            sub = s.declare_subscriber(inp.key, lambda sample, inp=inp: self._on_input(inp, sample))
            self._declared += [self._forward[name], sub]
        self._thread = threading.Thread(target=self._run, name="ros2", daemon=True)
        self._thread.start()
        return self

    def tokens(self) -> list[str]:
        """Every liveliness key expression of the node: the node, its publishers, its subscriptions."""
        return [self.node.token(), *(o.token for o in self.outputs.values()),
                *(i.token for i in self.inputs.values())]

    def set_active(self, active: bool) -> None:
        """Declare the graph's liveliness tokens while this estimator is the active one."""
        if active and not self._tokens:
            lv = self._session.liveliness()
            self._tokens = [lv.declare_token(k) for k in self.tokens()]
        elif not active:
            self._undeclare_tokens()

    def _undeclare_tokens(self) -> None:
        for tok in self._tokens:
            tok.undeclare()
        self._tokens = []

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._undeclare_tokens()
        for d in reversed(self._declared):
            d.undeclare()
        self._declared = []

    def status(self) -> dict[str, Any]:
        """Options, topics and keys, counters (for the status queryable)."""
        return {**self.options.describe(), "node_token": self.node.token(),
                "published": self.published, "replaced": self.replaced,
                "outputs": {name: {"topic": o.topic, "type": o.msgtype, "key": o.key, "count": o.seq}
                            for name, o in self.outputs.items()},
                "inputs": {name: {"topic": i.topic, "type": i.msgtype, "key": i.key,
                                  "received": i.received, "rejected": i.rejected, "forwarded": i.forwarded}
                           for name, i in self.inputs.items()}}

    # -- outputs ------------------------------------------------------------------------------
    def set_model(self, params: RobotParams, model_name: str) -> None:
        """A reloaded model: its robot and name label the estimates from now on."""
        self.robot_and_model_name = (params, model_name)

    def submit(self, seq: int, est: Any, input_seq: tuple[int, int], input_t: float) -> None:
        """Hand over an estimate just published on msgpack: nothing when no output is due,
        else the ROS thread is woken to convert it (the newest one wins)."""
        if time.monotonic() < self._next_due:
            return
        with self._wake:
            if self._pending is not None:
                self.replaced += 1
            self._pending = (seq, est, input_seq, input_t)
            self._wake.notify()

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._stop:
                    self._wake.wait()
                if self._stop:
                    return
                item, self._pending = self._pending, None
            self._publish(*item)

    def _publish(self, seq: int, est: Any, input_seq: tuple[int, int], input_t: float) -> None:
        now = time.monotonic()
        due = frozenset(name for name, o in self.outputs.items() if now >= o.next_t)
        if not due:
            return
        params, model_name = self.robot_and_model_name
        shape = rt.ShapeFields.from_estimate(input_t, seq, est, input_seq, model_name)
        t_ns = time.time_ns()
        for name, msg in rt.estimate_messages(params, shape, due).items():
            out = self.outputs[name]
            out.seq += 1
            out.next_t = out.next_t + out.period if out.next_t + out.period >= now else now + out.period
            out.publisher.put(rt.serialize(msg), attachment=attachment(out.seq, t_ns, out.gid))
        self._next_due = min(o.next_t for o in self.outputs.values())
        self.published += 1

    # -- inputs (Zenoh callback threads) --------------------------------------------------------
    def _on_input(self, inp: _Input, sample: zenoh.Sample) -> None:
        """Decode and validate one ROS input; forward it as the msgpack input it stands for
        (into the same ring, so the same estimator path), or reject it with an error."""
        with inp.lock:
            self._admit(inp, sample)

    def _admit(self, inp: _Input, sample: zenoh.Sample) -> None:
        inp.received += 1
        arrival = time.time()
        seq = 0
        try:
            seq, t_ns, source = (parse_attachment(sample.attachment.to_bytes())
                                 if sample.attachment is not None else (0, 0, b""))
            if len(sample.payload) > self.max_bytes:  # before it is copied out or decoded
                raise oversized_error(len(sample.payload), self.max_bytes)
            if sample.attachment is not None:
                self._check_seq(inp, source, seq)
            msg = rt.deserialize(sample.payload.to_bytes(), inp.msgtype)
            fallback = t_ns * 1e-9 if t_ns > 0 else arrival
            if inp.name == "cable_lengths":
                cmd = rt.cable_command_from_joint_state(msg, seq, fallback)
                payload = schema.encode_cable_lengths(cmd.t, inp.seq, cmd.lengths, cmd.tensions)
            else:
                force = rt.tip_force_from_wrench(msg, seq, fallback)
                payload = schema.encode_tip_force(force.t, inp.seq, force.force, force.frame)
        except SchemaError as exc:
            inp.rejected += 1
            if exc.seq is None:
                exc.seq = seq
            self._reject(inp.name, inp.key, exc)
            return
        inp.seq += 1
        inp.forwarded += 1
        self._forward[inp.name].put(payload)

    def _check_seq(self, inp: _Input, source: bytes, seq: int) -> None:
        """Per ROS publisher (its GID): seq must increase, unless it was silent for
        seq_timeout s (a restarted publisher), as the msgpack inputs' seq."""
        now = time.monotonic()
        last = inp.last.get(source)
        if last is not None and seq <= last[0] and now - last[1] <= self._seq_timeout:
            raise SchemaError(f"ROS sequence number {seq} does not follow {last[0]} from the "
                              f"same publisher (GID {source.hex()})", seq)
        inp.last[source] = (seq, now)
        if len(inp.last) > 64:  # forget the publishers silent longest
            del inp.last[min(inp.last, key=lambda g: inp.last[g][1])]

