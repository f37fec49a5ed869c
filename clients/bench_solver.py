"""`hrm bench solver`: time per real-time update against the paper's SLSQP method.

On a 1 kHz sweep-and-load trajectory it measures, in one process: the median and p99
time per `Estimator.update` and its tip error against the converged equilibrium; the
same for SLSQP on Σ|M| warm-started from its previous solution (the paper's fmincon
stand-in); their ratio; and how one update scales with the number of joints, for a slow
and a fast sweep: median, p99 and p99/median, the step QPs per tick and the work per QP
(active-set rounds of the structured step, each one O(n) factorisation; ADMM iterations
of the dense reference, --step dense, and of the lifted O(n) QP on OSQP, --step lifted),
the factorisations of H per tick and the share of ticks that took a second iteration, and
the tip error in metres and relative to the robot's length (on every tick by default, after
the timed run).  "CPU p99/median" is the same ratio of the thread's CPU time per update:
the solver's own spread, without the time the thread waited for a core on a loaded
machine; "floor" is that ratio for ticks of the same work (the estimator held at the last
input), the spread the machine itself adds.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable

import numpy as np
from tqdm import tqdm

from solver import Estimator, RobotParams, solve_equilibrium
from solver.baselines import slsqp_equilibrium
from solver.sqp import STEPS

from .trajectories import command_at, sweep_and_load


def _progress(iterable: Iterable[int], desc: str, total: int) -> Iterable[int]:
    """A progress bar on stderr."""
    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, leave=False)


def _trajectory(
    p: RobotParams, ticks: int, rate: float, period: float | None = None
) -> tuple[list[np.ndarray], np.ndarray]:
    """Commands and forces of `ticks` ticks at `rate` of the sweep-and-load trajectory, whose
    0 → 90° → 0 sweep takes `period` s (default: the whole run)."""
    t = np.arange(ticks) / rate
    bx, by, F = sweep_and_load(t, period=ticks / rate if period is None else period)
    return [command_at(p, a, b) for a, b in zip(bx, by, strict=True)], F


#: the sweeps of the scaling table: name and period (s) of one 0 → 90° → 0 sweep; the fast
#: one turns the pan joints at up to ~4.6 rad/s
SWEEPS = (("2 s sweep", 2.0), ("0.2 s sweep", 0.2))


def bench_estimator(
    p: RobotParams, ticks: int, rate: float, reference_every: int, period: float | None = None,
    step: str | None = None, floor_ticks: int = 0,
) -> dict[str, float]:
    """Median/p99 update time (s), wall and the thread's CPU time, QPs, factorisations of H
    and iterations per tick, work per QP, and max tip error (m, and relative to the robot's
    length) against converged equilibria (on every `reference_every`-th tick, solved after
    the timed run).  With `floor_ticks`, the CPU p99/median of that many more ticks at the
    trajectory's last input (the same work every tick: the machine's own spread)."""
    Ls, F = _trajectory(p, ticks, rate, period)
    est = Estimator(p, step=step)
    times, cpu = np.empty(ticks), np.empty(ticks)
    solves, work, factorisations, iterations = (np.empty(ticks, dtype=int) for _ in range(4))
    estimates = []
    for k in _progress(range(ticks), f"estimator n={p.n_joints}", ticks):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        e = est.update(Ls[k], F[k])
        times[k], cpu[k] = (time.perf_counter_ns() - t0) * 1e-9, (time.thread_time_ns() - c0) * 1e-9
        solves[k], work[k], factorisations[k], iterations[k] = (
            e.qp_solves, e.qp_iterations, e.factorisations, e.iterations)
        estimates.append(e)
    floor = np.empty(floor_ticks)
    for k in range(floor_ticks):
        c0 = time.thread_time_ns()
        est.update(Ls[-1], F[-1])
        floor[k] = (time.thread_time_ns() - c0) * 1e-9
    errors = [np.linalg.norm(solve_equilibrium(p, Ls[k], F[k], theta0=estimates[k].joint_angles,
                                               step=step).tip - estimates[k].tip)
              for k in _progress(range(0, ticks, reference_every), "reference",
                                 len(range(0, ticks, reference_every)))]
    per_qp = work[solves > 0] / solves[solves > 0]
    tip_error = float(max(errors)) if errors else float("nan")
    median, p99 = float(np.median(times)), float(np.percentile(times, 99))
    cpu_median, cpu_p99 = float(np.median(cpu)), float(np.percentile(cpu, 99))
    floor_ratio = float(np.percentile(floor, 99) / np.median(floor)) if floor_ticks else float("nan")
    return {"median": median, "p99": p99, "p99/median": p99 / median,
            "cpu_median": cpu_median, "cpu_p99": cpu_p99, "cpu_p99/median": cpu_p99 / cpu_median,
            "floor_cpu_p99/median": floor_ratio,
            "qps_per_tick": float(solves.mean()), "max_qps_per_tick": float(solves.max()),
            "factorisations_per_tick": float(factorisations.mean()),
            "max_factorisations_per_tick": float(factorisations.max()),
            "second_iterations": float(np.mean(iterations >= 2)),
            "work_per_qp": float(per_qp.mean()) if per_qp.size else 0.0,
            "max_work_per_qp": float(per_qp.max()) if per_qp.size else 0.0,
            "tip_error": tip_error, "relative_tip_error": tip_error / p.straight_tip_z}


def bench_slsqp(p: RobotParams, ticks: int, rate: float, every: int, ftol: float) -> dict[str, float]:
    """The same trajectory by SLSQP (every `every`-th tick, warm-started from the last)."""
    Ls, F = _trajectory(p, ticks, rate)
    theta, times, errors = None, [], []
    for k in _progress(range(0, ticks, every), "SLSQP baseline", len(range(0, ticks, every))):
        t0 = time.perf_counter()
        e = slsqp_equilibrium(p, Ls[k], F[k], theta0=theta, tolerance=ftol)
        times.append(time.perf_counter() - t0)
        theta = e.joint_angles
        ref = solve_equilibrium(p, Ls[k], F[k], theta0=theta)
        errors.append(np.linalg.norm(ref.tip - e.tip))
    return {"median": float(np.median(times)), "p99": float(np.percentile(times, 99)),
            "tip_error": float(max(errors))}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `bench solver` options on the `bench` sub-command's parsers."""
    ap = subparsers.add_parser(
        "solver", help="time the real-time estimator against the paper's SLSQP method",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--ticks", type=int, default=2000,
                    help="ticks of the 1 kHz trajectory (default: %(default)s)")
    ap.add_argument("--slsqp-every", type=int, default=20,
                    help="run SLSQP on every k-th tick (default: %(default)s)")
    ap.add_argument("--slsqp-ftol", type=float, default=1e-10,
                    help="SLSQP ftol; 1e-10 gives about the estimator's tip accuracy (default)")
    ap.add_argument("--joints", type=int, nargs="+", default=[10, 20, 50, 100, 200, 500, 1000],
                    help="joint counts for the scaling table")
    ap.add_argument("--scaling-ticks", type=int, default=2000,
                    help="ticks per joint count and sweep (default: %(default)s)")
    ap.add_argument("--reference-every", type=int, default=1,
                    help="the scaling table's tip error against the converged equilibrium on every "
                         "k-th tick (default 1: every tick, the worst one near straight included)")
    ap.add_argument("--step", choices=sorted(STEPS), nargs="+", default=[None],
                    help="the step QP solver (default: structured, O(n); dense: the OSQP reference; "
                         "lifted: O(n) on OSQP); with several, the scaling table runs each in turn "
                         "per joint count (the first one is timed against SLSQP)")
    ap.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the solver benchmark tables."""
    rate = 1000.0
    p = RobotParams()
    est = bench_estimator(p, args.ticks, rate, reference_every=10, step=args.step[0])
    base = bench_slsqp(p, args.ticks, rate, args.slsqp_every, args.slsqp_ftol)
    print(f"\nReal-time update vs SLSQP, n = 10, {args.ticks} ticks at 1 kHz (sweep 0-90-0 deg + 0-100 g)")
    print(f"{'method':<22}{'median (us)':>12}{'p99 (us)':>12}{'max tip error (m)':>20}")
    for name, r in (("Estimator.update", est), (f"SLSQP ftol={args.slsqp_ftol:g}", base)):
        print(f"{name:<22}{r['median'] * 1e6:>12.1f}{r['p99'] * 1e6:>12.1f}{r['tip_error']:>20.2e}")
    print(f"speed-up (median SLSQP / median update): {base['median'] / est['median']:.0f}x")
    for sweep, period in SWEEPS:
        print(f"\nScaling of one update with n_joints, {sweep} ({args.scaling_ticks} ticks at 1 kHz; "
              f"CPU: the thread's time; floor: CPU p99/median of {args.scaling_ticks // 4} ticks "
              "of the same work; LDLT: factorisations of H; 2nd: ticks with a second iteration)")
        print(f"{'n_joints':>9}{'step':>11}{'median (us)':>13}{'p99 (us)':>10}{'p99/med':>9}"
              f"{'CPU med':>9}{'CPU p99/med':>12}{'floor':>7}{'QPs/tick':>9}{'max':>4}"
              f"{'LDLT/tick':>10}{'max':>4}{'2nd':>6}{'rounds/QP':>10}{'max':>5}"
              f"{'tip error (m)':>14}{'/ length':>10}")
        for n, step in ((n, step) for n in args.joints for step in args.step):
            r = bench_estimator(RobotParams(n_joints=n), args.scaling_ticks, rate,
                                reference_every=args.reference_every, period=period, step=step,
                                floor_ticks=args.scaling_ticks // 4)
            print(f"{n:>9}{step or 'default':>11}{r['median'] * 1e6:>13.1f}{r['p99'] * 1e6:>10.1f}"
                  f"{r['p99/median']:>9.2f}{r['cpu_median'] * 1e6:>9.1f}{r['cpu_p99/median']:>12.2f}"
                  f"{r['floor_cpu_p99/median']:>7.2f}{r['qps_per_tick']:>9.2f}{r['max_qps_per_tick']:>4.0f}"
                  f"{r['factorisations_per_tick']:>10.2f}{r['max_factorisations_per_tick']:>4.0f}"
                  f"{r['second_iterations']:>6.1%}{r['work_per_qp']:>10.2f}{r['max_work_per_qp']:>5.0f}"
                  f"{r['tip_error']:>14.2e}{r['relative_tip_error']:>10.1e}", flush=True)
    return 0
