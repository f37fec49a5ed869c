"""`hrm bench tick`: what one real-time tick costs, part by part: the reference tick and the new one.

On the 1 kHz sweep-and-load trajectory of `hrm bench solver` it runs, in one process and
tick by tick in turn, the reference tick (`Estimator(compiled=False, step="dense")`: the
numpy statics and the dense step on OSQP, the implementation the tests compare with) and
the new one (`Estimator()`: the numba kernels of `solver.kernels` and the structured
step), and prints their median and p99 per `Estimator.update` and the ratio.

It then splits a tick into its parts, kind by kind: before every tick of a second run, a
shadow estimator of the same kind replays the tick's stages at the last estimate (the
estimator's own workspace and `tick.qp_step`, so it times what the tick runs): the configuration
terms (frames, contact frames, spans, tip Jacobian, gravity), the moments and tensions
for the inputs, the moment residual, the stiffness K, the QP step (Hessian,
convexification, the QP).  A tick of i SQP iterations runs the configuration terms,
moments and residual i + 1 times (the first at the tick's predicted start) and the rest i
times (i is each tick's own, from its Estimate); what the parts leave of that run's median
tick is the rest: input checks, the predictor, the tip and energy tests, flow, building
the Estimate.  Last, SLSQP on Σ|M| (the paper's
method) on every --slsqp-every-th tick, for the speed-up at equal accuracy (tip errors
against the equilibrium converged to 1e-9 N·m).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from solver import Estimator, RobotParams, kernels, solve_equilibrium
from solver.tick import qp_step

from .bench_solver import _progress, _trajectory, bench_slsqp

#: the parts of a tick: key, what it is, calls per SQP iteration, calls per tick besides
PARTS = (
    ("configuration", "configuration terms (frames, spans, tip Jacobian, gravity)", 1, 1),
    ("moments", "moments M and tensions T for the inputs", 1, 1),
    ("residual", "moment residual max |M|", 1, 1),
    ("stiffness", "stiffness K = dM/dtheta", 1, 0),
    ("step", "QP step (Hessian, convexification, solve)", 1, 0),
)
#: the two ticks compared: name, Estimator options
KINDS = (("reference", {"compiled": False, "step": "dense"}), ("new", {}))
#: repetitions of each cheap part per tick, to time it above the clock's resolution
REPEATS = 5


def _timed(repeats: int, fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """fn(*args) and its time per call (s), the mean over `repeats` calls."""
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    return out, (time.perf_counter() - t0) / repeats


def replay_parts(shadow: Estimator, theta: np.ndarray, L: np.ndarray, F: np.ndarray,
                 radius: float) -> dict[str, float]:
    """Time (s) of each part of a tick from warm start θ on `shadow` (an estimator of the
    same kind as the one timed, so the real one's workspace is untouched)."""
    t: dict[str, float] = {}
    statics, units = shadow.workspace.statics, shadow.state.units
    geo, t["configuration"] = _timed(REPEATS, statics.configuration, theta)
    terms, t["moments"] = _timed(REPEATS, statics.terms, geo, L, F, "base", units)
    _, t["residual"] = _timed(REPEATS, statics.residual, terms.moments, geo.theta)
    stiff, t["stiffness"] = _timed(1, statics.stiffened, geo, terms, F, "base", units)
    # once: a QP solver that warm-starts would find a repeat cheaper than the tick's own solve
    _, t["step"] = _timed(1, qp_step, shadow.model, shadow.workspace, geo, stiff, L, geo.theta, radius,
                          units)
    return t


def bench_tick(p: RobotParams, ticks: int, rate: float, reference_every: int) -> dict[str, Any]:
    """Per kind of tick: median and p99 time (s) and mean SQP iterations per tick with both
    kinds in turn, tick by tick; max tip error (m) against converged equilibria; and, from a
    second pass kind by kind (so neither kind runs between the other's stages), the median
    tick and the per-part median times (s) at the same warm starts."""
    Ls, F = _trajectory(p, ticks, rate)
    ests = {k: Estimator(p, **opts) for k, opts in KINDS}
    total = {k: np.empty(ticks) for k in ests}
    iterations = {k: np.empty(ticks) for k in ests}
    errors: dict[str, list[float]] = {k: [] for k in ests}
    for i in _progress(range(ticks), f"ticks n={p.n_joints}", ticks):
        for k, est in ests.items():
            t0 = time.perf_counter()
            e = est.update(Ls[i], F[i])
            total[k][i] = time.perf_counter() - t0
            iterations[k][i] = e.iterations
            if i % reference_every == 0:
                ref = solve_equilibrium(p, Ls[i], F[i], theta0=e.joint_angles)
                errors[k].append(float(np.linalg.norm(ref.tip - e.tip)))
    out = {k: {"median": float(np.median(total[k])), "p99": float(np.percentile(total[k], 99)),
               "iterations": float(iterations[k].mean()), "tip_error": max(errors[k])}
           for k in ests}
    for k, opts in KINDS:
        est, shadow = Estimator(p, **opts), Estimator(p, **opts)
        whole, parts = np.empty(ticks), {name: np.full(ticks, np.nan) for name, *_ in PARTS}
        for i in _progress(range(ticks), f"parts of the {k} tick", ticks):
            if est.joint_angles is not None:
                for name, dt in replay_parts(shadow, est.joint_angles, Ls[i], F[i], est.state.radius).items():
                    parts[name][i] = dt
            t0 = time.perf_counter()
            est.update(Ls[i], F[i])
            whole[i] = time.perf_counter() - t0
        out[k]["breakdown"] = float(np.median(whole))
        out[k]["parts"] = {name: float(np.nanmedian(v)) for name, v in parts.items()}
    return out


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `bench tick` on the `bench` sub-command's parsers."""
    ap = subparsers.add_parser(
        "tick", help="what one tick costs, part by part: the reference (numpy) tick vs the new one",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--joints", type=int, default=10, help="n_joints of the robot (default: %(default)s)")
    ap.add_argument("--ticks", type=int, default=2000,
                    help="ticks of the 1 kHz trajectory (default: %(default)s)")
    ap.add_argument("--slsqp-every", type=int, default=20,
                    help="run SLSQP on every k-th tick (default: %(default)s; 0: skip SLSQP)")
    ap.add_argument("--slsqp-ftol", type=float, default=1e-10,
                    help="SLSQP ftol; 1e-10 gives about the estimator's tip accuracy (default)")
    ap.set_defaults(func=run)


def _row(what: str, calls: str, a: float, b: float, ref: dict, new: dict) -> str:
    return (f"{what:<60}{calls:>11}{a * 1e6:>10.1f}{a / ref['breakdown']:>7.0%}"
            f"{b * 1e6:>9.1f}{b / new['breakdown']:>7.0%}{a / b:>7.1f}x")


def run(args: argparse.Namespace) -> int:
    """Print the tick's cost breakdown and the speed-ups."""
    if not kernels.available():
        raise ValueError("the compiled kernels are off (numba missing or HRM_NO_JIT set): "
                         "nothing to compare")
    p = RobotParams(n_joints=args.joints)
    r = bench_tick(p, args.ticks, 1000.0, reference_every=10)
    ref, new = r["reference"], r["new"]
    print(f"\nWhat a tick costs, n = {p.n_joints}, {args.ticks} ticks at 1 kHz (sweep 0-90-0 deg "
          f"+ 0-100 g), us; SQP iterations per tick: reference {ref['iterations']:.2f}, "
          f"new {new['iterations']:.2f}")
    print(f"{'part (each kind on its own, parts replayed at every tick)':<60}{'calls':>11}"
          f"{'reference':>10}{'share':>7}{'new':>9}{'share':>7}{'ratio':>8}")
    sums = {k: 0.0 for k in r}
    for name, what, per_iteration, besides in PARTS:
        cost = {k: (per_iteration * r[k]["iterations"] + besides) * r[k]["parts"][name] for k in r}
        calls = "/".join(f"{per_iteration * r[k]['iterations'] + besides:.2f}" for k in r)
        for k in r:
            sums[k] += cost[k]
        print(_row(what, calls, cost["reference"], cost["new"], ref, new))
    print(_row("rest: input checks, predictor, tip and energy tests, flow", "",
               ref["breakdown"] - sums["reference"], new["breakdown"] - sums["new"], ref, new))
    print(_row("whole tick, median", "", ref["breakdown"], new["breakdown"], ref, new))
    print(f"\n{'both kinds in turn, tick by tick':<60}{'':>11}{'reference':>10}{'':>7}{'new':>9}"
          f"{'':>7}{'ratio':>8}")
    for what, key in (("whole tick, median (Estimator.update)", "median"), ("whole tick, p99", "p99")):
        print(f"{what:<60}{'':>11}{ref[key] * 1e6:>10.1f}{'':>7}{new[key] * 1e6:>9.1f}{'':>7}"
              f"{ref[key] / new[key]:>7.1f}x")
    print(f"max tip error vs converged: reference {ref['tip_error']:.2e} m, new {new['tip_error']:.2e} m")
    if args.slsqp_every > 0:
        base = bench_slsqp(p, args.ticks, 1000.0, args.slsqp_every, args.slsqp_ftol)
        print(f"SLSQP ftol={args.slsqp_ftol:g}: median {base['median'] * 1e3:.2f} ms, max tip error "
              f"{base['tip_error']:.2e} m; speed-up of the new tick {base['median'] / new['median']:.0f}x "
              f"(reference tick {base['median'] / ref['median']:.0f}x)")
    return 0
