"""`hrm record FILE`: record a robot's traffic (inputs and estimates) to a SPEC §6 CSV or a rosbag2.

FILE ending in .mcap: a rosbag2 MCAP file (`ros2 bag play FILE`, Foxglove, `hrm diagnose`,
`hrm replay`) holding every message received, as the ROS 2 messages of the live topics
(docs/rosbag.md): the inputs `cable_lengths` (JointState) and `tip_force` (WrenchStamped),
the measurements `tip_measured` (PointStamped) and `markers_measured` (PoseArray), and per
estimate `joint_states`, `tip_pose`, `backbone`, `shape_markers`, `tf` and `diagnostics`.
Header stamps are the messages' own t, log times their receipt. The estimate's frames need
the robot's parameters: `--robot-file`, else those the estimator reports on its status
queryable, else the SPEC §1 defaults (with a warning).

Any other FILE: a CSV, one row per cable-length command received, in order of their times t:

- `t`, `L_*`: the command's message time (s since the epoch) and lengths (m);
  `F_*`: the tip force the estimate used (else the newest one sent before the command), base frame, N;
  `T_*`: the command's load-cell tensions, when the commands carry them (N).
- `tip_*`, `m{i}_*`: the measured tip and markers from `sensor/markers` (m) when the
  traffic has them (a measurement belongs to the newest
  command sent before it); otherwise `tip_*` is the estimated tip and `tip_measured` is 0.
- extra columns: `seq`, `tip_measured`, and the estimate that used the command:
  `est_tip_*` (m), `est_T_*` (N), `est_theta_{i}` (rad), `est_moment_residual` (N·m),
  `est_solve_time` (s), `est_latency` (s, receipt time minus the command's t);
  NaN when the command was conflated away (dropped).

`hrm replay` and the diagnosis tool read it back with `clients.recording.read_recording`.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from tqdm import tqdm

from clients.bag_options import is_bag
from clients.recording import write_recording
from clients.sim import open_session
from clients.status import query_fleet
from service import schema
from service.config import add_zenoh_arguments
from solver.params import RobotParams


class Recorder:
    """Collects the traffic of one robot id from Zenoh callbacks."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.keys = schema.Keys(robot)
        self._lock = threading.Lock()
        self.commands: list[dict[str, Any]] = []
        self._shapes: dict[int, dict[str, Any]] = {}
        self._forces: dict[int, np.ndarray] = {}
        self._force = np.zeros(3)
        self._force_msgs: list[tuple[float, schema.TipForce]] = []
        self._measurements: list[dict[str, Any]] = []
        handlers = {self.keys.cable_lengths: self._on_command, self.keys.tip_force: self._on_force,
                    self.keys.markers: self._on_markers, self.keys.shape: self._on_shape}
        self._subs = [session.declare_subscriber(k, self._guard(h)) for k, h in handlers.items()]

    @staticmethod
    def _guard(handler: Any) -> Any:
        """Skip payloads that break the contract (the service reports those)."""
        def cb(sample: zenoh.Sample) -> None:
            try:
                handler(sample.payload.to_bytes())
            except schema.SchemaError:
                pass
        return cb

    def _on_command(self, payload: bytes) -> None:
        cmd = schema.decode_cable_lengths(payload)
        with self._lock:
            self.commands.append({"cmd": cmd, "F": self._force, "tip": None, "markers": None,
                                  "received": time.time()})

    def _on_force(self, payload: bytes) -> None:
        f = schema.decode_tip_force(payload)
        with self._lock:
            self._force = f.force
            self._forces[f.seq] = f.force
            self._force_msgs.append((time.time(), f))

    def _on_markers(self, payload: bytes) -> None:
        obs = schema.decode_map(payload)
        obs["received"] = time.time()
        with self._lock:
            self._measurements.append(obs)

    def _on_shape(self, payload: bytes) -> None:
        shape = schema.decode_shape(payload)
        shape["received"] = time.time()
        with self._lock:
            self._shapes[shape["input_seq"]["cable_lengths"]] = shape

    def n_joints(self) -> int | None:
        """Joints of the estimates received (None before the first)."""
        with self._lock:
            shape = next(iter(self._shapes.values()), None)
        return None if shape is None else len(shape["joint_angles"])

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def write(self, path: str | Path, params: RobotParams | None = None, namespace: str = "") -> int:
        """Write what was collected so far: a bag of every message when `path` ends in .mcap
        (estimates drawn with robot `params`, topics under ROS `namespace`), else CSV rows;
        returns the number of messages or rows."""
        if is_bag(path):
            from clients import bag  # rosbags only when there is a bag to write
            return bag.write_messages(path, self.bag_messages(params or RobotParams(), namespace))
        return self._write_csv(path)

    def bag_messages(self, params: RobotParams, namespace: str = "") -> list[tuple[float, str, Any]]:
        """Every message collected as (receipt time s, ROS topic, ROS message); measurements
        whose fields are not 3-vectors / (n, 3) arrays are left out."""
        with self._lock:
            commands = list(self.commands)
            forces = list(self._force_msgs)
            measurements = list(self._measurements)
            shapes = list(self._shapes.values())
        from clients import bag
        from service import ros_types as ros
        topics = bag.BagTopics.of(namespace)
        outputs = ros.RosTopics(namespace).outputs()
        out: list[tuple[float, str, Any]] = []
        for r in commands:
            c = r["cmd"]
            msg = ros.cable_command_message(c.t, c.lengths, c.tensions)
            out.append((r["received"], topics.cable_lengths, msg))
        out += [(rcv, topics.tip_force, ros.tip_force_message(f.t, f.force, f.frame)) for rcv, f in forces]
        for obs in measurements:
            try:
                tip, markers = (np.asarray(obs.get(k, []), dtype=float) for k in ("tip", "markers"))
                float(obs["t"])
            except (KeyError, TypeError, ValueError):
                continue
            if tip.shape == (3,):
                out.append((obs["received"], topics.tip_measured, bag.tip_measured_message(obs["t"], tip)))
            if markers.ndim == 2 and markers.shape[1] == 3:
                out.append((obs["received"], topics.markers_measured,
                            bag.markers_measured_message(obs["t"], markers)))
        skipped = 0
        for shape in tqdm(shapes, desc="estimates -> ROS messages", unit="estimate", file=sys.stderr,
                          disable=len(shapes) < 1000, mininterval=0.5):
            try:
                msgs = ros.estimate_messages(params, ros.ShapeFields.from_shape(shape))
            except ValueError:  # an estimate of another robot than `params` (joint count)
                skipped += 1
                continue
            out += [(shape["received"], outputs[name][0], msg) for name, msg in msgs.items()]
        if skipped:
            print(f"hrm record: warning: {skipped} estimates do not fit the {params.n_joints}-joint robot; "
                  "their ROS messages are left out (the inputs are all there)", file=sys.stderr)
        return out

    def _write_csv(self, path: str | Path) -> int:
        with self._lock:
            rows = sorted(self.commands, key=lambda r: r["cmd"].t)
            measurements = list(self._measurements)
            shapes_by_seq = dict(self._shapes)
            forces = dict(self._forces)
            sent = sorted((f.t, f.force) for _, f in self._force_msgs)
        force_t = np.array([t for t, _ in sent])
        for r in rows:  # joined here: an estimate may arrive before its command's copy
            r["shape"] = shapes_by_seq.get(r["cmd"].seq)
            if r["shape"] is not None:
                r["F"] = forces.get(r["shape"]["input_seq"]["tip_force"], r["F"])
            else:  # the newest force sent before the command (keys may arrive out of order)
                k = int(np.searchsorted(force_t, r["cmd"].t, side="right")) - 1
                r["F"] = sent[k][1] if k >= 0 else np.zeros(3)
        times = np.array([r["cmd"].t for r in rows])
        for obs in measurements:  # a measurement belongs to the newest command sent before it
            k = int(np.searchsorted(times, obs["t"], side="right")) - 1
            if k >= 0:
                rows[k]["tip"], rows[k]["markers"] = obs.get("tip"), obs.get("markers")
        last = -np.inf
        kept = []
        for r in rows:  # SPEC §6 wants t increasing
            if r["cmd"].t > last:
                kept.append(r)
                last = r["cmd"].t
        rows = kept
        if not rows:
            raise ValueError("nothing recorded: no cable-length commands arrived")
        nan3, nan4 = [np.nan] * 3, [np.nan] * 4
        shapes = [r["shape"] for r in rows]
        n = next((len(s["joint_angles"]) for s in shapes if s is not None), 0)
        est_tip = np.array([s["tip_position"] if s else nan3 for s in shapes])
        measured = np.array([r["tip"] is not None for r in rows])
        tip = np.array([r["tip"] if r["tip"] is not None else t for r, t in zip(rows, est_tip,
                                                                              strict=True)])
        has_T = all(r["cmd"].tensions is not None for r in rows)
        markers = None
        if any(r["markers"] is not None for r in rows):
            m = next(r["markers"] for r in rows if r["markers"] is not None)
            blank = np.full((len(m), 3), np.nan)
            markers = np.array([r["markers"] if r["markers"] is not None else blank for r in rows])
        est_T = np.array([s["tensions"] if s else nan4 for s in shapes])
        theta = np.array([s["joint_angles"] if s else [np.nan] * n for s in shapes]).reshape(len(rows), n)
        extra = {"seq": [r["cmd"].seq for r in rows], "tip_measured": measured.astype(float)}
        extra.update({f"est_tip_{a}": est_tip[:, i] for i, a in enumerate("xyz")})
        extra.update({f"est_T_{j}": est_T[:, j] for j in range(4)})
        extra.update({f"est_theta_{i + 1}": theta[:, i] for i in range(n)})
        for name in ("moment_residual", "solve_time"):
            extra[f"est_{name}"] = [s[name] if s else np.nan for s in shapes]
        extra["est_latency"] = [s["received"] - r["cmd"].t if s else np.nan
                                for s, r in zip(shapes, rows, strict=True)]
        write_recording(path, [r["cmd"].t for r in rows], [r["cmd"].lengths for r in rows],
                        [r["F"] for r in rows], tip,
                        [r["cmd"].tensions for r in rows] if has_T else None, markers, extra)
        return len(rows)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("record", help="record a robot's inputs and estimates to CSV",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="output: .mcap for a rosbag2 MCAP file, else a CSV (SPEC §6 columns plus "
                        "estimate columns); several files get the same traffic")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this many seconds (default: at SIGINT/SIGTERM)")
    p.add_argument("--robot", default=schema.DEFAULT_ROBOT, help="robot id (default: %(default)s)")
    g = p.add_argument_group("rosbag2 (.mcap) output")
    g.add_argument("--ros-namespace", default="", metavar="NS", help="ROS namespace of the topics")
    g.add_argument("--robot-file", metavar="TOML",
                   help="robot parameters for the estimate's frames when no estimator reports them")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def bag_params(session: zenoh.Session, args: argparse.Namespace, n_joints: int | None) -> RobotParams:
    """The robot whose estimates a bag draws: --robot-file, else the estimator's (status
    queryable), else the SPEC §1 defaults for `n_joints` joints (with a warning); without
    estimates (`n_joints` None) there is nothing to draw."""
    if n_joints is None:
        return RobotParams()
    if args.robot_file:
        return RobotParams.from_toml(args.robot_file)
    replies = [r for r in query_fleet(session, args.robot, 1.0) if r.get("role", "active") == "active"]
    if replies:
        return RobotParams.from_dict(replies[0]["params"])
    print("hrm record: warning: no estimator reported its robot and no --robot-file: the "
          "estimate's frames use the SPEC §1 defaults", file=sys.stderr)
    return RobotParams(n_joints=n_joints)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(args) as session:
        rec = Recorder(session, args.robot)
        print(f"hrm record: recording {rec.keys.all} to {', '.join(args.files)} "
              f"({'Ctrl-C to stop' if args.duration is None else f'{args.duration} s'})",
              flush=True)
        stop.wait(args.duration)
        time.sleep(0.1)  # the last estimates
        rec.close()
        params = bag_params(session, args, rec.n_joints()) if any(map(is_bag, args.files)) else None
    failed = 0
    for path in args.files:  # each file on its own: one that cannot be written loses no other
        try:
            n = rec.write(path, params, args.ros_namespace)
        except (ValueError, OSError) as exc:
            print(f"hrm record: error: {path}: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"hrm record: wrote {n} {'messages' if is_bag(path) else 'rows'} to {path}")
    return 2 if failed else 0
