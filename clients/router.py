"""`hrm router`: a Zenoh router in a Python session (no separate zenohd binary needed).

Estimators (`hrm serve --mode client --connect ENDPOINT`) and robots/clients connect to
it; it routes between them and, with a configuration file such as
`examples/zenoh/router.json5`, enforces TLS, user/password authentication and access
control.  Stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType

from service.config import ZenohOptions, add_zenoh_arguments

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def router_options(args: argparse.Namespace) -> ZenohOptions:
    """Router-mode options: --listen (default DEFAULT_ROUTER_ENDPOINT unless a file says)."""
    listen = tuple(args.listen)
    if not listen and not args.zenoh_config:
        listen = (DEFAULT_ROUTER_ENDPOINT,)
    return ZenohOptions("router", listen, tuple(args.connect), args.zenoh_config, args.multicast,
                        args.lease)


def run(args: argparse.Namespace) -> int:
    """Open the router session and hold it until a signal."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    opts = router_options(args)
    with opts.open() as session:
        print(f"hrm router: zid {session.zid()}, listen {list(opts.listen) or 'from config'}, "
              f"config {opts.config_file}; ready (Ctrl-C to stop)", flush=True)
        while not stop.wait(0.5):
            pass
    print("hrm router: stopped", flush=True)
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, "service")
    p.set_defaults(func=run, mode="router")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("router", help="run a Zenoh router (fleet, TLS, access control)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p)


def main(argv: list[str] | None = None) -> int:
    """`python -m clients.router`."""
    p = argparse.ArgumentParser(prog="python -m clients.router", description=__doc__)
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
