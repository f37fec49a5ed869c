"""`hrm bench latency`: end-to-end latency of the service over Zenoh on loopback.

Starts `python -m service` in its own process (unless --connect names a running one),
then from this process

1. times a bare Zenoh ping-pong with that process (`estimator/ping` -> `estimator/pong`,
   echoed on a Zenoh thread with the same QoS as the estimates): the transport floor;
2. at each rate (default 100, 500, 1000, 2000 Hz) publishes cable commands of a pan
   sweep for --duration s and times, per command, publish -> receipt of the estimate
   whose input_seq names it (one perf_counter clock, so no clock offsets).

It prints p50/p90/p99/max (µs), throughput, dropped (the service's conflation count)
and lost counts, and each percentile against the same percentile of the ping: p50 / ping
p50 ("p50 ×") and p99 / ping p99 ("p99 ×").
A second table splits each latency into its legs from the timestamps the messages carry
(both processes read the same wall clock): "out" from the command's t to the start of its
solve (the hop in, decoding, any wait behind the previous tick), "solve" (the estimate's
solve_time) and "back" from the estimate's t to its receipt (encoding, the hop back, the
client's callback).

A busy computer and real-time scheduling, in the same invocation: `--load N` measures again,
against the same service, with N CPU-bound processes of the benchmark's own beside it
(normal priority, stopped at the end, each ending by itself should the benchmark die);
`--realtime[=P]` does all of it twice, the service as it is and under `hrm serve
--realtime=P` (with `--realtime-client`, this benchmark's own threads on SCHED_FIFO P too,
as a real-time controller's would be); `--qp structured osqp` does all of it per step QP
solver.  A last table puts every condition side by side: the share estimated, p50 and p99
against the quiet run of the same service, and what the path adds beyond ping + solve.

With --ros2 it measures twice in the same run, the service without and then with
`hrm serve --ros2` (a subscriber on every ROS output topic, so the CDR messages are built,
serialised and sent), and prints what the ROS topics cost the msgpack latency, per rate,
and how many ROS messages per second each topic carried; then it sends the same commands as
ROS 2 JointStates (rmw_zenoh key and attachment) and times their msgpack estimates: the
latency of the ROS input path.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from clients.health import query
from clients.sim import Pacer, RobotPublisher, trajectory
from service import realtime, schema
from service.config import ZenohOptions
from service.node import QP_SOLVERS
from service.serve import DEFAULTS as SERVICE_DEFAULTS
from solver.model_file import load_model
from solver.params import RobotParams

PING_PAYLOAD = bytes(64)
LEGS = ("out", "solve", "back")
#: one CPU-bound load process: normal scheduling whatever it inherited, ends by itself
#: after argv[1] s (should the benchmark die before stopping it)
BUSY_LOOP = ("import os, sys, time\n"
             "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
             "end = time.monotonic() + float(sys.argv[1])\n"
             "while time.monotonic() < end:\n"
             "    pass\n")


@dataclass
class Phase:
    """One measurement against one service: `load` CPU-bound processes beside it, the ping
    and a row per rate (`run_rate`); `realtime` is what the service's --realtime was granted."""

    load: int
    ping: dict[str, float]
    rows: list[dict[str, Any]] = field(default_factory=list)
    ros_rows: list[dict[str, Any]] = field(default_factory=list)
    realtime: dict[str, Any] | None = None


class CpuLoad:
    """`n` CPU-bound processes of the benchmark's own, at normal priority, for a `with`
    block: the busy computer of `--load`.  Each stops itself after `limit` s at the latest,
    and all are stopped when the block ends."""

    def __init__(self, n: int, limit: float) -> None:
        self.n, self.limit = n, limit
        self._procs: list[subprocess.Popen] = []

    def __enter__(self) -> CpuLoad:
        self._procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP, f"{self.limit:.1f}"])
                       for _ in range(self.n)]
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self._procs:
            p.terminate()
        for p in self._procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._procs = []


def phase_seconds(args: argparse.Namespace) -> float:
    """Generous bound on one phase of `measure` (s): the load processes' own time limit."""
    return 30.0 + len(args.rates) * (args.duration + 25.0) + args.pings * 0.01


@contextmanager
def realtime_client(priority: int | None) -> Iterator[None]:
    """With a priority: this thread (the publisher) and this process's Zenoh I/O threads on
    SCHED_FIFO for the block, as a real-time controller's would be, then back to normal; a
    line says so if the machine refuses it.  Children forked meanwhile run normally."""
    if priority is None:
        yield
        return
    state = realtime.RealtimeState(realtime.RealtimeOptions(priority),
                                   thread_id=threading.get_native_id())
    try:
        realtime.set_fifo(0, priority)
    except PermissionError:
        print(f"hrm bench latency: the benchmark's own threads stay at normal priority: "
              f"{realtime.fifo_denied(priority)}", flush=True)
        yield
        return
    state.fifo = True
    realtime.raise_threads(state)
    try:
        yield
    finally:
        for tid in (0, *state.io_threads, *state.python_threads):
            with suppress(ProcessLookupError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def start_service(endpoint: str, robot: str, args: list[str]) -> subprocess.Popen:
    """`python -m service` listening on `endpoint`, output discarded."""
    cmd = [sys.executable, "-m", "service", "--listen", endpoint, "--robot", robot, *args]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def query_status(session: zenoh.Session, keys: schema.Keys, timeout: float = 1.0) -> dict | None:
    """The service's status reply, or None if nobody answered."""
    return query(session, keys.status, None, timeout)


def wait_for_service(session: zenoh.Session, keys: schema.Keys, timeout: float = 20.0,
                     query_timeout: float = 0.5) -> dict:
    """Poll the status queryable (each query waiting `query_timeout` s: a loaded machine may
    answer late) until the service answers; TimeoutError after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = query_status(session, keys, query_timeout)
        if st is not None:
            return st
        time.sleep(0.1)
    raise TimeoutError(f"no service answered on {keys.status}")


class Probe:
    """Receives estimates and pongs, stamping arrival with time.perf_counter (s)."""

    def __init__(self, session: zenoh.Session, keys: schema.Keys) -> None:
        #: per command (its seq, or its t when `by_input_t`): arrival of its estimate (s)
        self.arrivals: dict[float, float] = {}
        #: per command: (out, solve, back) legs of its latency (s), see the module doc
        self.legs: dict[float, tuple[float, float, float]] = {}
        self.by_input_t = False  # ROS commands: their forwarded seq is the service's own
        self.pong = threading.Event()
        self._subs = [session.declare_subscriber(keys.shape, self._on_shape),
                      session.declare_subscriber(keys.pong, lambda s: self.pong.set())]

    def _on_shape(self, sample: zenoh.Sample) -> None:
        now, wall = time.perf_counter(), time.time()
        shape = schema.decode_map(sample.payload.to_bytes())
        seq = shape["input_t"] if self.by_input_t else shape["input_seq"]["cable_lengths"]
        self.arrivals[seq] = now
        solve = shape["solve_time"]
        self.legs[seq] = (shape["t"] - solve - shape["input_t"], solve, wall - shape["t"])

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def ping_pong(session: zenoh.Session, keys: schema.Keys, probe: Probe, count: int) -> np.ndarray:
    """Round-trip times (s) of `count` sequential 64-byte pings; timeouts are skipped."""
    pub = session.declare_publisher(keys.ping, express=True, priority=zenoh.Priority.REAL_TIME,
                                    congestion_control=zenoh.CongestionControl.DROP)
    rtt = []
    for _ in range(count):
        probe.pong.clear()
        t0 = time.perf_counter()
        pub.put(PING_PAYLOAD)
        if probe.pong.wait(1.0):
            rtt.append(time.perf_counter() - t0)
    pub.undeclare()
    return np.array(rtt)


def percentiles(x: np.ndarray) -> dict[str, float]:
    """p50, p90, p99 and max of samples in s (NaN when empty)."""
    if x.size == 0:
        return dict.fromkeys(("p50", "p90", "p99", "max"), float("nan"))
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max())}


def measured_shapes(p: RobotParams, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip (N,3) and markers (N,n,3) of the equilibria along commands L (a second pass of
    the estimator over the cycle): what a tracker on the nominal robot would see."""
    from solver.sqp import Estimator
    est = Estimator(p)
    for _ in range(2):
        shapes = [est.update(Lk, np.zeros(3)) for Lk in L]
    return np.array([e.tip for e in shapes]), np.array([e.markers for e in shapes])


def run_rate(session: zenoh.Session, pub: RobotPublisher | RosCommandPublisher, probe: Probe,
             L: np.ndarray, rate: float, duration: float,
             measured: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Publish L cyclically at `rate` Hz for `duration` s, each command with its measured
    tip and markers when `measured` is given (`--measure`, a RobotPublisher); latency and
    counts of that run."""
    keys = pub.keys
    before = wait_for_service(session, keys, 10.0, 2.0)["counters"]
    sends: dict[float, float] = {}
    pacer = Pacer(rate)
    n = max(1, round(rate * duration))
    t0 = time.perf_counter()
    for k in range(n):
        now = time.perf_counter()
        if measured is None:
            seq = pub.lengths(L[k % len(L)])
        else:  # the tracker saw the state of this command: one time for both
            t = time.time()
            seq = pub.lengths(L[k % len(L)], t=t)
            pub.markers(measured[0][k % len(L)], measured[1][k % len(L)], t=t)
        sends[seq] = now
        pacer.wait()
    elapsed = time.perf_counter() - t0
    time.sleep(0.3)  # the last estimates
    status = wait_for_service(session, keys, 10.0, 2.0)
    after = status["counters"]
    got = [s for s in sends if s in probe.arrivals]
    lat = np.array([probe.arrivals[s] - sends[s] for s in got])
    legs = np.array([probe.legs[s] for s in got]).reshape(-1, 3)
    dropped = after["dropped_by_key"]["cable_lengths"] - before["dropped_by_key"]["cable_lengths"]
    return {"rate": rate, "sent": n, "send_rate": n / elapsed, "estimated": int(lat.size),
            "throughput": lat.size / elapsed, "dropped": int(dropped),
            "lost": int(n - lat.size - dropped), **percentiles(lat),
            "legs": {name: percentiles(legs[:, k]) for k, name in enumerate(LEGS)},
            **({"health": {k: status["health"].get(k) for k in ("state", "samples")}}
               if measured is not None else {})}


def format_table(ping: dict[str, float], rows: list[dict[str, Any]]) -> str:
    """The benchmark table (µs)."""
    us = 1e6
    lines = [f"bare Zenoh ping-pong (same two processes): p50 {ping['p50'] * us:.0f} µs, "
             f"p90 {ping['p90'] * us:.0f}, p99 {ping['p99'] * us:.0f}, max {ping['max'] * us:.0f}",
             "",
             f"{'rate Hz':>8} {'sent':>6} {'estim.':>6} {'dropped':>7} {'lost':>5} "
             f"{'thru Hz':>8} {'p50 µs':>7} {'p90 µs':>7} {'p99 µs':>7} {'max µs':>8} "
             f"{'p50 ×':>6} {'p99 ×':>6}"]
    for r in rows:
        lines.append(
            f"{r['rate']:>8.0f} {r['sent']:>6d} {r['estimated']:>6d} {r['dropped']:>7d} "
            f"{r['lost']:>5d} {r['throughput']:>8.0f} {r['p50'] * us:>7.0f} {r['p90'] * us:>7.0f} "
            f"{r['p99'] * us:>7.0f} {r['max'] * us:>8.0f} {r['p50'] / ping['p50']:>6.2f} "
            f"{r['p99'] / ping['p99']:>6.2f}")
    lines += ["p50 × = p50 / ping p50; p99 × = p99 / ping p99 (the #11 targets: ≤ 1.5 and ≤ 2)", "",
              "legs of the latency, p50 / p99 µs (out: hop in + wait; back: hop back + callback)",
              f"{'rate Hz':>8} " + " ".join(f"{name:>15}" for name in LEGS)]
    for r in rows:
        cells = [f"{r['legs'][name]['p50'] * us:>7.0f} / {r['legs'][name]['p99'] * us:<5.0f}"
                 for name in LEGS]
        lines.append((f"{r['rate']:>8.0f} " + " ".join(cells)).rstrip())
    return "\n".join(lines)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("latency", help="end-to-end latency over Zenoh vs a bare round trip",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rates", type=float, nargs="+", default=[100, 500, 1000, 2000],
                   metavar="HZ", help="input rates (default: 100 500 1000 2000)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help="seconds per rate (default: %(default)s)")
    p.add_argument("--pings", type=int, default=2000, help="ping-pong round trips (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=SERVICE_DEFAULTS.max_iterations,
                   help="the service's SQP iterations per tick (default: %(default)s)")
    p.add_argument("--qp", nargs="+", choices=sorted(QP_SOLVERS), default=[SERVICE_DEFAULTS.qp],
                   metavar="SOLVER",
                   help="the service's step QP solver(s), `hrm serve --qp`: 'structured' and/or "
                        "'osqp'; two are measured one after the other and shown side by side "
                        f"(default: {SERVICE_DEFAULTS.qp})")
    p.add_argument("--load", type=int, default=0, metavar="N",
                   help="also measure with N CPU-bound processes of the benchmark's own beside "
                        "the service (a busy computer; normal priority, stopped at the end of "
                        "that phase), after the quiet run against the same service; the "
                        "ratios loaded / quiet are printed (default: 0, quiet only)")
    p.add_argument("--realtime", type=int, nargs="?", const=realtime.DEFAULT_PRIORITY,
                   default=None, metavar="PRIORITY",
                   help="measure twice: the service as it is and under `hrm serve "
                        "--realtime=PRIORITY` (default priority "
                        f"{realtime.DEFAULT_PRIORITY}); this benchmark's own threads stay at "
                        "normal priority unless --realtime-client")
    p.add_argument("--realtime-client", action="store_true",
                   help="with --realtime: this benchmark's publisher, Zenoh I/O and other Python "
                        "threads on SCHED_FIFO too while it measures the real-time service, as a "
                        "real-time controller's would be")
    p.add_argument("--spin", type=float, default=None, metavar="S",
                   help="the service's hot-poll time after an estimate (`hrm serve --spin`; "
                        "default: the service's own)")
    p.add_argument("--rerun", default=None, metavar="SINK",
                   help="the service's Rerun sink (`hrm serve --rerun`, e.g. bench.rrd), to "
                        "measure with live visualisation on (default: off)")
    p.add_argument("--ros2", action="store_true",
                   help="measure twice, without and with `hrm serve --ros2` (ROS topics subscribed), "
                        "and print what the ROS topics cost")
    p.add_argument("--serve-args", default="", metavar="ARGS",
                   help="more `hrm serve` options for the service, as one string, e.g. "
                        "'--viz-rate 10 --stale-timeout 1'")
    p.add_argument("--port", type=int, default=7451,
                   help="loopback port of the service this benchmark starts (default: 7451)")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="measure a service already running there instead of starting one")
    p.add_argument("--measure", action="store_true",
                   help="also publish a measured tip and markers (the nominal equilibrium) with "
                        "every command, so that the live health monitor runs at the command "
                        "rate: what it costs the estimator")
    p.add_argument("--robot-toml", "--model", dest="robot_toml", default=None, metavar="FILE",
                   help="the robot to run (`hrm serve --robot-toml`, e.g. examples/long.toml, "
                        "200 joints); the commands are that robot's kinematic pan sweep "
                        "(default: the paper's prototype)")
    p.add_argument("--robot", default="bench", help="robot id (default: %(default)s)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")
    p.set_defaults(func=run)


class RosCommandPublisher:
    """Cable commands as a ROS 2 node publishes them with rmw_zenoh: a JointState in CDR on
    `/cable_lengths` (domain 0) with the seq / timestamp / GID attachment.  `lengths`
    returns the command's t as the service reads it from the stamp (the estimate's input_t)."""

    def __init__(self, session: zenoh.Session, keys: schema.Keys) -> None:
        from service import ros2
        from service import ros_types as rt

        self._ros2, self._rt, self.keys = ros2, rt, keys
        topic = rt.RosTopics().cable_lengths
        node = ros2.Node(0, str(session.info.zid()), 0, "", "hrm_bench")
        self._gid = ros2.gid(node.entity_token(1, ros2.PUBLISHER, topic, rt.JOINT_STATE, ros2.TOPIC_QOS))
        self._pub = session.declare_publisher(
            ros2.data_keyexpr(0, topic, rt.JOINT_STATE), express=True,
            priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP)
        self._seq = 0

    def lengths(self, L: np.ndarray) -> float:
        rt = self._rt
        msg = rt.cable_command_message(time.time(), L)
        self._seq += 1
        att = self._ros2.attachment(self._seq, time.time_ns(), self._gid)
        self._pub.put(rt.serialize(msg), attachment=att)
        return rt.stamp_seconds(msg.header.stamp)

    def undeclare(self) -> None:
        self._pub.undeclare()


class RosCounter:
    """Subscribes to every ROS output of `hrm serve --ros2` (domain 0, no namespace) and
    counts the messages per output."""

    def __init__(self, session: zenoh.Session) -> None:
        from service.ros2 import data_keyexpr
        from service.ros_types import RosTopics

        self.counts = dict.fromkeys(RosTopics().outputs(), 0)
        self._subs = [session.declare_subscriber(data_keyexpr(0, topic, msgtype),
                                                 lambda s, name=name: self._count(name))
                      for name, (topic, msgtype) in RosTopics().outputs().items()]

    def _count(self, name: str) -> None:
        self.counts[name] += 1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def measure(args: argparse.Namespace, endpoint: str, service_args: list[str], ros: bool,
            loads: tuple[int, ...] = (0,), client_priority: int | None = None) -> list[Phase]:
    """Start the service (unless --connect), then per entry of `loads` (that many CPU-bound
    processes beside it, `CpuLoad`): ping-pong, then every rate.  With `ros` the service runs
    --ros2, every row gets its ROS messages per second per output, and the rates are run
    again with the commands sent as ROS 2 JointStates (`Phase.ros_rows`).  With
    `client_priority` this process's publisher and Zenoh threads run SCHED_FIFO meanwhile."""
    proc = None if args.connect else start_service(endpoint, args.robot,
                                                   [*service_args, *(["--ros2"] if ros else [])])
    keys = schema.Keys(args.robot)
    phases = []
    try:
        with ZenohOptions(mode="peer", connect=(endpoint,)).open() as session:
            realtime_state = wait_for_service(session, keys).get("realtime")
            probe = Probe(session, keys)
            counter = RosCounter(session) if ros else None
            pub = RobotPublisher(session, args.robot)
            params = robot_params(args)
            L = trajectory("pan", 1000.0, 2.0).commands(params)
            measured = measured_shapes(params, L) if args.measure else None
            with realtime_client(client_priority):
                for load in loads:
                    with CpuLoad(load, phase_seconds(args)):
                        run_rate(session, pub, probe, L, 200.0, 0.5, measured)  # warm-up
                        phase = Phase(load, percentiles(ping_pong(session, keys, probe, args.pings)),
                                      realtime=realtime_state)
                        for r in args.rates:
                            before = dict(counter.counts) if counter else {}
                            phase.rows.append(run_rate(session, pub, probe, L, r, args.duration, measured))
                            if counter is not None:  # over the time the commands took to send
                                took = phase.rows[-1]["sent"] / phase.rows[-1]["send_rate"]
                                phase.rows[-1]["ros_per_s"] = {k: (counter.counts[k] - before[k]) / took
                                                               for k in counter.counts}
                    phases.append(phase)
            pub.undeclare()
            if counter is not None:
                counter.close()
                time.sleep(1.5)  # past --seq-timeout: the forwarded commands' seq starts anew
                probe.by_input_t = True
                ros_pub = RosCommandPublisher(session, keys)
                phases[0].ros_rows = [run_rate(session, ros_pub, probe, L, r, args.duration)
                                      for r in args.rates]
                ros_pub.undeclare()
            probe.close()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
    return phases


def format_ros_cost(off: list[dict[str, Any]], on: list[dict[str, Any]]) -> str:
    """msgpack latency without / with --ros2 per rate (µs), and the ROS messages per second."""
    us = 1e6
    names = list(on[0]["ros_per_s"])
    lines = ["what --ros2 costs the msgpack latency (same run), µs; ROS messages/s per topic",
             f"{'rate Hz':>8} {'p50 off':>8} {'p50 on':>7} {'p99 off':>8} {'p99 on':>7} {'thru on':>8}  "
             + " ".join(f"{n:>13}" for n in names)]
    for a, b in zip(off, on, strict=True):
        lines.append(f"{a['rate']:>8.0f} {a['p50'] * us:>8.0f} {b['p50'] * us:>7.0f} "
                     f"{a['p99'] * us:>8.0f} {b['p99'] * us:>7.0f} {b['throughput']:>8.0f}  "
                     + " ".join(f"{b['ros_per_s'][n]:>13.0f}" for n in names))
    return "\n".join(lines)


def robot_params(args: argparse.Namespace) -> RobotParams:
    """The robot of --robot-toml (the service runs the same file), else the prototype."""
    return load_model(args.robot_toml)[0] if args.robot_toml else RobotParams()


def machine_summary() -> str:
    """The machine in one line: CPU model, cores, and a numpy micro-benchmark (medians of a
    10×10 float64 matrix product, the per-call overhead a tick is made of, and of a sum of
    two 10⁶-float arrays into a third, one thread's arithmetic and memory; no multi-threaded BLAS, whose
    threads wait for each other on a busy machine), so that figures from two machines can
    be told apart."""
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), "unknown CPU")

    def median_us(op: Callable[[], object], reps: int) -> float:
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            op()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e6

    rng = np.random.default_rng(0)
    m, v, out = rng.random((10, 10)), rng.random(1_000_000), np.empty(1_000_000)
    small, big = median_us(lambda: m @ m, 2000), median_us(lambda: np.add(v, v, out=out), 50)
    return (f"{cpu}, {os.cpu_count()} cores; numpy 10x10 @ {small:.2f} µs, 1e6-float sum "
            f"{big:.0f} µs (medians)")


def condition_label(qp: str, priority: int | None, phase: Phase) -> str:
    """"structured QP, SCHED_FIFO 40, load 2": what one measurement ran under."""
    if priority is None:
        sched = "normal scheduling"
    elif phase.realtime is not None and phase.realtime["policy"] == "fifo":
        sched = f"SCHED_FIFO {priority}"
    else:
        sched = f"--realtime={priority} NOT granted (normal scheduling)"
    return f"{qp} QP, {sched}, " + ("quiet" if phase.load == 0 else f"load {phase.load}")


def format_comparison(results: list[dict[str, Any]]) -> str:
    """One row per condition and rate (µs): estimated share, p50/p99, the ping, the solve,
    the ratios to the quiet phase of the same service and what the path adds beyond
    ping + solve (the #18 targets)."""
    us = 1e6
    quiet = {(r["qp"], r["realtime"], row["rate"]): row
             for r in results if r["load"] == 0 for row in r["rates"]}
    width = max(len(r["label"]) for r in results)
    lines = [f"{'condition':<{width}} {'rate':>5} {'estimated':>10} {'p50':>6} {'p99':>6} "
             f"{'ping p50/p99':>12} {'solve':>6} {'p50 vs':>7} {'p99 vs':>7} {'beyond':>7}",
             f"{'':<{width}} {'Hz':>5} {'of sent':>10} {'µs':>6} {'µs':>6} {'µs':>12} {'p50 µs':>6} "
             f"{'quiet':>7} {'quiet':>7} {'µs':>7}"]
    for r in results:
        ping = r["ping"]
        for row in r["rates"]:
            q = quiet.get((r["qp"], r["realtime"], row["rate"]))
            solve = row["legs"]["solve"]["p50"]
            ratio50 = f"{row['p50'] / q['p50']:.2f}" if q else "-"
            ratio99 = f"{row['p99'] / q['p99']:.2f}" if q else "-"
            lines.append(
                f"{r['label']:<{width}} {row['rate']:>5.0f} {100 * row['estimated'] / row['sent']:>9.1f}% "
                f"{row['p50'] * us:>6.0f} {row['p99'] * us:>6.0f} "
                f"{ping['p50'] * us:>5.0f} / {ping['p99'] * us:<4.0f} {solve * us:>6.0f} "
                f"{ratio50:>7} {ratio99:>7} {(row['p50'] - ping['p50'] - solve) * us:>7.0f}")
    lines.append("vs quiet: against the same service's quiet run in this invocation; beyond: "
                 "p50 - (ping p50 + solve p50), what the path adds to transport and physics")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.ros2 and args.connect:
        raise SystemExit("hrm bench latency: --ros2 starts the service twice; it cannot go with --connect")
    if args.connect and (len(args.qp) > 1 or args.realtime is not None):
        raise SystemExit("hrm bench latency: --qp with two solvers and --realtime start the "
                         "service per condition; they cannot go with --connect")
    if args.realtime_client and args.realtime is None:
        raise SystemExit("hrm bench latency: --realtime-client goes with --realtime")
    if args.load < 0:
        raise SystemExit("hrm bench latency: --load must be >= 0")
    endpoint = args.connect or f"tcp/127.0.0.1:{args.port}"
    service_args = ["--iterations", str(args.iterations)]
    if args.spin is not None:
        service_args += ["--spin", str(args.spin)]
    if args.robot_toml is not None:
        service_args += ["--robot-toml", os.path.abspath(args.robot_toml)]
    service_args += shlex.split(args.serve_args)
    if args.rerun is not None:
        service_args += ["--rerun", os.path.abspath(args.rerun) if args.rerun.endswith(".rrd")
                         else args.rerun]
    spin = "" if args.spin is None else f", --spin {args.spin:g} s"
    spin += "" if args.rerun is None else f", Rerun to {args.rerun}"
    spin += "" if not args.measure else ", a measured tip + markers with every command"
    robot = "" if args.robot_toml is None else f"{args.robot_toml}: "
    machine, load_at_start = machine_summary(), os.getloadavg()
    print(f"hrm bench latency: service in its own process at {endpoint}, {robot}"
          f"{robot_params(args).n_joints} joints, "
          f"{args.iterations} SQP iterations per tick{spin}; load average "
          f"{' '.join(f'{x:.2f}' for x in load_at_start)}\nmachine: {machine}", flush=True)
    loads = (0, args.load) if args.load else (0,)
    priorities = [None] if args.realtime is None else [None, args.realtime]
    results: list[dict[str, Any]] = []
    for qp in args.qp:
        for priority in priorities:
            rt = [] if priority is None else [f"--realtime={priority}"]
            client = priority if args.realtime_client else None
            for phase in measure(args, endpoint, [*service_args, "--qp", qp, *rt], False, loads, client):
                label = condition_label(qp, priority, phase)
                if len(args.qp) > 1 or len(loads) > 1 or priority is not None:
                    print(f"\n{label}:")
                print(format_table(phase.ping, phase.rows), flush=True)
                if args.measure:
                    print("live health after each rate: " + ", ".join(
                        f"{r['rate']:.0f} Hz {r['health']['state']} ({r['health']['samples']} judged)"
                        for r in phase.rows))
                results.append({"label": label, "qp": qp, "realtime": priority, "load": phase.load,
                                "granted": phase.realtime, "ping": phase.ping, "rates": phase.rows})
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if len(results) > 1:
        print("\nside by side (same invocation):")
        print(format_comparison(results))
    out: dict[str, Any] = {"ping": results[0]["ping"], "rates": results[0]["rates"],
                           "conditions": results, "load_average_at_start": load_at_start,
                           "machine": machine}
    if args.ros2:
        ros = measure(args, endpoint, [*service_args, "--qp", args.qp[0]], ros=True)[0]
        print("\nthe same with --ros2 (every ROS output subscribed):")
        print(format_table(ros.ping, ros.rows))
        print("\nthe commands as ROS 2 JointStates on /cable_lengths (the msgpack estimate timed):")
        print(format_table(ros.ping, ros.ros_rows))
        print()
        print(format_ros_cost(results[0]["rates"], ros.rows))
        out["ros2"] = {"ping": ros.ping, "rates": ros.rows, "ros_commands": ros.ros_rows}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0
