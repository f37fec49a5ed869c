"""`hrm bench diagnose`: time `hrm diagnose` on a simulated 3,000-sample messy recording.

The recording hides friction and a force bias behind a tracker that was not registered
to the base (1.8 mm, 1.5 deg), drops 2 % of its rows and puts 1 % of its samples a few mm
off (`--clean` for none of the tracker's faults).  Prints the elapsed time of the diagnosis
(not of generating the recording) and its stages: the nominal replay on every sample, the
outliers / noise / held-out blocks, the search (LM fits on the fit subsample), the friction
slide rule, the stiffness per joint, the full replays of the accepted models, the location
and verdict, and building the report.

`--suite` runs the look-alike suite instead (`clients.diagnose_suite`): it writes every case
(a recording, its robot file and its truth) into `--cases DIR` (reused if present), runs
`hrm diagnose` on each as a subprocess (`--hrm` to judge another checkout on the same files)
and prints per case the truth, verdict, findings, spurious findings, parameters within
20 %, held-out error against the noise and time, and the totals last.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.measurement import Registration
from solver.params import RobotParams
from solver.recording import Recording
from solver.tracking import TrackerFaults, track

MESSY = TrackerFaults(
    Registration((1.2e-3, -0.9e-3, 1.0e-3), tuple(np.deg2rad(1.5) * np.array([0.6, 0.0, 0.8]))),
    dropout=0.02, outliers=0.01)


def run_suite(args: argparse.Namespace) -> int:
    """The look-alike suite: write the cases, diagnose each, print the table and totals."""
    from pathlib import Path

    from clients import diagnose_suite as suite

    cases = suite.select(suite.all_cases(), args.only)
    t0 = time.perf_counter()
    scores = suite.run_suite(cases, Path(args.cases), args.hrm, args.label, args.timeout,
                             jobs=args.jobs, parallel=args.parallel, rescore=args.rescore)
    text = suite.table(scores)
    print(text)
    print(f"wall time {time.perf_counter() - t0:.0f} s for {len(scores)} cases")
    if args.compare:
        other = suite.run_suite(cases, Path(args.cases), label=args.compare, progress=False, rescore=True)
        print(f"against --label {args.compare}:")
        print(suite.changes(other, scores))
    if args.table:
        Path(args.table).write_text(text + "\n")
    return 1 if any(s.error for s in scores) else 0


def run(args: argparse.Namespace) -> int:
    """Generate the recording, diagnose it, print the time and what was found."""
    from clients.diagnose import build_report, run_diagnosis

    if args.suite:
        return run_suite(args)

    p = RobotParams()
    sched = paper_protocol()
    dt = sched.times[-1] / (args.samples - 1)
    sim = simulate(p, truth_from_effects({"cable_friction": 0.1, "force_bias": [0.0, 0.05, 0.0]}),
                   sched, dt=dt, seed=args.seed)
    if not args.clean:
        sim = track(sim, MESSY, args.seed)
    data = Recording.of(sim)
    t0 = time.perf_counter()
    diag = run_diagnosis(p, data)
    elapsed = time.perf_counter() - t0
    report = build_report(data, diag)
    stages = {**diag.timings, "report": time.perf_counter() - t0 - elapsed}
    elapsed += stages["report"]
    reg = report["measurement"][0]["parameters"]
    s = report["samples"]
    held = report["final"]["heldout_mean_tip_error"]
    print(f"diagnosed {len(data)} samples in {elapsed:.1f} s; verdict {report['verdict']}, "
          f"effects {[f['effect'] for f in report['findings']]}; registration "
          f"{np.linalg.norm(reg['translation']) * 1e3:.2f} mm, "
          f"{np.rad2deg(np.linalg.norm(reg['rotation'])):.2f} deg; {s['missing_tip']} without a tip, "
          f"{s['outliers']} outliers; held-out {held * 1e3:.3f} mm "
          f"({held / report['noise']['tip_floor']:.1f}× the noise floor)")
    for name, seconds in stages.items():
        print(f"  {seconds:6.1f} s  {100 * seconds / elapsed:3.0f} %  {name}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm bench diagnose`."""
    sp = subparsers.add_parser("diagnose", help="time hrm diagnose on a 3,000-sample messy recording",
                               description=__doc__)
    sp.add_argument("--samples", type=int, default=3000)
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--clean", action="store_true",
                    help="no tracker faults (registered, no gaps, no outliers)")
    suite = sp.add_argument_group("the look-alike suite (--suite)")
    suite.add_argument("--suite", action="store_true",
                       help="run the look-alike suite and print its confusion table")
    suite.add_argument("--cases", default="diagnose-suite",
                       help="cache directory of the cases (written if missing, reused if present)")
    suite.add_argument("--hrm", help="command that runs hrm, e.g. \"PYTHONPATH=/other/tree hrm\" "
                                     "(default: this Python's clients.cli)")
    suite.add_argument("--only", help="comma-separated words: cases whose name contains one, "
                                      "or an engine (hrm, mujoco)")
    suite.add_argument("--label", default="run",
                       help="name of this run: its reports are <case>/report-LABEL.json")
    suite.add_argument("--timeout", type=float, default=900.0, help="seconds per diagnosis")
    suite.add_argument("--table", help="also write the table to this file")
    suite.add_argument("--jobs", type=int, default=2, help="cases simulated side by side when writing")
    suite.add_argument("--parallel", type=int, default=1,
                       help="diagnoses run side by side (each uses 2 worker processes itself)")
    suite.add_argument("--compare", metavar="LABEL",
                       help="also list the cases right in run LABEL and not in this one, and back")
    suite.add_argument("--rescore", action="store_true",
                       help="score the reports of an earlier run with this --label, run nothing")
    sp.set_defaults(func=run)
