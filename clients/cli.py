"""The `hrm` command: one sub-command per module, each registering itself with `add_parser`.

Every sub-command module exposes `add_parser(subparsers)`, which adds its parser and
sets `func` (a callable taking the parsed arguments and returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from service import serve

#: top-level sub-commands, in --help order
COMMANDS = ("clients.demo", "clients.sim", "clients.replay", "clients.record",
            "clients.diagnose", "clients.generate", "clients.paper", "clients.router",
            "clients.certs", "clients.status", "clients.health", "clients.urdf",
            "clients.screenshot")
#: `hrm bench ...` sub-commands
BENCHES = ("clients.bench_latency", "clients.bench_solver", "clients.bench_tick", "clients.bench_load",
           "clients.bench_diagnose", "clients.bench_health")


def _register(subparsers: argparse._SubParsersAction, modules: tuple[str, ...]) -> None:
    for name in modules:
        importlib.import_module(name).add_parser(subparsers)


def build_parser() -> argparse.ArgumentParser:
    """The `hrm` parser with every available sub-command."""
    parser = argparse.ArgumentParser(
        prog="hrm", description="Real-time shape estimator for cable-driven rolling-joint "
                                "hyper-redundant manipulators. Start with `hrm demo`.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sp = sub.add_parser("serve", help="run the Zenoh estimator service",
                        description="Run the estimator service: subscribes to "
                                    "hrm/{robot}/cmd/cable_lengths and sensor/tip_force, "
                                    "publishes estimate/shape (SPEC §5). Stops on SIGINT/SIGTERM.")
    serve.add_arguments(sp)
    sp.set_defaults(func=serve.run)
    _register(sub, COMMANDS[:4])
    bench = sub.add_parser("bench", help="benchmarks (latency over Zenoh, solver speed)",
                           description="Benchmarks; see `hrm bench COMMAND --help`.")
    _register(bench.add_subparsers(dest="bench", required=True, metavar="BENCH"), BENCHES)
    _register(sub, COMMANDS[4:])
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `hrm` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"hrm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file the command was given: name it, no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"hrm {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
