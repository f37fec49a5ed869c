"""`hrm replay FILE`: publish a recording (SPEC §6 CSV or rosbag2 bag) over Zenoh, as timed or faster.

CSV: each sample publishes, in order, its tip force (`sensor/tip_force`, when it changed),
its cable command with the recorded tensions if any (`cmd/cable_lengths`), and its measured
tip and markers (`sensor/markers`, shown in Rerun next to the estimate).

Bag (.mcap file or rosbag2 directory, topics as in docs/rosbag.md): every message of the
input topics in time order, each as its msgpack message: `cable_lengths` (with its
tensions), `tip_force` (in its frame), and `tip_measured` / `markers_measured` (one
`sensor/markers` message per measurement time).  Bad messages are skipped and counted.

Message times `t` are the wall-clock send times; the recording's own times set the pacing only.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from clients.bag_options import add_bag_arguments, is_bag
from clients.recording import Recording, read_recording
from clients.sim import Pacer, RobotPublisher, open_session
from service import schema
from service.config import add_zenoh_arguments

if TYPE_CHECKING:
    from clients import bag


def replay(pub: RobotPublisher, rec: Recording, speed: float = 1.0, rate: float | None = None,
           measured: bool = True) -> int:
    """Publish every sample; `speed` scales the recorded timing, `rate` (Hz) overrides it."""
    if rate is not None:
        pacer = Pacer(rate)
    start = time.perf_counter()
    for k in range(len(rec)):
        if rate is not None:
            pacer.wait()
        elif speed > 0:
            delay = start + (rec.t[k] - rec.t[0]) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        pub.force(rec.F[k])
        T = None if rec.T is None or not np.isfinite(rec.T[k]).all() else rec.T[k]  # a gap: none
        pub.lengths(rec.L[k], T)
        if measured:
            tip = rec.tip[k] if np.isfinite(rec.tip[k]).all() else None  # a tracker dropout
            pub.markers(tip, None if rec.markers is None else rec.markers[k])
    return len(rec)


def bag_events(streams: dict[str, bag.Stream]) -> list[tuple[float, int, str, tuple]]:
    """The input messages of a bag's streams as (t, order, kind, arguments) in time order; at
    equal t a force goes before a command and a command before a measurement (as a CSV replays)."""
    events: list[tuple[float, int, str, tuple]] = []
    if (s := streams.get("tip_force")) is not None:
        events += [(t, 0, "force", (v, frame)) for t, v, frame in zip(s.t, s.values, s.frames, strict=True)]
    s = streams["cable_lengths"]
    events += [(t, 1, "lengths", (v[:4], v[4:] if np.isfinite(v[4:]).all() else None))  # no gaps sent
               for t, v in zip(s.t, s.values, strict=True)]
    tips, marks = streams.get("tip_measured"), streams.get("markers_measured")
    measured: dict[float, list] = {}
    for k, s in enumerate((tips, marks)):
        for t, v in zip(s.t, s.values, strict=True) if s is not None else ():
            if k == 0 and not np.isfinite(v).all():
                continue  # a tracker dropout: no tip
            measured.setdefault(float(t), [None, None])[k] = v if k == 0 else v.reshape(-1, 3)
    events += [(t, 2, "markers", tuple(tm)) for t, tm in measured.items()]
    return sorted(events, key=lambda e: (e[0], e[1]))


def replay_events(pub: RobotPublisher, events: list[tuple[float, int, str, tuple]], speed: float = 1.0,
                  measured: bool = True) -> int:
    """Publish `bag_events` at their recorded timing scaled by `speed` (0 = as fast as possible);
    returns the cable commands sent."""
    start = time.perf_counter()
    sent = 0
    for t, _, kind, args in events:
        if speed > 0:
            delay = start + (t - events[0][0]) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        if kind == "force":
            pub.force(args[0], args[1], only_changes=False)
        elif kind == "lengths":
            pub.lengths(*args)
            sent += 1
        elif measured:
            pub.markers(*args)
    return sent


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("replay", help="publish a recording (SPEC §6 CSV)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="recording: CSV (SPEC §6), or a rosbag2 bag (.mcap file or directory)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0,
                   help="time scale: 1 = as recorded, 10 = ten times faster, 0 = as fast "
                        "as possible (default: %(default)s)")
    g.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="ignore the recorded times and publish at this rate (CSV only)")
    p.add_argument("--no-measured", action="store_true",
                   help="do not publish the measured tip and markers")
    p.add_argument("--robot", default=schema.DEFAULT_ROBOT, help="robot id (default: %(default)s)")
    add_bag_arguments(p)
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.speed >= 0:
        raise ValueError(f"--speed must be >= 0 (1 = as recorded, 0 = as fast as possible), got {args.speed}")
    if args.rate is not None and not args.rate > 0:
        raise ValueError(f"--rate must be a positive rate (Hz), got {args.rate}")
    events = None
    if is_bag(args.file):
        from clients import bag  # rosbags only when there is a bag to read
        if args.rate is not None:
            raise ValueError("--rate applies to CSV recordings; a bag replays at its own timing (--speed)")
        streams = bag.read_streams(args.file, bag.bag_topics(args))
        events = bag_events(streams)
        skipped = sum(len(s.rejected) for s in streams.values())
        if skipped:
            print(f"hrm replay: skipped {skipped} messages that break the contract", file=sys.stderr)
        span = events[-1][0] - events[0][0]
    else:
        rec = read_recording(args.file)
        span = float(np.ptp(rec.t)) if len(rec) else 0.0
    with open_session(args) as session:
        pub = RobotPublisher(session, args.robot)
        time.sleep(0.3)  # let the subscription declarations arrive
        t0 = time.perf_counter()
        if events is None:
            n = replay(pub, rec, args.speed, args.rate, not args.no_measured)
        else:
            n = replay_events(pub, events, args.speed, not args.no_measured)
        elapsed = time.perf_counter() - t0
        pub.undeclare()
    what = "samples" if events is None else "commands"
    print(f"hrm replay: {n} {what} ({span:.2f} s recorded) in {elapsed:.2f} s on {pub.keys.cable_lengths}")
    return 0
