"""The Zenoh estimator service: one session, latest-wins inputs, one estimator thread.

The service wires Zenoh to its parts: the input stage (`service.inputs`: rings, decoding,
seq and freshness checks), the model slot (`service.model_slot`: the estimator, its robot
and effects, the rated-tension rule, reloads), the counters (`service.counters`), the live
health (`service.monitor`), the election (`service.election`) and, with --ros2, the ROS 2
bridge (`service.ros2`).

Data flow per cable-length message:

    Zenoh ring channels (cable_lengths, tip_force; Rust side, no Python on arrival)
                    │ emptied by the estimator thread, no decoding (service.conflation)
                    ▼
    decode + validate + seq check from the newest back to a good one  ──bad──► errors
                    │ good: the newest command wins; the older ones are queued and
                    │ validated while the estimator waits (one per tick under a flood);
                    │ good ones count as dropped, bad ones get their error
                    ▼
    ModelSlot.estimate(L, newest tip force)
                    ├─ needs > rated tension at equilibrium ──► errors, warm start restored
                    ├─► estimate/shape  (express, REAL_TIME, DROP)
                    ├─► Rerun logger process, via a shared-memory ring (never blocks;
                    │   see `service.viz_process`)
                    └─► a reference to the estimate, for the health monitor
                        (`service.monitor`): sensor/markers paired with it, the residual
                        judged (`service.health`), estimator/health, captures

    sensor/markers: a Zenoh ring too; between ticks, while no command waits, the estimator
    thread takes one measurement at a time and pairs it (no GIL hand-over to another
    thread on the hot path); the monitor's thread takes what is left

A new model (`reload`: SIGHUP, or the `estimator/reload` queryable) is swapped in
between ticks, from the last estimate's angles (the warm start kept).

Between commands the thread polls the command ring busily (yielding the core on each empty
poll) for `spin` s after an estimate, so the core stays hot while commands stream; then it
blocks in the ring's `recv` (no CPU, the GIL released) until the next command wakes it.
A watchdog thread validates tip forces that arrive while no command does and flags stale
input.  Nothing queues without bound: the rings are fixed (`service.inputs.INPUT_RING`),
the statistics fixed buffers.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from solver.effects import NOMINAL, Effects
from solver.measurement import NO_MEASUREMENT, Measurement
from solver.params import RobotParams
from solver.sqp import Estimator

from . import realtime, schema
from .capture_store import DEFAULT_KEEP, DEFAULT_MAX_MB, CaptureStore
from .config import ZenohOptions
from .counters import Counters
from .election import Election, candidate_prefix, make_instance, robot_hash
from .health import RESIDUAL_THRESHOLD
from .inputs import CLOCK_SKEW, INPUT_RING, InputStage
from .model_files import ModelFiles
from .model_slot import ModelSlot
from .monitor import LiveHealth
from .realtime import RealtimeOptions, RealtimeState
from .schema import CableCommand, Keys, MarkerObservation, SchemaError

if TYPE_CHECKING:
    from .ros2 import Ros2Options  # imported (with rosbags) only when --ros2 is given


@dataclass(frozen=True)
class ServiceConfig:
    """Everything `hrm serve` configures, with its defaults (the options' help in `service.serve`)."""

    robot: str = schema.DEFAULT_ROBOT
    params: RobotParams = field(default_factory=RobotParams)
    effects: Effects = NOMINAL
    max_iterations: int = 2
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    rerun: str | None = None
    viz_rate: float = 30.0
    seq_timeout: float = 1.0
    spin: float = 0.002
    stale_timeout: float = 0.5
    #: how far ahead of this clock an input may be stamped (s); further is rejected
    clock_skew: float = CLOCK_SKEW
    #: size limit of every input payload (bytes); None: `service.inputs.payload_limits`
    max_payload: int | None = None
    ros2: Ros2Options | None = None  # ROS 2 topics on the same session (`service.ros2`)
    measurement: Measurement = NO_MEASUREMENT
    model_path: str | None = None
    capture_dir: str | None = None  # None: capture_store.default_capture_dir()
    capture_keep: int = DEFAULT_KEEP
    capture_max_mb: float = DEFAULT_MAX_MB
    model_dir: str | None = None  # models a reload may name (`service.model_files`)
    capture_seconds: float = 30.0
    capture_on_drift: bool = True
    #: the step QP's solver (`QP_SOLVERS`): "structured" (O(n), numba) or "osqp" (O(n) on OSQP)
    qp: str = "structured"
    #: SCHED_FIFO for the estimator thread (`service.realtime`); None: normal scheduling
    realtime: RealtimeOptions | None = None

    def __post_init__(self) -> None:
        if self.qp not in QP_SOLVERS:
            raise ValueError(f"qp must be one of {sorted(QP_SOLVERS)}, got {self.qp!r}")

    def estimator(self, params: RobotParams, effects: Effects) -> Estimator:
        """The tracker for `params` and `effects` with this configuration's budget and QP."""
        return Estimator(params, effects, max_iterations=self.max_iterations, step=QP_SOLVERS[self.qp])

    def describe(self) -> dict[str, Any]:
        """Plain-value summary for the status queryable."""
        z = self.zenoh
        return {
            "robot": self.robot, "max_iterations": self.max_iterations,
            "rerun": self.rerun, "viz_rate": self.viz_rate, "seq_timeout": self.seq_timeout,
            "spin": self.spin, "stale_timeout": self.stale_timeout,
            "clock_skew": self.clock_skew, "max_payload": self.max_payload,
            "model_path": self.model_path, "model_dir": self.model_dir,
            "capture_dir": self.capture_dir, "capture_keep": self.capture_keep,
            "capture_max_mb": self.capture_max_mb, "capture_seconds": self.capture_seconds,
            "capture_on_drift": self.capture_on_drift,
            "qp": self.qp,
            "realtime": None if self.realtime is None else {
                "priority": self.realtime.priority, "cpu": self.realtime.cpu},
            "zenoh": {"mode": z.mode, "listen": list(z.listen), "connect": list(z.connect),
                      "config_file": z.config_file, "multicast": z.multicast,
                      "lease": z.effective_lease},
            "ros2": None if self.ros2 is None else self.ros2.describe(),
        }


#: `hrm serve --qp` names -> `Estimator(step=...)`: the structured O(n) step (numba, the
#: default: the faster, docs/benchmarks.md) or the lifted O(n) step on OSQP (`solver.steps.lifted`)
QP_SOLVERS = {"structured": "structured", "osqp": "lifted"}
#: period of the watchdog: idle tip forces validated, stale input flagged (s)
WATCH_PERIOD = 0.1
#: conflated inputs validated after each estimate when the estimator never waits (a flood)
VALIDATE_PER_TICK = 1
#: conflated tip forces the watchdog validates per period
WATCH_VALIDATE = 256


class Service:
    """The running estimator node.  `start()`, then `close()` (idempotent) to shut down."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        self.slot = ModelSlot(config.params, config.effects, config.estimator, config.model_path)
        self.model_files = ModelFiles(config.model_dir)
        self.counters = Counters()
        self.health = LiveHealth(
            config.params.n_joints, config.measurement, config.effects.time_delay,
            self._publish_health, self._health_error,
            CaptureStore(config.capture_dir, config.capture_keep, config.capture_max_mb),
            config.capture_seconds, config.capture_on_drift, self._show_health,
            lambda: self.inputs.take_markers(None, wait=True))
        self.inputs = InputStage(self.keys, config.params.n_joints, config.seq_timeout,
                                 config.stale_timeout, self.counters, self._report_error,
                                 self._measured, config.clock_skew, config.max_payload)
        self._health_seq = 0  # seq of the published estimator/health messages (SPEC §5)
        self._health_lock = threading.Lock()
        self._stop = threading.Event()
        self._started = time.time()
        self._thread: threading.Thread | None = None
        #: what --realtime was granted, set by the estimator thread as it starts
        self.realtime: RealtimeState | None = None
        self._entered = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self.viz = None
        self._election: Election | None = None
        self.robot_hash = robot_hash(config.params)  # of the robot file at start (election)
        self._instance: str | None = None
        self._winner: str | None = None
        self._alive: Any = None  # the `alive` liveliness token, held while active
        self.ros: Any = None  # the ROS 2 node (`service.ros2.RosBridge`) with --ros2

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> Service:
        """Open Zenoh, declare everything (the liveliness token last), start the threads."""
        if self.config.rerun:
            from .viz_process import VizProcess  # rerun is imported only for a sink

            self.viz = VizProcess(self.slot.params, self.config.rerun, self.config.viz_rate,
                                  app_id=f"hrm_{self.config.robot}")
        s = self._session = self.config.zenoh.open()
        self._instance = make_instance(s, self.robot_hash)  # answered by status before the token
        k = self.keys
        self._shape_pub = s.declare_publisher(
            k.shape, express=True, priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP)
        self._error_pub = s.declare_publisher(k.errors)
        self._pong_pub = s.declare_publisher(
            k.pong, express=True, priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP)
        self._health_pub = s.declare_publisher(k.health)
        self._command_ring = s.declare_subscriber(k.cable_lengths, zenoh.handlers.RingChannel(INPUT_RING))
        self._force_ring = s.declare_subscriber(k.tip_force, zenoh.handlers.RingChannel(INPUT_RING))
        self._marker_ring = s.declare_subscriber(k.markers, zenoh.handlers.RingChannel(INPUT_RING))
        self.inputs.attach(self._command_ring.handler, self._force_ring.handler,
                           self._marker_ring.handler)
        self._thread = threading.Thread(target=self._run, name="estimator", daemon=True)
        self._thread.start()
        self._entered.wait(5.0)  # the estimator thread's scheduling settled (--realtime)
        self._watchdog = threading.Thread(target=self._watch, name="watchdog", daemon=True)
        self._watchdog.start()
        self.health.start()
        self._declared = [
            self._shape_pub, self._error_pub, self._pong_pub, self._health_pub,
            s.declare_queryable(k.health, self._on_health),
            s.declare_queryable(k.capture, self._on_capture),
            s.declare_queryable(k.reload, self._on_reload),
            s.declare_subscriber(k.ping, self._on_ping),
            self._command_ring, self._force_ring, self._marker_ring,
            s.declare_queryable(k.status, self._on_status),
        ]
        if self.config.ros2 is not None:
            from .ros2 import RosBridge

            self.ros = RosBridge(s, self.config.ros2, self.slot.params, k, self.slot.model_name,
                                 self.config.seq_timeout, self.inputs.reject,
                                 self.config.max_payload).start()
        self._election = Election(s, self.config.robot, self._instance, self._set_role,
                                  self._candidate_ignored)
        return self

    @property
    def active(self) -> bool:
        """True while this process is the one estimator that publishes for its robot id."""
        return self._election is not None and self._election.active

    def _set_role(self, active: bool, others: int, winner: str) -> None:
        """Election callback: hold the `alive` token (and publish) only while active; going
        to standby is said on `errors`, with the instance that won."""
        assert self._session is not None
        self._winner = winner
        if active and self._alive is None:
            self._alive = self._session.liveliness().declare_token(self.keys.alive)
        elif not active and self._alive is not None:
            self._alive.undeclare()
            self._alive = None
        if self.ros is not None:
            self.ros.set_active(active)  # the ROS graph shows the active estimator only
        role = "active" if active else f"standby: estimator {winner} is active"
        print(f"hrm serve: robot {self.config.robot!r}: {role}; "
              f"{others} other estimator(s) for this robot id", flush=True)
        if not active:
            self._error_pub.put(schema.encode_error(
                time.time(), f"estimator {self._instance} goes to standby: estimator {winner} "
                "(started first) is active for this robot id; this one keeps its state warm "
                "and publishes nothing until that one is gone", self.keys.status, None))

    def _candidate_ignored(self, instance: str, reason: str) -> None:
        """Election callback: a candidate token that does not count, said on `errors`."""
        print(f"hrm serve: candidate token {instance!r} ignored: {reason}", flush=True)
        if self.active:
            self._error_pub.put(schema.encode_error(
                time.time(), f"candidate token {instance[:100]!r} ignored: {reason}",
                f"{candidate_prefix(self.config.robot)}/{instance[:100]}", None))

    def close(self) -> None:
        """Stop estimating, withdraw the token and declarations, close Zenoh, flush Rerun."""
        self._stop.set()
        if self._thread is not None:
            self._command_ring.undeclare()  # wakes the estimator thread out of `recv`
            self._declared.remove(self._command_ring)
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._watchdog is not None:
            self._watchdog.join(timeout=5.0)
            self._watchdog = None
        self.health.close()
        if self._election is not None:
            self._election.close()  # a standby elsewhere takes over now
        if self._alive is not None:
            self._alive.undeclare()
            self._alive = None
        if self.ros is not None:
            self.ros.close()
        for d in reversed(self._declared):
            d.undeclare()
        self._declared = []
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.viz is not None:
            self.viz.close()
            self.viz = None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until `stop()` (True) or `timeout` s (False)."""
        return self._stop.wait(timeout)

    def stop(self) -> None:
        """Ask `wait()` to return; safe from a signal handler."""
        self._stop.set()

    # -- inputs ---------------------------------------------------------------------------
    def _report_error(self, text: str, key: str, seq: int | None) -> None:
        """One message on `errors` (an active estimator only: a standby stays silent)."""
        if self.active and self._session is not None:
            self._error_pub.put(schema.encode_error(time.time(), text, key, seq))

    def _measured(self, obs: MarkerObservation) -> None:
        """A good measurement: to the health monitor and Rerun."""
        self.health.measured(obs)
        if self.viz is not None:
            self.viz.submit_measurement(obs)

    def _on_ping(self, sample: zenoh.Sample) -> None:
        """Bare Zenoh round trip for `hrm bench latency`: echo the payload on `pong`."""
        self._pong_pub.put(sample.payload)

    def _monitor_step(self) -> bool:
        """Between ticks: one measurement paired, else one taken out of its ring (one piece of
        work per look at the command ring); True if it did either."""
        return self.health.pair(1, wait=False) > 0 or self.inputs.take_markers(1, wait=False) > 0

    # -- estimation (its own thread) ----------------------------------------------------------
    def _run(self) -> None:
        """Estimate the newest command whenever one is waiting.  After an estimate the thread
        polls busily for `config.spin` s: while commands stream in, the core stays hot and
        nothing has to wake up (on this class of machine a tick after an idle wait costs
        ~1.7x one after a busy one).  Each empty poll yields the core (sched_yield), so the
        Zenoh I/O threads that feed the ring, and the processes around, never wait behind
        the spin (at 1 kHz on 2 cores this cut the p99 latency by about a fifth).  Then it
        blocks in `recv` until a command arrives or `close()` undeclares the ring.

        Under SCHED_FIFO (`--realtime`) `sched_yield` yields to threads of its priority only,
        so there is no poll (`realtime.FIFO_SPIN`): the thread blocks right after an estimate,
        which gives the core to ordinary tasks between commands, and a FIFO wake-up is fast;
        a flood that never lets it block gets a `FIFO_REST` sleep every `FIFO_MAX_RUN` s."""
        fifo = self._enter_realtime()
        spin = realtime.spin_limit(self.config.spin, fifo)
        if spin > 0 or fifo:
            # the GIL changes hands within 50 µs (5 ms by default): Zenoh's Python callbacks
            # get it from the spinning estimator, a FIFO estimator from any other thread
            sys.setswitchinterval(5e-5)
        hot_until = 0.0
        awake_since = time.perf_counter()  # when the thread last blocked
        ring = self._command_ring.handler  # not the subscriber, which `close()` must undeclare
        while not self._stop.is_set():
            sample = ring.try_recv()
            if fifo and sample is not None and time.perf_counter() - awake_since > realtime.FIFO_MAX_RUN:
                time.sleep(realtime.FIFO_REST)  # never blocked for a while: ordinary tasks' turn
                awake_since = time.perf_counter()
            if sample is None:
                self.health.idle_at = time.monotonic()  # every input so far is estimated
                # waiting: one conflated input or one measurement, then look again
                if self.inputs.validate_conflated(1) or self._monitor_step():
                    continue
                if time.perf_counter() < hot_until:
                    os.sched_yield()  # hot, yet any runnable thread on this core goes first
                    continue
                try:
                    sample = ring.recv()
                except zenoh.ZError:  # the ring was undeclared: shutting down
                    return
                awake_since = time.perf_counter()
            item = self.inputs.take_command(sample)
            if item is not None:
                with self.slot.lock:
                    self._estimate(*item)
                self.inputs.validate_conflated(VALIDATE_PER_TICK)  # a flood never lets it wait
                hot_until = time.perf_counter() + spin

    def _enter_realtime(self) -> bool:
        """With --realtime: this (the estimator) thread on SCHED_FIFO, memory locked, pinned
        (`service.realtime.enter`), and the Zenoh I/O threads raised; whether FIFO holds."""
        try:
            if self.config.realtime is not None:
                self.realtime = realtime.enter(self.config.realtime)
                realtime.raise_threads(self.realtime)
        finally:
            self._entered.set()
        return self.realtime is not None and self.realtime.fifo

    def _watch(self) -> None:
        """Every WATCH_PERIOD s: take and validate tip forces sent while no command comes (so
        their errors are not held back) and flag stale input."""
        while not self._stop.wait(WATCH_PERIOD):
            self.inputs.take_force(validate=WATCH_VALIDATE)
            self._check_stale()
            if self.realtime is not None:  # Zenoh starts I/O threads as links come up
                realtime.raise_threads(self.realtime)

    def _check_stale(self) -> None:
        """On the fresh -> stale transition, say so once on `errors`."""
        st = self.inputs.went_stale()
        if st is not None:
            self._report_error(
                f"input stale: no cable command for {st['age']:.2f} s (timeout "
                f"{self.config.stale_timeout} s); no estimates until one arrives",
                self.keys.cable_lengths, st["last_seq"])

    def _estimate(self, cmd: CableCommand, arrived: float) -> None:
        """Estimate one command with the newest tip force, publish it and hand it on."""
        force = self.inputs.use_force()
        F = np.zeros(3) if force is None else force.force
        frame = "base" if force is None else force.frame
        try:
            est = self.slot.estimate(cmd.lengths, F, frame)
        except ValueError as exc:
            self.inputs.reject("cable_lengths", self.keys.cable_lengths,
                               SchemaError(str(exc), cmd.seq))
            return
        seq = self.counters.estimated
        input_seq = (cmd.seq, -1 if force is None else force.seq)
        input_t = cmd.t if force is None else max(cmd.t, force.t)
        now = time.time()
        if self.active:  # a standby keeps its state warm but never double-publishes
            self._shape_pub.put(schema.encode_shape(now, seq, est, input_seq, input_t,
                                                    self.slot.model_name))
            if self.ros is not None:
                self.ros.submit(seq, est, input_seq, input_t)
        done = time.perf_counter()
        latency = self.inputs.latency(cmd, now, done - arrived)
        self.counters.estimate(est.status, latency, done - arrived, est.solve_time)
        self.health.estimated(input_t, est, cmd.lengths, F, frame, cmd.tensions, seq)
        if self.viz is not None:
            self.viz.submit(cmd, est, latency)

    # -- status queryable -----------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Configuration, parameters, model, counters and latency statistics (SI units)."""
        return {
            "t": time.time(), "pid": os.getpid(), "uptime": time.time() - self._started,
            "keys": {name: getattr(self.keys, name) for name in (
                "cable_lengths", "tip_force", "markers", "shape", "status", "errors", "alive",
                "ping", "pong")},
            "config": self.config.describe(),
            **self.slot.describe(),
            "health": self.health.status(),
            "role": "active" if self.active else "standby",
            "instance": self._instance, "robot_hash": self.robot_hash,
            "active_instance": self._winner,
            "candidates": [] if self._election is None else self._election.candidates(),
            "ignored_candidates": {} if self._election is None else self._election.ignored(),
            "input": self.inputs.freshness(),
            "counters": self.counters.report(self.inputs.ring_counters()),
            **self.counters.timing(),
            "ros2": None if self.ros is None else self.ros.status(),
            "realtime": None if self.realtime is None else self.realtime.describe(),
        }

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status, schema.encode_map(self.status()))

    # -- model health, capture, reload ------------------------------------------------------
    def _publish_health(self, report: dict[str, Any]) -> None:
        """One estimator/health message: the report with the SPEC §5 `t` and `seq` (the
        health thread and a reload's caller both publish: one at a time, seq increasing)."""
        with self._health_lock:
            if self.active and self._session is not None:
                self._health_pub.put(schema.encode_map(
                    {"t": time.time(), "seq": self._health_seq, **report}))
                self._health_seq += 1

    def _show_health(self, seq: int, t: float, report: dict[str, Any]) -> None:
        """Rerun: the residual / noise, the level above which the CUSUM gathers evidence
        (√(K/3), same unit) and the state."""
        if self.viz is not None:
            residual = report["residual"]
            self.viz.submit_health(seq, t, float("nan") if residual is None else residual,
                                   RESIDUAL_THRESHOLD, report["state"])

    def _health_error(self, text: str) -> None:
        self._report_error(text, self.keys.health, None)

    def _on_health(self, query: zenoh.Query) -> None:
        query.reply(self.keys.health, schema.encode_map(
            {"t": time.time(), "seq": self._health_seq, **self.health.status()}))

    @staticmethod
    def _request(query: zenoh.Query, key: str) -> dict[str, Any] | None:
        """The msgpack map a query asking `key` by name carries; None (and no reply) for a
        query that matched `key` through a wildcard, which must not act.  SchemaError if it
        has no payload or the payload is not a map."""
        if str(query.key_expr) != key:
            return None
        if query.payload is None:
            raise SchemaError(f"a query on {key} must carry a msgpack map (an empty one to "
                              "take every default)")
        return schema.decode_map(query.payload.to_bytes())

    def _on_capture(self, query: zenoh.Query) -> None:
        """{"seconds": S (default the configured), "name": optional file name} -> what was
        written (in the service's capture directory)."""
        key = self.keys.capture
        try:
            req = self._request(query, key)
            if req is None:
                return
            if "path" in req:
                raise ValueError("a capture takes no path: it is written in the service's "
                                 "capture directory (--capture-dir); pass a file name as "
                                 "'name' at most")
            seconds = float(req.get("seconds", self.config.capture_seconds))
            reply = {"ok": True, **self.health.capture(seconds, req.get("name"))}
        except (ValueError, TypeError, OSError) as exc:
            reply = {"ok": False, "error": str(exc)}
        query.reply(key, schema.encode_map(reply))

    def _on_reload(self, query: zenoh.Query) -> None:
        """{"model": optional name of a file in --model-dir (default: the current model file,
        re-read)} -> the model now run."""
        key = self.keys.reload
        try:
            req = self._request(query, key)
            if req is None:
                return
            name = req.get("model")
            path = None if name is None else self.model_files.path_of(name)
        except (ValueError, TypeError, OSError) as exc:
            query.reply(key, schema.encode_map(self._reload_refused(exc)))
            return
        query.reply(key, schema.encode_map(self.reload(path)))

    def _reload_refused(self, exc: Exception) -> dict[str, Any]:
        """The reply to a refused reload, also said on stdout and `errors`: why, and the
        model that keeps running."""
        slot = self.slot
        text = (f"reload failed: {exc}; the running model ({slot.model_name}, "
                f"{slot.model_path or 'the default robot'}) is kept")
        print(f"hrm serve: {text}", flush=True)
        self._report_error(text, self.keys.reload, None)
        return {"ok": False, "model": slot.model_name, "model_path": slot.model_path, "error": text}

    def reload(self, path: str | None = None) -> dict[str, Any]:
        """Load model file `path` (default: the current one, re-read), test-solve it at the
        current inputs and swap it in between ticks, warm-started from the current angles;
        the health monitor settles again.  All or nothing, and it never raises (SIGHUP and
        the reload queryable both come here): a model that fails is not swapped in, and the
        reply's `error`, a line on stdout and one on `errors` say why."""
        try:
            new = self.slot.load(path)
        except Exception as exc:  # whatever a model file does, the service runs on
            return self._reload_refused(exc)
        with self.slot.lock:
            self.slot.swap(new)
            if self.ros is not None:
                self.ros.set_model(new.params, self.slot.model_name)
        self.health.new_model(new.measurement, new.effects.time_delay)
        print(f"hrm serve: reloaded {new.path}: model {self.slot.model_name}", flush=True)
        return {"ok": True, "model": self.slot.model_name, "model_path": new.path,
                "reloads": self.slot.reloads}
