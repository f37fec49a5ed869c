"""The Zenoh estimator service: one session, latest-wins inputs, one estimator thread.

Data flow per cable-length message:

    Zenoh ring channels (cable_lengths, tip_force; Rust side, no Python on arrival)
                    │ emptied by the estimator thread, no decoding (service.conflation)
                    ▼
    decode + validate + seq check from the newest back to a good one  ──bad──► errors
                    │ good: the newest command wins; the older ones are queued and
                    │ validated while the estimator waits (one per tick under a flood);
                    │ good ones count as dropped, bad ones get their error
                    ▼
    Estimator.update(L, newest tip force)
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
input.  Nothing queues without bound: the rings are fixed (`INPUT_RING`), the statistics
fixed buffers.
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
from solver.model_file import load_measurement, load_model
from solver.params import RobotParams
from solver.sqp import Estimate, Estimator, solve_equilibrium

from . import realtime, schema
from .capture_store import DEFAULT_KEEP, DEFAULT_MAX_MB, CaptureStore
from .config import ZenohOptions, model_name
from .conflation import LatestWins
from .election import Election, candidate_prefix, make_instance, robot_hash
from .health import RESIDUAL_THRESHOLD
from .model_files import ModelFiles
from .monitor import LiveHealth
from .realtime import RealtimeOptions, RealtimeState
from .schema import CableCommand, Keys, MarkerObservation, SchemaError, TipForce

if TYPE_CHECKING:
    from .ros2 import Ros2Options  # imported (with rosbags) only when --ros2 is given


@dataclass(frozen=True)
class ServiceConfig:
    """Everything `hrm serve` configures; see `clients.cli` for the options."""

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
#: default: the faster, docs/benchmarks.md) or the lifted O(n) step on OSQP (`solver.lifted`)
QP_SOLVERS = {"structured": "structured", "osqp": "lifted"}
#: samples each input ring holds (over a second at 1 kHz); only a stalled estimator fills it
INPUT_RING = 2048
#: period of the watchdog: idle tip forces validated, stale input flagged (s)
WATCH_PERIOD = 0.1
#: conflated inputs validated after each estimate when the estimator never waits (a flood)
VALIDATE_PER_TICK = 1
#: conflated tip forces the watchdog validates per period
WATCH_VALIDATE = 256


class RollingStats:
    """The last `size` samples of a quantity, for percentiles (fixed memory)."""

    def __init__(self, size: int = 4096) -> None:
        self._buf = np.zeros(size)
        self._n = 0

    def add(self, x: float) -> None:
        self._buf[self._n % self._buf.size] = x
        self._n += 1

    def summary(self) -> dict[str, float | int]:
        """count, mean, p50, p90, p99 and max (same unit as the samples)."""
        v = self._buf[: min(self._n, self._buf.size)]
        if v.size == 0:
            return {"count": 0}
        p50, p90, p99 = np.percentile(v, [50, 90, 99])
        return {"count": self._n, "mean": float(v.mean()), "p50": float(p50),
                "p90": float(p90), "p99": float(p99), "max": float(v.max())}


class Service:
    """The running estimator node.  `start()`, then `close()` (idempotent) to shut down."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        self.params = config.params
        self.effects = config.effects
        self.model = model_name(config.effects)
        self.model_path = config.model_path
        self.model_files = ModelFiles(config.model_dir)
        self.estimator = config.estimator(config.params, config.effects)
        self._model_lock = threading.Lock()  # held by a tick; a reload swaps between ticks
        self.reloads = 0
        self.health = LiveHealth(
            config.params.n_joints, config.measurement, config.effects.time_delay,
            self._publish_health, self._health_error,
            CaptureStore(config.capture_dir, config.capture_keep, config.capture_max_mb),
            config.capture_seconds, config.capture_on_drift, self._show_health,
            lambda: self._take_markers(None, wait=True))
        self._lock = threading.Lock()  # guards the force, the seq guard and the counters
        self._force_lock = threading.Lock()  # one drainer of the force ring at a time, in order
        self._marker_lock = threading.Lock()  # the same for the markers ring
        self._markers_missed = 0  # seq gaps on sensor/markers: lost, or overwritten in the ring
        self._health_seq = 0  # seq of the published estimator/health messages (SPEC §5)
        self._health_lock = threading.Lock()
        self._force: TipForce | None = None
        self._force_used = True
        self._seq = schema.SeqGuard(config.seq_timeout)  # markers (the rings have their own)
        self._commands: LatestWins | None = None
        self._forces: LatestWins | None = None
        self._last_command: tuple[float, int] | None = None  # (monotonic arrival, seq)
        self._stale = False
        self._stale_events = 0
        self._received = {"markers": 0}  # the rings count their own
        self._rejected = {"cable_lengths": 0, "tip_force": 0, "markers": 0}
        self._forces_dropped = 0
        self._estimated = 0
        self._statuses = dict.fromkeys(schema.STATUSES, 0)
        self.latency = RollingStats()
        self.service_time = RollingStats()
        self.solve_time = RollingStats()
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

            self.viz = VizProcess(self.params, self.config.rerun, self.config.viz_rate,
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
        self._commands = LatestWins(
            self._command_ring.handler, k.cable_lengths, schema.decode_cable_lengths,
            lambda exc: self._reject("cable_lengths", k.cable_lengths, exc), self.config.seq_timeout)
        self._forces = LatestWins(
            self._force_ring.handler, k.tip_force, schema.decode_tip_force,
            lambda exc: self._reject("tip_force", k.tip_force, exc), self.config.seq_timeout)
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

            self.ros = RosBridge(s, self.config.ros2, self.params, k, self.model,
                                 self.config.seq_timeout, self._reject).start()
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

    # -- input callbacks (Zenoh threads) -------------------------------------------------------
    def _reject(self, name: str, key: str, exc: SchemaError | ValueError) -> None:
        with self._lock:
            self._rejected[name] += 1
        seq = exc.seq if isinstance(exc, SchemaError) else None
        if self.active:
            self._error_pub.put(schema.encode_error(time.time(), str(exc), key, seq))

    def _admit_marker(self, payload: bytes) -> MarkerObservation | None:
        """Decode, validate and seq-check one measurement; None (and an error) if bad."""
        key = self.keys.markers
        try:
            obs = schema.decode_markers(payload, self.params.n_joints)
            with self._lock:
                prev = self._seq.check(key, obs.seq, time.monotonic())
        except SchemaError as exc:
            self._reject("markers", key, exc)
            obs = None
        else:
            if prev is not None and obs.seq > prev + 1:
                self._markers_missed += obs.seq - prev - 1
        # counted once judged, so that a status showing it also shows its outcome
        self._received["markers"] += 1
        return obs

    def _take_force(self, validate: int = 0) -> None:
        """Keep the newest good tip force waiting in its ring (a good force replaced before an
        estimate used it counts as dropped), then validate up to `validate` conflated ones."""
        assert self._forces is not None
        with self._force_lock:
            force = self._forces.take()
            if force is not None:
                with self._lock:
                    if not self._force_used:
                        self._forces_dropped += 1
                    self._force, self._force_used = force, False
            self._forces.validate(validate)

    def _take_command(self, sample: zenoh.Sample | None) -> tuple[CableCommand, float] | None:
        """The newest good command (`sample` or a later one in the ring) and when it was taken,
        or None; the newest tip force is taken too.  The older commands are queued for
        `_validate_conflated`, so this costs the same whatever the backlog."""
        assert self._commands is not None
        self._take_force()
        cmd = self._commands.take(sample)
        if cmd is None:
            return None
        with self._lock:
            self._last_command = (time.monotonic(), cmd.seq)
        return cmd, time.perf_counter()

    def _validate_conflated(self, budget: int) -> bool:
        """Validate up to `budget` queued conflated commands, else tip forces (skipped while
        the watchdog holds them); True if there was any to validate."""
        assert self._commands is not None and self._forces is not None
        done = self._commands.validate(budget)
        if done < budget and self._forces.pending and self._force_lock.acquire(blocking=False):
            try:
                done += self._forces.validate(budget - done)
            finally:
                self._force_lock.release()
        return done > 0

    def _on_ping(self, sample: zenoh.Sample) -> None:
        """Bare Zenoh round trip for `hrm bench latency`: echo the payload on `pong`."""
        self._pong_pub.put(sample.payload)

    def _take_markers(self, budget: int | None, wait: bool) -> int:
        """Take up to `budget` (None: all) measurements out of their ring, validated, to the
        health monitor and Rerun; how many were taken (0 if another thread is at it and not
        `wait`)."""
        if not self._marker_lock.acquire(blocking=wait):
            return 0
        ring = self._marker_ring.handler
        taken = 0
        try:
            while budget is None or taken < budget:
                sample = ring.try_recv()
                if sample is None:
                    break
                taken += 1
                obs = self._admit_marker(sample.payload.to_bytes())
                if obs is not None:
                    self.health.measured(obs)
                    if self.viz is not None:
                        self.viz.submit_measurement(obs)
        finally:
            self._marker_lock.release()
        return taken

    def _monitor_step(self) -> bool:
        """Between ticks: one measurement paired, else one taken out of its ring (one piece of
        work per look at the command ring); True if it did either."""
        return self.health.pair(1, wait=False) > 0 or self._take_markers(1, wait=False) > 0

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
        so the poll lasts at most `realtime.FIFO_SPIN` and the thread then blocks, which gives
        the core to ordinary tasks between commands; a flood that never lets it block gets a
        `FIFO_REST` sleep every `FIFO_MAX_RUN` s."""
        fifo = self._enter_realtime()
        spin = realtime.spin_limit(self.config.spin, fifo)
        if spin > 0:
            # Zenoh's Python callbacks (queries, pings) and the other threads get the GIL within 50 µs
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
                if self._validate_conflated(1) or self._monitor_step():
                    continue
                if time.perf_counter() < hot_until:
                    os.sched_yield()  # hot, yet any runnable thread on this core goes first
                    continue
                try:
                    sample = ring.recv()
                except zenoh.ZError:  # the ring was undeclared: shutting down
                    return
                awake_since = time.perf_counter()
            item = self._take_command(sample)
            if item is not None:
                with self._model_lock:
                    self._estimate(*item)
                self._validate_conflated(VALIDATE_PER_TICK)  # a flood never lets it wait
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
            self._take_force(validate=WATCH_VALIDATE)
            self._check_stale()
            if self.realtime is not None:  # Zenoh starts I/O threads as links come up
                realtime.raise_threads(self.realtime)

    def input_state(self) -> dict[str, Any]:
        """Freshness of the command stream: "waiting" (none yet), "fresh" or "stale".

        Stale: no command for more than `config.stale_timeout` s (a lost publisher).  The
        service then publishes nothing (it never repeats an old estimate as a new one);
        the last estimate's `input_t` tells its age, and this state says so explicitly.
        """
        with self._lock:
            last = self._last_command
        if last is None:
            return {"state": "waiting", "stale": False, "age": None, "last_seq": None,
                    "stale_timeout": self.config.stale_timeout, "stale_events": self._stale_events}
        age = time.monotonic() - last[0]
        stale = age > self.config.stale_timeout
        return {"state": "stale" if stale else "fresh", "stale": stale, "age": age,
                "last_seq": last[1], "stale_timeout": self.config.stale_timeout,
                "stale_events": self._stale_events}

    def _check_stale(self) -> None:
        """On the fresh -> stale transition, count it and say so once on `errors`."""
        st = self.input_state()
        if st["stale"] and not self._stale:
            self._stale_events += 1
        if st["stale"] and not self._stale and self.active:
            self._error_pub.put(schema.encode_error(
                time.time(), f"input stale: no cable command for {st['age']:.2f} s (timeout "
                f"{self.config.stale_timeout} s); no estimates until one arrives",
                self.keys.cable_lengths, st["last_seq"]))
        self._stale = st["stale"]

    def _estimate(self, cmd: CableCommand, arrived: float) -> None:
        with self._lock:
            force, self._force_used = self._force, True
        F = np.zeros(3) if force is None else force.force
        frame = "base" if force is None else force.frame
        saved = self.estimator.joint_angles
        try:
            est = self.estimator.update(cmd.lengths, F, frame=frame)
            self._check_rated_tension(est, cmd, F, frame, saved)
        except ValueError as exc:
            self.estimator.reset(theta0=saved)
            self._reject("cable_lengths", self.keys.cable_lengths,
                         SchemaError(str(exc), cmd.seq))
            return
        input_seq = (cmd.seq, -1 if force is None else force.seq)
        input_t = cmd.t if force is None else max(cmd.t, force.t)
        now = time.time()
        if self.active:  # a standby keeps its state warm but never double-publishes
            self._shape_pub.put(schema.encode_shape(now, self._estimated, est, input_seq,
                                                    input_t, self.model))
            if self.ros is not None:
                self.ros.submit(self._estimated, est, input_seq, input_t)
        done = time.perf_counter()
        self._estimated += 1
        self._statuses[est.status] += 1
        latency = now - cmd.t
        self.latency.add(latency)
        self.service_time.add(done - arrived)
        self.solve_time.add(est.solve_time)
        self.health.estimated(input_t, est, cmd.lengths, F, frame, cmd.tensions, self._estimated - 1)
        if self.viz is not None:
            self.viz.submit(cmd, est, latency)

    def _check_rated_tension(
        self, est: Estimate, cmd: CableCommand, F: np.ndarray, frame: str,
        saved: np.ndarray | None,
    ) -> None:
        """ValueError if the command's equilibrium needs more than the rated tension.

        The tick estimate is a cheap first test; only when it exceeds the rating is the
        equilibrium solved to convergence (from the previous state) to confirm.
        """
        rated = self.params.cable_rated_tension
        if float(np.max(est.tensions)) <= rated:
            return
        ref = solve_equilibrium(self.params, cmd.lengths, F, theta0=saved, frame=frame,
                                effects=self.effects)
        worst = float(np.max(ref.tensions))
        if worst > rated:
            j = int(np.argmax(ref.tensions))
            raise ValueError(f"command needs {worst:.1f} N in cable {j} at equilibrium, more "
                             f"than the rated {rated:.1f} N; rejected, state kept")

    # -- status queryable -----------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Configuration, parameters, model, counters and latency statistics (SI units)."""
        rings = {"cable_lengths": self._commands, "tip_force": self._forces}
        ring = {name: r.counters() if r is not None else dict.fromkeys(
            ("received", "conflated", "unvalidated", "pending"), 0) for name, r in rings.items()}
        with self._lock:
            received = dict(self._received)
            rejected = dict(self._rejected)
            forces_dropped = self._forces_dropped
        for name, c in ring.items():
            received[name] = c["received"]
        dropped = {name: c["conflated"] + c["unvalidated"] for name, c in ring.items()}
        dropped["tip_force"] += forces_dropped
        return {
            "t": time.time(), "pid": os.getpid(), "uptime": time.time() - self._started,
            "keys": {name: getattr(self.keys, name) for name in (
                "cable_lengths", "tip_force", "markers", "shape", "status", "errors", "alive",
                "ping", "pong")},
            "config": self.config.describe(),
            "params": self.params.to_dict(),
            "model": self.model, "effects": self.effects.to_dict(),
            "model_path": self.model_path, "reloads": self.reloads,
            "health": self.health.status(),
            "role": "active" if self.active else "standby",
            "instance": self._instance, "robot_hash": self.robot_hash,
            "active_instance": self._winner,
            "candidates": [] if self._election is None else self._election.candidates(),
            "ignored_candidates": {} if self._election is None else self._election.ignored(),
            "input": self.input_state(),
            "counters": {
                "received": sum(received.values()), "estimated": self._estimated,
                "dropped": sum(dropped.values()), "rejected": sum(rejected.values()),
                "received_by_key": received, "dropped_by_key": dropped,
                "rejected_by_key": rejected, "statuses": dict(self._statuses),
                "unvalidated_by_key": {n: c["unvalidated"] for n, c in ring.items()},
                "markers_missed": self._markers_missed,
                "pending_by_key": {n: c["pending"] for n, c in ring.items()},
            },
            "latency": self.latency.summary(),
            "service_time": self.service_time.summary(),
            "solve_time": self.solve_time.summary(),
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
        if self.active and self._session is not None:
            self._error_pub.put(schema.encode_error(time.time(), text, self.keys.health, None))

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
            reply = {"ok": True, **self.reload(path)}
        except (ValueError, TypeError, OSError) as exc:
            reply = {"ok": False, "error": str(exc)}
        query.reply(key, schema.encode_map(reply))

    def reload(self, path: str | None = None) -> dict[str, Any]:
        """Load model file `path` (default: the current one, re-read) and swap it in between
        ticks, warm-started from the current angles; the health monitor settles again.
        ValueError (the model kept) if the file is bad or has another number of joints."""
        path = path or self.model_path
        if not path:
            raise ValueError("no model file to reload: the service runs the default model "
                             "(start it with --model FILE, or name one)")
        params, effects = load_model(path)
        measurement = load_measurement(path)
        if params.n_joints != self.params.n_joints:
            raise ValueError(f"{path}: {params.n_joints} joints, the running model has "
                             f"{self.params.n_joints}; restart the service for another robot")
        est = self.config.estimator(params, effects)
        with self._model_lock:
            theta = self.estimator.joint_angles
            if theta is not None:
                est.reset(theta0=theta)
            self.estimator, self.params, self.effects = est, params, effects
            self.model, self.model_path = model_name(effects), str(path)
            self.reloads += 1
            if self.ros is not None:
                self.ros.set_model(params, self.model)
        self.health.new_model(measurement, effects.time_delay)
        print(f"hrm serve: reloaded {path}: model {self.model}", flush=True)
        return {"model": self.model, "model_path": str(path), "reloads": self.reloads}
