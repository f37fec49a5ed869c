"""`hrm bench tick`: what one real-time tick costs, part by part, on numpy and compiled.

On the 1 kHz sweep-and-load trajectory of `hrm bench solver` it runs, in one process and
tick by tick in turn, the reference tick (`Estimator(compiled=False)`: numpy) and the
compiled one (`Estimator(compiled=True)`: the numba kernels of `solver.kernels`), and
prints their median and p99 per `Estimator.update` and the ratio.  It then splits a tick
into its parts: before every tick, a second estimator of each kind replays the tick's
stages at the same warm start (the estimator's own dispatch methods, so it times what the
tick runs): the configuration terms (frames, contact frames, spans, tip Jacobian,
gravity), the moments and tensions for the inputs, the moment residual, the stiffness K,
the QP step (Hessian, convexification, OSQP).  A typical tick runs one SQP iteration:
the moments and residual at the warm start, K, one step, then the configuration, moments
and residual of the trial; the rest of the median tick (input checks, flow, building the
Estimate) is what those parts leave.  Last, SLSQP on Σ|M| (the paper's method) on every
--slsqp-every-th tick, for the speed-up at equal accuracy (tip errors against the
equilibrium converged to 1e-9 N·m).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from solver import Estimator, RobotParams, kernels, solve_equilibrium

from .bench_solver import _progress, _trajectory, bench_slsqp

#: the parts of a tick: key, what it is, calls in a typical (one-iteration) tick
PARTS = (
    ("configuration", "configuration terms (frames, spans, tip Jacobian, gravity)", 1),
    ("moments", "moments M and tensions T for the inputs", 2),
    ("residual", "moment residual max |M|", 2),
    ("stiffness", "stiffness K = dM/dtheta", 1),
    ("step", "QP step (Hessian, convexification, solve)", 1),
)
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
    geo, t["configuration"] = _timed(REPEATS, shadow._configuration, theta)
    terms, t["moments"] = _timed(REPEATS, shadow._terms, geo, L, F, "base", False)
    _, t["residual"] = _timed(REPEATS, shadow._residual, terms.moments, geo.theta)
    stiff, t["stiffness"] = _timed(1, shadow._stiffened, geo, terms, F, "base")
    # once: OSQP warm-starts from its last solution, so a repeat would be cheaper than the tick's
    _, t["step"] = _timed(1, shadow._step, geo, stiff, L, geo.theta, radius)
    return t


def bench_tick(p: RobotParams, ticks: int, rate: float, reference_every: int) -> dict[str, Any]:
    """Whole-tick times (s) and per-part times of the numpy and the compiled tick, and their
    max tip error (m) against converged equilibria."""
    Ls, F = _trajectory(p, ticks, rate)
    kinds = {"numpy": False, "compiled": True}
    ests = {k: Estimator(p, compiled=c) for k, c in kinds.items()}
    shadows = {k: Estimator(p, compiled=c) for k, c in kinds.items()}
    total = {k: np.empty(ticks) for k in kinds}
    parts = {k: {name: np.empty(ticks) for name, _, _ in PARTS} for k in kinds}
    errors: dict[str, list[float]] = {k: [] for k in kinds}
    for i in _progress(range(ticks), f"tick n={p.n_joints}", ticks):
        for k, est in ests.items():
            if est.joint_angles is not None:
                for name, dt in replay_parts(shadows[k], est.joint_angles, Ls[i], F[i], est._radius).items():
                    parts[k][name][i] = dt
            t0 = time.perf_counter()
            e = est.update(Ls[i], F[i])
            total[k][i] = time.perf_counter() - t0
            if i % reference_every == 0:
                ref = solve_equilibrium(p, Ls[i], F[i], theta0=e.joint_angles)
                errors[k].append(float(np.linalg.norm(ref.tip - e.tip)))
    out: dict[str, Any] = {}
    for k in kinds:
        out[k] = {"median": float(np.median(total[k])), "p99": float(np.percentile(total[k], 99)),
                  "tip_error": max(errors[k]),
                  "parts": {name: float(np.median(v[1:])) for name, v in parts[k].items()}}
    return out


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `bench tick` on the `bench` sub-command's parsers."""
    ap = subparsers.add_parser(
        "tick", help="what one tick costs, part by part: numpy reference vs compiled kernels",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--joints", type=int, default=10, help="n_joints of the robot (default 10)")
    ap.add_argument("--ticks", type=int, default=2000, help="ticks of the 1 kHz trajectory (default 2000)")
    ap.add_argument("--slsqp-every", type=int, default=20,
                    help="run SLSQP on every k-th tick (default 20; 0: skip SLSQP)")
    ap.add_argument("--slsqp-ftol", type=float, default=1e-10,
                    help="SLSQP ftol; 1e-10 gives about the estimator's tip accuracy (default)")
    ap.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the tick's cost breakdown and the speed-ups."""
    if not kernels.available():
        raise ValueError("the compiled kernels are off (numba missing or HRM_NO_JIT set): "
                         "nothing to compare")
    p = RobotParams(n_joints=args.joints)
    r = bench_tick(p, args.ticks, 1000.0, reference_every=10)
    ref, new = r["numpy"], r["compiled"]
    print(f"\nWhat a tick costs, n = {p.n_joints}, {args.ticks} ticks at 1 kHz "
          "(sweep 0-90-0 deg + 0-100 g), medians in us")
    print(f"{'part':<62}{'calls':>6}{'numpy':>9}{'share':>7}{'compiled':>10}{'share':>7}{'ratio':>8}")
    sums = {k: 0.0 for k in r}
    for name, what, calls in PARTS:
        a, b = calls * ref["parts"][name], calls * new["parts"][name]
        sums["numpy"] += a
        sums["compiled"] += b
        print(f"{what:<62}{calls:>6}{a * 1e6:>9.1f}{a / ref['median']:>7.0%}"
              f"{b * 1e6:>10.1f}{b / new['median']:>7.0%}{a / b:>7.1f}x")
    rest = {k: r[k]["median"] - sums[k] for k in r}
    print(f"{'rest: input checks, flow, building the Estimate':<62}{'':>6}{rest['numpy'] * 1e6:>9.1f}"
          f"{rest['numpy'] / ref['median']:>7.0%}{rest['compiled'] * 1e6:>10.1f}"
          f"{rest['compiled'] / new['median']:>7.0%}{rest['numpy'] / rest['compiled']:>7.1f}x")
    print(f"{'whole tick, median (Estimator.update)':<62}{'':>6}{ref['median'] * 1e6:>9.1f}{'':>7}"
          f"{new['median'] * 1e6:>10.1f}{'':>7}{ref['median'] / new['median']:>7.1f}x")
    print(f"{'whole tick, p99':<62}{'':>6}{ref['p99'] * 1e6:>9.1f}{'':>7}{new['p99'] * 1e6:>10.1f}"
          f"{'':>7}{ref['p99'] / new['p99']:>7.1f}x")
    print(f"max tip error vs converged: numpy {ref['tip_error']:.2e} m, compiled {new['tip_error']:.2e} m")
    if args.slsqp_every > 0:
        base = bench_slsqp(p, args.ticks, 1000.0, args.slsqp_every, args.slsqp_ftol)
        print(f"SLSQP ftol={args.slsqp_ftol:g}: median {base['median'] * 1e3:.2f} ms, "
              f"max tip error {base['tip_error']:.2e} m; speed-up of the compiled tick "
              f"{base['median'] / new['median']:.0f}x (numpy tick {base['median'] / ref['median']:.0f}x)")
    return 0
