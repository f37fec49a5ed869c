"""`hrm serve` / `python -m service`: options, signal handling and the service's lifetime.

SIGINT/SIGTERM stop the service; SIGHUP re-reads the `--model` file (or the last one
reloaded) and swaps it in between ticks (`Service.reload`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from types import FrameType
from typing import Any

from solver.model_file import load_measurement, load_model

from . import realtime
from .config import add_zenoh_arguments, zenoh_options
from .node import QP_SOLVERS, Service, ServiceConfig

#: the defaults of every option (defined once, in ServiceConfig)
DEFAULTS = ServiceConfig()

RERUN_HELP = (
    "Rerun sink for live visualisation: FILE.rrd (save to a file), 'spawn' (start a "
    "local viewer), 'connect' or 'connect=URL' (a running viewer, default "
    "rerun+http://127.0.0.1:9876/proxy), 'serve', 'serve=GRPC_PORT' or "
    "'serve=GRPC_PORT,WEB_PORT' (host a gRPC server and the web viewer, default ports 9876 "
    "and 9090; the URLs are printed), or 'off' (default)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `hrm serve`."""
    parser.add_argument("--model", "--robot-toml", dest="model_path", metavar="FILE", default=None,
                        help="the model to run: a robot TOML (SPEC §1 keys) or a fitted model "
                             "from `hrm diagnose --model-out` (plus an [effects] table, and "
                             "[measurement] tables: the tracker's registration and noise, for "
                             "the live health); re-read on SIGHUP or an estimator/reload "
                             "query; default: the paper's prototype")
    parser.add_argument("--robot", default=DEFAULTS.robot,
                        help="robot id in the key expressions hrm/{robot}/... (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=DEFAULTS.max_iterations, metavar="N",
                        help="SQP iterations per tick, the real-time budget (default: %(default)s)")
    parser.add_argument("--rerun", default="off", metavar="SINK", help=RERUN_HELP)
    parser.add_argument("--viz-rate", type=float, default=DEFAULTS.viz_rate, metavar="HZ",
                        help="most 3-D Rerun frames per second; time series keep every "
                             "estimate (default: %(default)s)")
    parser.add_argument("--seq-timeout", type=float, default=DEFAULTS.seq_timeout, metavar="S",
                        help="after this many seconds without input on a key, a seq may start "
                             "again from any value (a restarted publisher) (default: %(default)s)")
    parser.add_argument("--spin", type=float, default=DEFAULTS.spin, metavar="S",
                        help="after an estimate, poll for the next command this long (yielding "
                             "the core to any other runnable thread) before blocking until one "
                             "arrives: keeps the core hot while commands stream in, at the price "
                             "of a busy core; 0 = always block (default: %(default)s)")
    parser.add_argument("--qp", choices=sorted(QP_SOLVERS), default=DEFAULTS.qp,
                        help="the solver of each SQP step's QP: 'structured' (O(n), numba "
                             "kernels; the faster) or 'osqp' (the same QP on OSQP in a lifted "
                             "O(n) form); same statuses, limits and health "
                             "(default: %(default)s)")
    rt = parser.add_argument_group(
        "real-time scheduling", "the estimator thread on SCHED_FIFO so that a busy computer does "
        "not cost estimates (docs/service.md: needs CAP_SYS_NICE or `ulimit -r`; without it the "
        "service says so and runs at normal priority)")
    rt.add_argument("--realtime", type=int, nargs="?", const=realtime.DEFAULT_PRIORITY,
                    default=None, metavar="PRIORITY",
                    help="run the estimator thread, and the Zenoh threads that carry its input "
                         "and output, on SCHED_FIFO at PRIORITY (1-99; default "
                         f"{realtime.DEFAULT_PRIORITY}), with the process's memory locked "
                         "(mlockall); the service's other Python threads (health monitor, "
                         "watchdog) one priority below it, the Rerun logger at normal "
                         "priority.  Under FIFO there is no hot poll (--spin): the thread "
                         "blocks between commands")
    rt.add_argument("--cpu", type=int, default=None, metavar="N",
                    help="pin the estimator thread to CPU N (an isolated core, ideally)")
    rt.add_argument("--no-realtime-io", dest="realtime_io", action="store_false",
                    help="with --realtime, leave Zenoh's I/O threads at normal priority")
    parser.add_argument("--clock-skew", type=float, default=DEFAULTS.clock_skew, metavar="S",
                        help="an input stamped more than S s ahead of this computer's clock is "
                             "rejected on errors (a sender clock that lies must not move the "
                             "health, the captures or the statistics) (default: %(default)s)")
    parser.add_argument("--max-payload", type=int, default=DEFAULTS.max_payload, metavar="BYTES",
                        help="inputs larger than this are dropped before decoding, counted "
                             "(status oversized_by_key) and said on errors (default: twice the "
                             "largest valid message for the robot, plus 1 KiB)")
    parser.add_argument("--stale-timeout", type=float, default=DEFAULTS.stale_timeout, metavar="S",
                        help="after this many seconds without a cable command the input is "
                             "flagged stale (status `input.state`, one message on errors) "
                             "(default: %(default)s)")
    ros = parser.add_argument_group(
        "ROS 2", "ROS 2 topics on the same Zenoh session, as rmw_zenoh maps them: a ROS 2 system "
        "with RMW_IMPLEMENTATION=rmw_zenoh_cpp sees the node hrm_estimator and its topics "
        "(docs/ros2.md); the msgpack keys stay as they are")
    ros.add_argument("--ros2", action="store_true",
                     help="publish the estimate as ROS 2 topics and take cable commands and tip "
                          "forces from ROS 2 topics too")
    ros.add_argument("--ros-domain", type=int, default=None, metavar="N",
                     help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    ros.add_argument("--ros-namespace", default="", metavar="NS",
                     help="ROS namespace of the node and its topics, e.g. /robot1 "
                          "(default: none, so /joint_states, /tf, ...)")
    ros.add_argument("--ros-rate", type=float, default=100.0, metavar="HZ",
                     help="most messages per second on joint_states, tip_pose and tf, from the "
                          "newest estimate; every one costs the estimator's process ~0.2 ms of "
                          "Python (default: %(default)s)")
    ros.add_argument("--ros-viz-rate", type=float, default=30.0, metavar="HZ",
                     help="most messages per second on backbone, shape_markers and diagnostics "
                          "(default: %(default)s)")
    parser.add_argument("--model-dir", default=DEFAULTS.model_dir, metavar="DIR",
                        help="models an estimator/reload query may name (`hrm health --reload "
                             "NAME` loads DIR/NAME.toml); a client never passes a path, so "
                             "without this a reload only re-reads the --model file")
    parser.add_argument("--capture-dir", default=DEFAULTS.capture_dir, metavar="DIR",
                        help="where health captures (SPEC §6 recordings of the last seconds of "
                             "inputs and measurements) are written, as capture-*.csv (default: "
                             "$XDG_STATE_HOME/hrm/captures, else ~/.local/state/hrm/captures)")
    parser.add_argument("--capture-keep", type=int, default=DEFAULTS.capture_keep, metavar="N",
                        help="captures kept in --capture-dir; the oldest capture-*.csv are "
                             "deleted beyond it (default: %(default)s)")
    parser.add_argument("--capture-max-mb", type=float, default=DEFAULTS.capture_max_mb, metavar="MB",
                        help="most megabytes the captures in --capture-dir take; the oldest "
                             "are deleted beyond it, the newest always kept (default: %(default)s)")
    parser.add_argument("--capture-seconds", type=float, default=DEFAULTS.capture_seconds, metavar="S",
                        help="seconds a capture holds, on drift and by default on request "
                             "(at most the 30,000 newest measurements) (default: %(default)s)")
    parser.add_argument("--no-capture-on-drift", dest="capture_on_drift", action="store_false",
                        help="do not write a capture when a drift is raised (by default one "
                             "is written once 3/4 of its window lies after the drift's start)")
    add_zenoh_arguments(parser, "service")


def ros2_options(args: argparse.Namespace) -> Any:
    """`service.ros2.Ros2Options` from the ROS 2 options, or None without --ros2."""
    if not args.ros2:
        return None
    from .ros2 import Ros2Options  # rosbags is imported only with --ros2

    domain = args.ros_domain if args.ros_domain is not None else int(os.environ.get("ROS_DOMAIN_ID", "0"))
    return Ros2Options(domain=domain, namespace=args.ros_namespace, rate=args.ros_rate,
                       viz_rate=args.ros_viz_rate)


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    """ServiceConfig from parsed `hrm serve` options."""
    path = args.model_path
    params, effects = load_model(path) if path else (DEFAULTS.params, DEFAULTS.effects)
    measurement = load_measurement(path) if path else DEFAULTS.measurement
    if args.iterations < 1:
        raise ValueError("--iterations must be >= 1")
    if not args.clock_skew > 0:
        raise ValueError(f"--clock-skew must be positive, got {args.clock_skew}")
    if args.max_payload is not None and args.max_payload < 64:
        raise ValueError(f"--max-payload must be at least 64 bytes, got {args.max_payload}")
    if not args.capture_seconds > 0:
        raise ValueError("--capture-seconds must be positive")
    if args.cpu is not None and args.realtime is None:
        raise ValueError("--cpu goes with --realtime")
    rt = None if args.realtime is None else realtime.RealtimeOptions(
        args.realtime, args.cpu, args.realtime_io)
    return ServiceConfig(
        robot=args.robot, params=params, effects=effects, max_iterations=args.iterations,
        zenoh=zenoh_options(args, "service"),
        rerun=None if args.rerun == "off" else args.rerun,
        viz_rate=args.viz_rate, seq_timeout=args.seq_timeout, spin=args.spin,
        stale_timeout=args.stale_timeout, ros2=ros2_options(args),
        clock_skew=args.clock_skew, max_payload=args.max_payload,
        measurement=measurement, model_path=path,
        capture_dir=args.capture_dir, capture_keep=args.capture_keep,
        capture_max_mb=args.capture_max_mb, model_dir=args.model_dir,
        capture_seconds=args.capture_seconds, capture_on_drift=args.capture_on_drift,
        qp=args.qp, realtime=rt,
    )


def run(args: argparse.Namespace) -> int:
    """Run the service until SIGINT or SIGTERM, then shut down cleanly."""
    service = Service(config_from_args(args))

    hup = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        service.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGHUP, lambda signum, frame: hup.set())
    try:
        service.start()
    except ValueError:  # the session cannot open (a port taken, no router): said, no traceback
        service.close()
        raise
    if service.realtime is not None:
        print(service.realtime.summary(), flush=True)
    z = service.config.zenoh
    print(f"hrm serve: robot {args.robot!r}, model {service.slot.model_name}, "
          f"QP {args.qp}, listen {list(z.listen)}, connect {list(z.connect)}, rerun {args.rerun}, "
          f"ros2 {'off' if service.ros is None else service.ros.topics.namespace or '/'}; "
          "ready (Ctrl-C to stop)", flush=True)
    try:
        while not service.wait(0.1):
            if hup.is_set():  # reloaded here, not in the handler: the swap takes a lock
                hup.clear()
                service.reload()  # never raises: a bad model is said and the old one kept
    finally:
        service.close()
        c = service.status()["counters"]
        print(f"hrm serve: stopped after {c['estimated']} estimates "
              f"({c['dropped']} dropped, {c['rejected']} rejected)", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__)
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except ValueError as exc:  # a bad file or option: the message names it (as `hrm serve`)
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
