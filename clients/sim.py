"""`hrm sim`: a simulated robot publishing cable commands and tip forces over Zenoh.

Named trajectories (kinematic bending commands Θ_x, Θ_y and a base-frame tip force):

- `pan`, `tilt`, `diagonal`: 0 -> 90° -> 0 in the pan, tilt or 45° plane (cosine-smooth)
- `circle`: bending 60° whose direction turns once around the axis
- `loads`: the paper's load steps, 0..100 g in 20 g steps hung at the tip (force along
  -y, a horizontal robot under gravity) at pan bends of 0, 30, 60 and 90°
- `demo`: all of the above in turn

Also home of `RobotPublisher` (the input side of the wire contract) and `Pacer`,
which `replay`, `bench latency` and `demo` reuse.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from clients.trajectories import G, command_at
from service import schema
from service.config import ZenohOptions, add_zenoh_arguments, zenoh_options
from solver.model_file import load_model
from solver.params import RobotParams

LOAD_ANGLES_DEG = (0.0, 30.0, 60.0, 90.0)
LOAD_GRAMS = (0.0, 20.0, 40.0, 60.0, 80.0, 100.0)


@dataclass(frozen=True)
class Trajectory:
    """Samples of a named trajectory: t (N,) s, bend (N, 2) rad, F (N, 3) N."""

    t: np.ndarray
    bend: np.ndarray
    F: np.ndarray

    def commands(self, p: RobotParams) -> np.ndarray:
        """Kinematic cable commands (N, 4) m."""
        return np.array([command_at(p, bx, by) for bx, by in self.bend])


def _sweep(s: np.ndarray, plane_deg: float) -> np.ndarray:
    a = np.deg2rad(90.0) * (0.5 - 0.5 * np.cos(2 * np.pi * s))
    phi = np.deg2rad(plane_deg)
    return np.column_stack([a * np.cos(phi), a * np.sin(phi)])


def bends_and_forces(name: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bend (N, 2) rad and force (N, 3) N of trajectory `name` at phase s in [0, 1)."""
    F = np.zeros((len(s), 3))
    if name in ("pan", "tilt", "diagonal"):
        return _sweep(s, {"pan": 0.0, "tilt": 90.0, "diagonal": 45.0}[name]), F
    if name == "circle":
        ramp = np.clip(s / 0.1, 0.0, 1.0)  # lean out to 60° first, then go round
        a = np.deg2rad(60.0) * (0.5 - 0.5 * np.cos(np.pi * ramp))
        phi = 2 * np.pi * np.clip((s - 0.1) / 0.9, 0.0, 1.0)
        return np.column_stack([a * np.cos(phi), a * np.sin(phi)]), F
    if name == "loads":
        steps = len(LOAD_ANGLES_DEG) * len(LOAD_GRAMS)
        k = np.minimum((s * steps).astype(int), steps - 1)
        angle = np.deg2rad(np.asarray(LOAD_ANGLES_DEG))[k // len(LOAD_GRAMS)]
        F[:, 1] = -1e-3 * np.asarray(LOAD_GRAMS)[k % len(LOAD_GRAMS)] * G
        return np.column_stack([angle, np.zeros_like(angle)]), F
    raise ValueError(f"unknown trajectory {name!r}; choose from {', '.join(TRAJECTORIES)}")


#: trajectory name -> default duration (s)
TRAJECTORIES = {"pan": 2.0, "tilt": 2.0, "diagonal": 2.0, "circle": 3.0, "loads": 4.8,
                "demo": 0.0}
DEMO_PARTS = ("pan", "tilt", "diagonal", "circle", "loads")


def trajectory(name: str, rate: float, duration: float | None = None) -> Trajectory:
    """Sample trajectory `name` at `rate` Hz over `duration` s (default: its own)."""
    if name == "demo":
        scale = 1.0 if duration is None else duration / sum(TRAJECTORIES[n] for n in DEMO_PARTS)
        parts = [trajectory(n, rate, TRAJECTORIES[n] * scale) for n in DEMO_PARTS]
        offsets = np.cumsum([0.0] + [len(p.t) / rate for p in parts[:-1]])
        return Trajectory(np.concatenate([p.t + o for p, o in zip(parts, offsets, strict=True)]),
                          np.vstack([p.bend for p in parts]), np.vstack([p.F for p in parts]))
    if name not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {name!r}; choose from {', '.join(TRAJECTORIES)}")
    duration = TRAJECTORIES[name] if duration is None else duration
    t = np.arange(max(1, round(duration * rate))) / rate
    bend, F = bends_and_forces(name, t / duration)
    return Trajectory(t, bend, F)


class RobotPublisher:
    """Publishes a robot's inputs (SPEC §5) with per-key seq counters and low-latency QoS."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.keys = schema.Keys(robot)
        qos = {"express": True, "priority": zenoh.Priority.REAL_TIME,
               "congestion_control": zenoh.CongestionControl.DROP}
        self._cable = session.declare_publisher(self.keys.cable_lengths, **qos)
        self._force = session.declare_publisher(self.keys.tip_force, **qos)
        self._markers = session.declare_publisher(self.keys.markers, **qos)
        self.seq = {"cable_lengths": 0, "tip_force": 0, "markers": 0}
        self._last_force: np.ndarray | None = None

    def _next(self, name: str) -> int:
        s = self.seq[name]
        self.seq[name] = s + 1
        return s

    def lengths(self, L: np.ndarray, T: np.ndarray | None = None, t: float | None = None) -> int:
        """Publish a cable command (4,) m (and load-cell tensions (4,) N) stamped `t` (s,
        default now); returns its seq."""
        seq = self._next("cable_lengths")
        self._cable.put(schema.encode_cable_lengths(time.time() if t is None else t, seq, L, T))
        return seq

    def force(self, F: np.ndarray, frame: str = "base", only_changes: bool = True) -> None:
        """Publish a tip force (3,) N, by default only when it differs from the last one."""
        if only_changes and self._last_force is not None and np.array_equal(F, self._last_force):
            return
        self._last_force = np.array(F, dtype=float)
        self._force.put(schema.encode_tip_force(time.time(), self._next("tip_force"), F, frame))

    def markers(self, tip: np.ndarray | None, markers: np.ndarray | None,
                t: float | None = None) -> None:
        """Publish a measured tip (3,) m and/or markers (n, 3) m, stamped `t` (s, default
        now): the time the tracker saw them, which the live health pairs with the
        estimate for that time's inputs."""
        self._markers.put(schema.encode_markers(time.time() if t is None else t,
                                                self._next("markers"), tip, markers))

    def undeclare(self) -> None:
        for pub in (self._cable, self._force, self._markers):
            pub.undeclare()


class Pacer:
    """Sleeps until each tick of a fixed rate; after a stall it resumes without bursting."""

    def __init__(self, rate: float) -> None:
        self.period = 1.0 / rate
        self._next = time.perf_counter()

    def wait(self) -> None:
        self._next += self.period
        delay = self._next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -self.period:
            self._next = time.perf_counter()


def publish_trajectory(pub: RobotPublisher, p: RobotParams, traj: Trajectory, rate: float,
                       repeat: int = 1, measured: dict[int, tuple[np.ndarray, np.ndarray]] | None = None
                       ) -> int:
    """Publish force then command for each sample at `rate` Hz, and the tracker's tip and
    markers after the commands of `measured` (index over all passes -> (tip, markers)),
    stamped with their command's time; returns the commands sent."""
    L = traj.commands(p)
    pacer = Pacer(rate)
    sent = 0
    for _ in range(repeat):
        for k in range(len(traj.t)):
            pub.force(traj.F[k])
            t = time.time()
            pub.lengths(L[k], t=t)
            if measured is not None and sent in measured:
                pub.markers(*measured[sent], t=t)
            sent += 1
            pacer.wait()
    return sent


def tracker_readings(p: RobotParams, traj: Trajectory, args: argparse.Namespace
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """`--measure`: the true robot's tip and markers at --measure-rate over all passes,
    with the --effect physics from --effect-at s on (`clients.sim_truth`)."""
    from clients.generate import parse_effects
    from clients.sim_truth import measured_run
    L, F = traj.commands(p), traj.F
    n = len(traj.t) * args.repeat
    every = max(1, round(args.rate / args.measure_rate))
    idx = np.arange(0, n, every)
    on_from = int(np.searchsorted(idx, args.effect_at * args.rate))
    print(f"hrm sim: simulating the tracker: {len(idx)} readings "
          f"({', '.join(args.effect) or 'nominal'} from {args.effect_at:g} s)", flush=True)
    m, _ = measured_run(p, L[idx % len(L)], F[idx % len(L)], parse_effects(args.effect),
                        on_from=on_from, noise=args.tracker_noise)
    return {int(i): (m.tip[j], m.markers[j]) for j, i in enumerate(idx)}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="simulated robot publishing cable commands and tip forces",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trajectory", nargs="?", default="demo", choices=list(TRAJECTORIES),
                   help="named trajectory (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                   help="command rate (default: %(default)s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="length of one pass (default: the trajectory's own)")
    p.add_argument("--repeat", type=int, default=1, metavar="N", help="passes (default: %(default)s)")
    p.add_argument("--robot", default=schema.DEFAULT_ROBOT, help="robot id (default: %(default)s)")
    p.add_argument("--robot-toml", metavar="FILE", default=None, help="robot parameters TOML")
    p.add_argument("--measure", action="store_true",
                   help="also publish what a tracker sees on sensor/markers (the true robot of "
                        "solver.generate, with --effect physics), for the live health")
    p.add_argument("--measure-rate", type=float, default=100.0, metavar="HZ",
                   help="tracker readings per second (default: %(default)s)")
    p.add_argument("--tracker-noise", type=float, default=5e-5, metavar="M",
                   help="tracker noise per coordinate (default: %(default)s m)")
    p.add_argument("--effect", action="append", default=[], metavar="NAME=VALUE",
                   help="hidden physics of the tracked robot, as hrm generate's (repeatable), "
                        "e.g. cable_friction=0.15")
    p.add_argument("--effect-at", type=float, default=0.0, metavar="S",
                   help="the --effect physics switches on this many seconds in (default: 0)")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """A client session from the common Zenoh options."""
    opts: ZenohOptions = zenoh_options(args, "client")
    return opts.open()


def run(args: argparse.Namespace) -> int:
    params = load_model(args.robot_toml)[0] if args.robot_toml else RobotParams()
    traj = trajectory(args.trajectory, args.rate, args.duration)
    measured = tracker_readings(params, traj, args) if args.measure else None
    with open_session(args) as session:
        pub = RobotPublisher(session, args.robot)
        time.sleep(0.3)  # let the subscription declarations arrive
        t0 = time.perf_counter()
        sent = publish_trajectory(pub, params, traj, args.rate, args.repeat, measured)
        elapsed = time.perf_counter() - t0
        pub.undeclare()
    print(f"hrm sim: {args.trajectory}: {sent} commands in {elapsed:.2f} s "
          f"({sent / elapsed:.0f} Hz) on {pub.keys.cable_lengths}")
    return 0
