"""`hrm bench diagnose`: time `hrm diagnose` on a simulated 3,000-sample recording."""

from __future__ import annotations

import argparse
import time

from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.params import RobotParams
from solver.recording import Recording


def run(args: argparse.Namespace) -> int:
    """Generate a recording with friction and a force bias, diagnose it, print the time."""
    from clients.diagnose import build_report, run_diagnosis

    p = RobotParams()
    sched = paper_protocol()
    dt = sched.times[-1] / (args.samples - 1)
    sim = simulate(p, truth_from_effects({"cable_friction": 0.1, "force_bias": [0.0, 0.05, 0.0]}),
                   sched, dt=dt, seed=args.seed)
    data = Recording.of(sim)
    t0 = time.perf_counter()
    diag = run_diagnosis(p, data)
    elapsed = time.perf_counter() - t0
    report = build_report(data, diag)
    print(f"diagnosed {len(data)} samples in {elapsed:.1f} s; verdict {report['verdict']}, "
          f"effects {[f['effect'] for f in report['findings']]}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm bench diagnose`."""
    sp = subparsers.add_parser("diagnose", help="time hrm diagnose on a 3,000-sample recording")
    sp.add_argument("--samples", type=int, default=3000)
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(func=run)
