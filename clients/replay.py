"""`hrm replay FILE`: publish a recording (SPEC §6 CSV) over Zenoh at its own timing or faster.

Each sample publishes, in order, its tip force (`sensor/tip_force`, when it changed), its
cable command with the recorded tensions if any (`cmd/cable_lengths`), and its measured
tip and markers (`sensor/markers`, shown in Rerun next to the estimate).  Message times
`t` are the wall-clock send times; the recording's own times set the pacing only.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from clients.recording import Recording, read_recording
from clients.sim import Pacer, RobotPublisher, open_session
from service import schema
from service.config import add_zenoh_arguments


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


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("replay", help="publish a recording (SPEC §6 CSV)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="recording CSV (SPEC §6)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0,
                   help="time scale: 1 = as recorded, 10 = ten times faster, 0 = as fast "
                        "as possible (default: %(default)s)")
    g.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="ignore the recorded times and publish at this rate")
    p.add_argument("--no-measured", action="store_true",
                   help="do not publish the measured tip and markers")
    p.add_argument("--robot", default=schema.DEFAULT_ROBOT, help="robot id (default: %(default)s)")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rec = read_recording(args.file)
    with open_session(args) as session:
        pub = RobotPublisher(session, args.robot)
        time.sleep(0.3)  # let the subscription declarations arrive
        t0 = time.perf_counter()
        n = replay(pub, rec, args.speed, args.rate, not args.no_measured)
        elapsed = time.perf_counter() - t0
        pub.undeclare()
    span = float(np.ptp(rec.t)) if len(rec) else 0.0
    print(f"hrm replay: {n} samples ({span:.2f} s recorded) in {elapsed:.2f} s "
          f"on {pub.keys.cable_lengths}")
    return 0
