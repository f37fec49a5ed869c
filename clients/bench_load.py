"""`hrm bench overload` and `hrm bench soak`: the service under sustained input, measured.

Starts `python -m service` in its own process (as `hrm bench latency` does), then
publishes cable commands of a pan sweep at --rate Hz for --duration s and reports,
per window of --window s:

- the service's resident memory (VmRSS of its process, MiB),
- estimates received and their rate, commands conflated away (latest-wins `dropped`),
- the latency from publish to receipt of the estimate naming that command (µs, one
  perf_counter clock in this process), p50 / p99 / max.

Every estimate is checked to be for a real input: its `input_seq` names a command that
was sent, later than the one of the previous estimate, never repeated.

`overload` defaults to 10 kHz for 30 s (faster than the service's own pace: it keeps
estimating the newest command), after a --baseline-duration s run at --baseline-rate
(1 kHz) against the same service: it prints the ratio of the estimate rates, flood /
baseline (the target is >= 0.8: a flood must not starve the estimator, whose tick costs
the same whatever the backlog; see `service.conflation`).  `soak` defaults to 1 kHz for
600 s (memory and latency must not grow).  Both print a table and, with --json, the report.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from clients.bench_latency import query_status, start_service, wait_for_service
from clients.sim import RobotPublisher, trajectory
from service import schema
from service.config import DEFAULT_ENDPOINT, ZenohOptions
from service.serve import DEFAULTS as SERVICE_DEFAULTS
from solver.params import RobotParams


def rss_mib(pid: int) -> float:
    """Resident set size of process `pid` (MiB), from /proc (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


class ShapeCheck:
    """Receives estimates: arrival times per input seq, and violations of "a real input, once"."""

    def __init__(self, session: zenoh.Session, keys: schema.Keys, sent: dict[int, float]) -> None:
        self.sent = sent
        self.arrivals: dict[int, float] = {}
        self.bad: list[str] = []
        self._last = -1
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.shape, self._on_shape)

    def _on_shape(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        seq = schema.decode_shape(sample.payload.to_bytes())["input_seq"]["cable_lengths"]
        with self._lock:
            if seq not in self.sent:
                self.bad.append(f"estimate for seq {seq}, which was never sent")
            elif seq <= self._last:
                self.bad.append(f"estimate for seq {seq} after one for seq {self._last}")
            self._last = max(self._last, seq)
            self.arrivals[seq] = now

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class LoadReport:
    """What `run_load` measured; `windows` holds one dict per window."""

    rate: float
    duration: float
    sent: int = 0
    received: int = 0
    arrived: int = 0
    dropped: int = 0
    bad: list[str] = field(default_factory=list)
    windows: list[dict[str, Any]] = field(default_factory=list)

    def rss_growth(self, skip: int = 1) -> float:
        """RSS of the last window minus the first after `skip` warm-up windows (MiB)."""
        rss = [w["rss_mib"] for w in self.windows]
        return rss[-1] - rss[min(skip, len(rss) - 1)]

    def to_dict(self) -> dict[str, Any]:
        return {"rate": self.rate, "duration": self.duration, "sent": self.sent,
                "received": self.received, "arrived": self.arrived, "dropped": self.dropped,
                "bad": self.bad[:10],
                "rss_growth_mib": self.rss_growth(), "windows": self.windows}


def _window(t: float, sent: dict[int, float], arrivals: dict[int, float], seqs: range,
            rss: float, span: float) -> dict[str, Any]:
    lat = np.array([arrivals[s] - sent[s] for s in seqs if s in arrivals]) * 1e6
    got = len(lat)
    row: dict[str, Any] = {"t": round(t, 2), "rss_mib": round(rss, 2), "sent": len(seqs),
                           "estimates": got, "estimate_rate": got / span}
    if got:
        row.update(p50_us=float(np.percentile(lat, 50)), p99_us=float(np.percentile(lat, 99)),
                   max_us=float(lat.max()))
    return row


def run_load(session: zenoh.Session, pid: int, robot: str, rate: float, duration: float,
             window: float = 1.0) -> LoadReport:
    """Publish commands at `rate` Hz (average; bursts catch up) for `duration` s and measure."""
    p = RobotParams()
    L = trajectory("pan", 1000.0, 2.0).commands(p)  # a 2 s sweep, cycled
    keys = schema.Keys(robot)
    pub = RobotPublisher(session, robot)
    sent: dict[int, float] = {}
    check = ShapeCheck(session, keys, sent)
    before = (query_status(session, keys) or {}).get("counters", {})
    report = LoadReport(rate, duration)
    time.sleep(0.3)
    t0 = time.perf_counter()
    next_window, first_seq, n = t0 + window, 0, 0
    while (now := time.perf_counter()) - t0 < duration:
        if n < rate * (now - t0):
            sent[pub.seq["cable_lengths"]] = time.perf_counter()
            pub.lengths(L[n % len(L)])
            n += 1
        else:
            time.sleep(min(0.0005, 1.0 / rate))
        if now >= next_window:
            report.windows.append(_window(now - t0, sent, check.arrivals, range(first_seq, n),
                                          rss_mib(pid), window))
            first_seq, next_window = n, next_window + window
    time.sleep(0.5)  # let the last estimates arrive
    report.windows.append(_window(time.perf_counter() - t0, sent, check.arrivals,
                                  range(first_seq, n), rss_mib(pid), window))
    after = (query_status(session, keys) or {}).get("counters", {})
    check.close()
    pub.undeclare()
    report.sent, report.received, report.bad = n, len(check.arrivals), list(check.bad)
    report.dropped = after.get("dropped", 0) - before.get("dropped", 0)
    report.arrived = after.get("received", 0) - before.get("received", 0)
    return report


def estimate_rate(r: LoadReport) -> float:
    """Estimates received per second of the run (Hz)."""
    return r.received / r.duration


def flood_ratio(baseline: LoadReport, flood: LoadReport) -> float:
    """Estimate rate under the flood / estimate rate at the baseline input rate."""
    return estimate_rate(flood) / max(estimate_rate(baseline), 1e-9)


def format_report(r: LoadReport) -> str:
    """A table of the windows and a summary line."""
    lines = ["    t (s)  RSS (MiB)   sent  estimates  est/s   p50 (µs)   p99 (µs)   max (µs)"]
    for w in r.windows:
        lines.append(f"{w['t']:9.1f}{w['rss_mib']:11.2f}{w['sent']:7d}{w['estimates']:11d}"
                     f"{w['estimate_rate']:7.0f}{w.get('p50_us', float('nan')):11.0f}"
                     f"{w.get('p99_us', float('nan')):11.0f}{w.get('max_us', float('nan')):11.0f}")
    lines.append(f"sent {r.sent} commands ({r.sent / r.duration:.0f} Hz), {r.arrived} reached the "
                 f"service, {r.received} estimates ({r.received / r.duration:.0f} Hz), "
                 f"{r.dropped} conflated (latest wins), "
                 f"RSS growth {r.rss_growth():+.2f} MiB after the first window, "
                 f"{len(r.bad)} estimates not for a real input")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Start the service, load it, print (and optionally save) the report."""
    proc = start_service(args.endpoint, args.robot, ["--iterations", str(args.iterations)])
    baseline = None
    try:
        with ZenohOptions(mode="peer", connect=(args.endpoint,)).open() as session:
            wait_for_service(session, schema.Keys(args.robot))
            if args.baseline_duration > 0:
                baseline = run_load(session, proc.pid, args.robot, args.baseline_rate,
                                    args.baseline_duration, args.window)
            report = run_load(session, proc.pid, args.robot, args.rate, args.duration, args.window)
    finally:
        proc.terminate()
        proc.wait(10)
    out = report.to_dict()
    if baseline is not None:
        print(f"hrm bench {args.bench}: baseline {args.baseline_rate:.0f} Hz for "
              f"{args.baseline_duration:.0f} s")
        print(format_report(baseline))
        out["baseline"] = baseline.to_dict()
    print(f"hrm bench {args.bench}: {args.rate:.0f} Hz for {args.duration:.0f} s, "
          f"service pid {proc.pid}, {args.iterations} iterations per tick")
    print(format_report(report))
    if baseline is not None:
        out["rate_ratio"] = ratio = flood_ratio(baseline, report)
        print(f"estimate rate at {args.rate:.0f} Hz input / at {args.baseline_rate:.0f} Hz: "
              f"{estimate_rate(report):.0f} / {estimate_rate(baseline):.0f} Hz = {ratio:.2f} "
              f"(target >= 0.8)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 1 if report.bad or (baseline is not None and baseline.bad) else 0


def _add(subparsers: argparse._SubParsersAction, name: str, rate: float, duration: float,
         window: float, baseline: float, help_: str) -> None:
    p = subparsers.add_parser(name, help=help_, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=rate, help="commands per second (default: %(default)s)")
    p.add_argument("--duration", type=float, default=duration, help="seconds (default: %(default)s)")
    p.add_argument("--window", type=float, default=window,
                   help="seconds per table row (default: %(default)s)")
    p.add_argument("--baseline-rate", type=float, default=1000.0, metavar="HZ",
                   help="input rate of the baseline run before the main one (default: %(default)s)")
    p.add_argument("--baseline-duration", type=float, default=baseline, metavar="S",
                   help="seconds of the baseline run, 0 = none; the estimate rates' ratio "
                        "main / baseline is printed (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=SERVICE_DEFAULTS.max_iterations,
                   help="service SQP iterations per tick (default: %(default)s)")
    p.add_argument("--robot", default="bench")
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT.replace("7450", "7452"),
                   help="where the service listens (default: %(default)s)")
    p.add_argument("--json", metavar="FILE", default=None, help="also write the report as JSON")
    p.set_defaults(func=run)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    _add(subparsers, "overload", 10_000.0, 30.0, 3.0, 10.0,
         "publish faster than the service estimates; RSS, rate vs 1 kHz, conflation")
    _add(subparsers, "soak", 1000.0, 600.0, 30.0, 0.0,
         "long run at 1 kHz; memory and latency growth")
