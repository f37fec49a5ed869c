"""`hrm bench health`: the live health detector's false-alarm rate and detection delay.

Offline and fast (no service, no real time): the detector (`service.health`) is fed
synthetic residual streams and, last, the residuals of the nominal estimator against
the simulated robot's tracker while its cable friction switches on (`clients.sim_truth`).

1. design: the CUSUM's reference K and threshold H, the in-control run length ARL₀ the
   χ²₃ law gives (Brook-Evans Markov chain) and the false alarms per hour that makes at
   1 kHz over the tip and 10 markers;
2. check: the chain's ARL against simulated CUSUMs at low thresholds (where false alarms
   are frequent enough to count);
3. noise only: the whole monitor (σ learned) on --noise-seconds of 1 kHz noise: alarms;
4. a tip offset step (0.3 mm at 0.1 and 0.05 mm noise): samples to the drift, mean and max
   over --trials;
5. friction switching on (μ = 0.15) mid-run at 50 Hz: time to the drift, its channel and
   location; --plot FILE draws residual, threshold and state (matplotlib).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from service.health import (
    ARL0_TARGET,
    DOF,
    H_DRIFT,
    K_REF,
    HealthMonitor,
    Paired,
    cusum_arl,
    first_alarm,
)
from solver.measurement import NoiseLevels

N_MARKERS = 10


def still(n: int) -> Paired:
    z = np.zeros(4)
    return Paired(np.zeros(3), np.zeros((n, 3)), np.zeros(n), z, z, z, np.zeros(3), None)


def design() -> list[str]:
    arl0 = cusum_arl(H_DRIFT)
    per_hour = (1 + N_MARKERS) * 3600 * 1000 / arl0
    return [f"CUSUM of min(|r|²/σ², 40) - K per channel, K = {K_REF:g}, H = {H_DRIFT:g}",
            f"ARL0 (noise only, Markov chain) {arl0:.3g} samples per channel (target "
            f"{ARL0_TARGET:.0e}); over tip + {N_MARKERS} markers at 1 kHz: <= {per_hour:.2f} "
            f"false alarms per hour (one per {1 / per_hour:.1f} h)",
            "ARL for a shift of δ σ per sample: " + ", ".join(
                f"δ={d:g}: {cusum_arl(H_DRIFT, shift=d):.1f}" for d in (1.5, 2.0, 3.0, 6.0))]


def check(rng: np.random.Generator) -> list[str]:
    out = []
    for h in (5.0, 10.0, 15.0):
        pred = cusum_arl(h)
        f = first_alarm(rng.chisquare(DOF, size=(int(20 * pred), 400)), h) + 1
        out.append(f"h = {h:4.1f}: ARL chain {pred:7.1f}, simulated {f.mean():7.1f} (400 chains)")
    return out


def noise_only(rng: np.random.Generator, seconds: float) -> str:
    mon = HealthMonitor(N_MARKERS)
    est = still(N_MARKERS)
    samples = int(seconds * 1000)
    for start in range(0, samples, 10_000):
        r = rng.normal(0.0, 1e-4, (min(10_000, samples - start), 1 + N_MARKERS, 3))
        for k, row in enumerate(r):
            mon.update((start + k) * 1e-3, row, est)
    return (f"noise only, σ learned: {seconds:g} s at 1 kHz ({samples} samples × "
            f"{1 + N_MARKERS} channels): {mon.alarms} false alarms")


def step_delay(rng: np.random.Generator, offset: float, sigma: float, trials: int) -> str:
    delays = []
    for _ in range(trials):
        mon = HealthMonitor(N_MARKERS, NoiseLevels(tip=sigma, markers=sigma))
        est = still(N_MARKERS)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        for k in range(100_000):
            r = rng.normal(0.0, sigma, (1 + N_MARKERS, 3))
            if k >= 200:
                r[0] += offset * direction
            ev = mon.update(k * 1e-3, r, est)
            if ev is not None and ev["state"] == "drift":
                delays.append(k - 200 + 1)
                break
    d = np.array(delays)
    return (f"tip offset {offset * 1e3:.2f} mm at noise {sigma * 1e3:.2f} mm: drift after "
            f"{d.mean():.1f} samples on average, max {d.max()} ({trials} trials; chain "
            f"{cusum_arl(H_DRIFT, shift=offset / sigma):.1f}); at 1 kHz {d.mean():.1f} ms")


def friction_switch(plot: str | None) -> str:
    from clients.sim import trajectory
    from clients.sim_truth import measured_run
    from service.health import Estimated, interpolate, residuals
    from solver.measurement import IDENTITY
    from solver.params import RobotParams
    from solver.sqp import Estimator

    rate, noise = 50.0, 5e-5
    p = RobotParams()
    parts = [trajectory(name, rate, 2.0) for name in ("pan", "tilt")]
    L1, F1 = np.vstack([t.commands(p) for t in parts]), np.vstack([t.F for t in parts])
    L, F = np.vstack([L1, L1, L1]), np.vstack([F1, F1, F1])
    on = 2 * len(L1)
    meas, _ = measured_run(p, L, F, {"cable_friction": 0.15}, on_from=on, noise=noise, seed=4)
    mon = HealthMonitor(N_MARKERS, NoiseLevels(tip=noise, markers=noise))
    est = Estimator(p)
    t = np.arange(len(L)) / rate
    rows, drift = [], None
    prev = None
    for k in range(len(L)):
        e = est.update(L[k], F[k])
        cur = Estimated(t[k], e.tip, e.markers, e.joint_angles, e.tensions, L[k], F[k], None)
        paired = interpolate(cur, cur, t[k], prev)
        prev = cur
        r = residuals(meas.tip[k], meas.markers[k], paired, IDENTITY)
        ev = mon.update(t[k], r, paired)
        if ev is not None and ev["state"] == "drift" and drift is None:
            drift = ev
        rep = mon.report()
        rows.append((t[k], float(np.linalg.norm(r[0]) / noise / math.sqrt(DOF)),
                     rep["residual"] or np.nan, rep["cusum"], rep["state"]))
    if plot:
        _plot(plot, rows, t[on])
    if drift is None:
        return "friction switched on: no drift raised"
    return (f"friction μ = 0.15 switched on at t = {t[on]:.2f} s (50 Hz, tracker noise "
            f"{noise * 1e3:.2f} mm): drift on {drift['channel']} at "
            f"{next(r[0] for r in rows if r[4] == 'drift'):.2f} s, since {drift['since']:.2f} s; "
            f"{drift['location']['text']}")


def _plot(path: str, rows: list[tuple], t_on: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r[0] for r in rows])
    fig, ax = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True,
                           gridspec_kw={"height_ratios": [3, 2, 0.6]})
    ax[0].plot(t, [r[1] for r in rows], lw=0.6, color="0.6", label="tip |r| / σ√3, per sample")
    ax[0].plot(t, [r[2] for r in rows], lw=1.5, color="C0", label="reported residual (EWMA)")
    ax[0].axhline(math.sqrt(K_REF / DOF), color="C3", ls="--", lw=1,
                  label="CUSUM reference √(K/3)")
    ax[0].set_ylabel("residual / noise")
    ax[0].set_yscale("log")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[1].plot(t, [max(r[3], 1e-2) for r in rows], color="C1", label="CUSUM S (max over channels)")
    ax[1].axhline(H_DRIFT, color="C3", lw=1, label=f"threshold H = {H_DRIFT:g}")
    ax[1].set_yscale("log")
    ax[1].set_ylabel("CUSUM")
    ax[1].legend(loc="upper left", fontsize=8)
    colors = {"settling": "0.8", "ok": "C2", "drift": "C3", "no_measurement": "0.5"}
    for k in range(len(t) - 1):
        ax[2].axvspan(t[k], t[k + 1], color=colors[rows[k][4]], lw=0)
    ax[2].set_yticks([])
    ax[2].set_ylabel("state")
    ax[2].set_xlabel("t (s); green ok, red drift, grey settling")
    for a in ax:
        a.axvline(t_on, color="k", lw=0.8, ls=":")
    ax[0].set_title("hrm live health: cable friction (μ = 0.15) switches on at the dotted line")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    for line in design() + check(rng):
        print(line, flush=True)
    print(noise_only(rng, args.noise_seconds), flush=True)
    for offset, sigma in ((0.3e-3, 1e-4), (0.3e-3, 5e-5)):
        print(step_delay(rng, offset, sigma, args.trials), flush=True)
    print(friction_switch(args.plot), flush=True)
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("health", help="live health detector: false alarms, detection delay",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--noise-seconds", type=float, default=100.0, metavar="S",
                   help="seconds of 1 kHz noise for the noise-only run (default: %(default)s)")
    p.add_argument("--trials", type=int, default=20, help="step trials (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", metavar="FILE.png", default=None,
                   help="draw the friction run's residual, threshold and state")
    p.set_defaults(func=run)
