"""`hrm demo`: the service, a simulated robot and a Rerun recording, in one command.

Starts `python -m service` (embedded peer mode on loopback, Rerun saved to an .rrd
file), publishes the `demo` trajectory of `hrm sim` (pan, tilt and diagonal sweeps, a
circle of bending directions, the paper's load steps) from this process, collects the
estimates, stops the service, and prints a summary: end-to-end latency, solve times,
dropped inputs, and the tip error of the real-time estimates against the converged
model (continuation through every command, |M| < 1e-9 N·m).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from clients.bench_latency import percentiles, start_service, wait_for_service
from clients.sim import Pacer, RobotPublisher, trajectory
from service import schema
from service.config import ZenohOptions
from service.node import QP_SOLVERS
from service.serve import DEFAULTS as SERVICE_DEFAULTS
from solver.params import RobotParams
from solver.sqp import EQUILIBRIUM_TOLERANCE, Estimator


class Collector:
    """Keeps every estimate and error, with its arrival time (time.perf_counter, s)."""

    def __init__(self, session: zenoh.Session, keys: schema.Keys) -> None:
        self._lock = threading.Lock()
        self.shapes: dict[int, tuple[float, dict[str, Any]]] = {}
        self.errors: list[dict[str, Any]] = []
        self._subs = [session.declare_subscriber(keys.shape, self._on_shape),
                      session.declare_subscriber(keys.errors, self._on_error)]

    def _on_shape(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        shape = schema.decode_shape(sample.payload.to_bytes())
        with self._lock:
            self.shapes[shape["input_seq"]["cable_lengths"]] = (now, shape)

    def _on_error(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.errors.append(schema.decode_map(sample.payload.to_bytes()))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def reference_tips(p: RobotParams, L: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Converged tips (N, 3) m by continuation through every command, as the service saw them."""
    ref = Estimator(p, max_iterations=200, tolerance=EQUILIBRIUM_TOLERANCE)
    return np.array([ref.update(L[k], F[k]).tip for k in range(len(L))])


def summary(p: RobotParams, L: np.ndarray, F: np.ndarray, sends: np.ndarray,
            col: Collector, elapsed: float) -> str:
    """The printed table: latency, solve time, counts and tip error."""
    seqs = np.array(sorted(col.shapes))
    shapes = [col.shapes[s][1] for s in seqs]
    lat = np.array([col.shapes[s][0] for s in seqs]) - sends[seqs]
    solve = np.array([s["solve_time"] for s in shapes])
    tip = np.array([s["tip_position"] for s in shapes])
    err = np.linalg.norm(tip - reference_tips(p, L, F)[seqs], axis=1)
    statuses = {k: sum(s["status"] == k for s in shapes) for k in schema.STATUSES}
    us, mm = 1e6, 1e3
    lp, sp, ep = percentiles(lat), percentiles(solve), percentiles(err)
    rows = [
        ("commands sent / estimated", f"{len(L)} / {len(seqs)} in {elapsed:.1f} s "
                                      f"({len(L) / elapsed:.0f} Hz)"),
        ("dropped (conflated) / errors", f"{len(L) - len(seqs)} / {len(col.errors)}"),
        ("statuses", ", ".join(f"{k} {v}" for k, v in statuses.items())),
        ("end-to-end latency (µs)", f"p50 {lp['p50'] * us:.0f}, p90 {lp['p90'] * us:.0f}, "
                                    f"p99 {lp['p99'] * us:.0f}, max {lp['max'] * us:.0f}"),
        ("solve time (µs)", f"p50 {sp['p50'] * us:.0f}, p90 {sp['p90'] * us:.0f}, "
                            f"p99 {sp['p99'] * us:.0f}, max {sp['max'] * us:.0f}"),
        ("tip error vs converged (mm)", f"mean {err.mean() * mm:.4f}, p99 {ep['p99'] * mm:.4f}, "
                                        f"max {ep['max'] * mm:.4f}"),
    ]
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"  {name:<{width}}  {value}" for name, value in rows)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="service + simulated robot + Rerun recording, "
                                           "with a summary (start here)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rrd", default="hrm_demo.rrd", metavar="FILE",
                   help="Rerun recording to write (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                   help="command rate (default: %(default)s)")
    p.add_argument("--duration", type=float, default=8.0, metavar="S",
                   help="length of the scripted session (default: %(default)s)")
    p.add_argument("--port", type=int, default=7452,
                   help="loopback port of the demo's service (default: %(default)s)")
    p.add_argument("--qp", choices=sorted(QP_SOLVERS), default=SERVICE_DEFAULTS.qp,
                   help="the service's step QP solver, `hrm serve --qp` (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    p = RobotParams()
    robot = "demo"
    keys = schema.Keys(robot)
    rrd = Path(args.rrd).resolve()
    endpoint = f"tcp/127.0.0.1:{args.port}"
    traj = trajectory("demo", args.rate, args.duration)
    L = traj.commands(p)
    print(f"hrm demo: service on {endpoint}, {len(L)} commands at {args.rate:.0f} Hz "
          f"(pan, tilt, diagonal sweeps, circle, loads 0-100 g), {args.qp} QP, Rerun -> {rrd}",
          flush=True)
    proc = start_service(endpoint, robot, ["--rerun", str(rrd), "--qp", args.qp])
    try:
        with ZenohOptions(mode="peer", connect=(endpoint,)).open() as session:
            wait_for_service(session, keys)
            col = Collector(session, keys)
            pub = RobotPublisher(session, robot)
            sends = np.zeros(len(L))
            pacer = Pacer(args.rate)
            t0 = time.perf_counter()
            for k in range(len(L)):
                pub.force(traj.F[k])
                sends[k] = time.perf_counter()
                pub.lengths(L[k])
                pacer.wait()
            elapsed = time.perf_counter() - t0
            time.sleep(0.3)
            col.close()
            pub.undeclare()
    finally:
        proc.terminate()
        proc.wait(20)
    print(summary(p, L, traj.F, sends, col, elapsed))
    print(f"\nRerun recording: {rrd}\n  open it with:  rerun {rrd}"
          f"\n  (or watch live: hrm serve --rerun spawn, then hrm sim demo)")
    return 0
