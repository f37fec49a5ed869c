"""`hrm generate OUT.csv`: a simulated SPEC §6 recording with hidden physics.

    hrm generate out.csv --effect cable_friction=0.1 --effect force_bias=0,0,0.05 \\
        --noise 1e-4 --seed 0 [--robot ROBOT.toml] [--tip-only] \\
        [--registration 1e-3,0,-5e-4,0,0.02,0] [--dropout 0.02] [--outliers 0.01]

Vector values are comma-separated.  See `solver.generate` for the protocol and how
each effect is realised, `solver.tracking` for the tracker's registration, dropouts
and outliers (applied after the physics).
"""

from __future__ import annotations

import argparse
from contextlib import AbstractContextManager, nullcontext

from clients.recording import write_recording
from solver.generate import (
    Rest,
    Schedule,
    Simulated,
    Truth,
    options_help,
    paper_protocol,
    simulate,
    truth_from_effects,
)
from solver.measurement import Registration
from solver.params import RobotParams
from solver.tracking import TrackerFaults, track


def parse_effects(items: list[str]) -> dict[str, object]:
    """`name=value` or `name=v1,v2,v3` strings as a mapping."""
    out: dict[str, object] = {}
    for item in items:
        name, _, value = item.partition("=")
        if not value:
            raise ValueError(f"--effect wants name=value, got {item!r}")
        parts = [float(v) for v in value.split(",")]
        out[name.strip()] = parts if len(parts) > 1 else parts[0]
    return out


def parse_floats(text: str | None, size: int, what: str) -> tuple[float, ...] | None:
    """`size` comma-separated numbers, or None."""
    if text is None:
        return None
    parts = [float(v) for v in text.split(",")]
    if len(parts) != size:
        raise ValueError(f"{what} wants {size} comma-separated numbers, got {text!r}")
    return tuple(parts)


def tracker_faults(args: argparse.Namespace) -> TrackerFaults:
    """The measurement-side options as `TrackerFaults`."""
    reg = parse_floats(args.registration, 6, "--registration")
    size = parse_floats(args.outlier_size, 2, "--outlier-size")
    return TrackerFaults(Registration(reg[:3], reg[3:]) if reg else Registration(),
                         args.dropout, args.outliers, size or (3e-3, 8e-3))


#: the simulators `hrm generate --engine` can run
ENGINES = ("hrm", "mujoco")


def simulate_engine(
    engine: str, p: RobotParams, truth: Truth, schedule: Schedule, dt: float = 0.05,
    noise: float = 1e-4, tension_noise: float = 0.02, seed: int = 0,
) -> Simulated:
    """Record the true robot on `engine` by `solver.generate.simulate`: this project's
    generator's robot (its default rest) or the MuJoCo model of the robot
    (`clients.engine_mujoco.mujoco_rest`, imported only when asked for)."""
    engine_rest: AbstractContextManager[Rest | None]
    if engine == "hrm":
        engine_rest = nullcontext(None)
    elif engine == "mujoco":
        from clients.engine_mujoco import mujoco_rest
        engine_rest = mujoco_rest(p, truth)
    else:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    with engine_rest as rest:
        return simulate(p, truth, schedule, dt=dt, noise=noise, tension_noise=tension_noise, seed=seed,
                        rest=rest)


def write_simulated(path: str, sim: Simulated, tip_only: bool = False) -> None:
    """Write a simulated recording as a SPEC §6 CSV (`tip_only`: no tensions or markers)."""
    write_recording(path, sim.t, sim.L, sim.F, sim.tip,
                    None if tip_only else sim.T, None if tip_only else sim.markers)


def run(args: argparse.Namespace) -> int:
    """Entry point of `hrm generate`."""
    p = RobotParams.from_toml(args.robot) if args.robot else RobotParams()
    truth = truth_from_effects(parse_effects(args.effect or []))
    sched = paper_protocol(sweep_time=args.sweep_time, step_time=args.step_time)
    sim = simulate_engine(args.engine, p, truth, sched, dt=args.dt, noise=args.noise,
                          tension_noise=args.tension_noise, seed=args.seed)
    sim = track(sim, tracker_faults(args), seed=args.seed)
    write_simulated(args.out, sim, args.tip_only)
    print(f"wrote {len(sim.t)} samples to {args.out}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm generate`."""
    sp = subparsers.add_parser(
        "generate", help="simulate a recording with hidden effects (for hrm diagnose)",
        description="Simulate the seed paper's protocol (sweeps 0-90-0 deg in several planes, "
                    "tip loads 0-100 g) on a robot with hidden effects and write a SPEC §6 CSV.")
    sp.add_argument("out", help="output CSV")
    sp.add_argument("--robot", help="nominal robot TOML (default: SPEC §1 defaults)")
    sp.add_argument("--engine", choices=ENGINES, default="hrm",
                    help="simulator: hrm (this project's, every option) or mujoco (an independent "
                         "MuJoCo model of the robot; needs the dev extra; see docs/engine_mujoco.md)")
    sp.add_argument("--effect", action="append", metavar="NAME=VALUE",
                    help="hidden effect, repeatable; vectors comma-separated. " + options_help())
    sp.add_argument("--noise", type=float, default=1e-4, help="position noise std (m)")
    sp.add_argument("--tension-noise", type=float, default=0.02, help="tension noise std (N)")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--dt", type=float, default=0.05, help="sample interval (s)")
    sp.add_argument("--sweep-time", type=float, default=4.0, help="time per 0-90 deg leg (s)")
    sp.add_argument("--step-time", type=float, default=0.5, help="time per load level (s)")
    sp.add_argument("--tip-only", action="store_true", help="record no markers or tensions")
    sp.add_argument("--registration", metavar="TX,TY,TZ,RX,RY,RZ",
                    help="tracker frame: p_tracker = R·p_base + t, t in m, R's rotation vector in rad")
    sp.add_argument("--dropout", type=float, default=0.0,
                    help="fraction of rows whose tip and markers are missing (empty cells)")
    sp.add_argument("--outliers", type=float, default=0.0,
                    help="fraction of samples whose tip (and one marker) is a few mm off")
    sp.add_argument("--outlier-size", metavar="MIN,MAX",
                    help="outlier distance range (m), default 3e-3,8e-3")
    sp.set_defaults(func=run)

