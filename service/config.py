"""Zenoh session configuration shared by the service and every client.

The embedded default needs no router: the service listens in peer mode on
`DEFAULT_ENDPOINT` (loopback) and clients connect to it, with multicast scouting
off so nothing leaves 127.0.0.1.  `--mode client --connect tcp/HOST:PORT` talks
through a Zenoh router instead; `--zenoh-config FILE` hands a JSON5 file to Zenoh
as is (explicit `--mode/--listen/--connect` options still override it).

Every session advertises a link lease of `DEFAULT_LEASE` (Zenoh's own default is 10 s):
the other side drops a link that sent nothing (not even a keep-alive, every lease/4) for
that long, so a host that vanishes without closing its connections (power, cable,
partition) loses its liveliness tokens, and a standby estimator takes over, within it.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import zenoh

#: where the service listens, and clients connect, when nothing else is said.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7450"
#: link lease (s) every session advertises unless told otherwise (Zenoh's default: 10 s)
DEFAULT_LEASE = 2.0
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """Mode, endpoints and an optional JSON5 file; `None` fields mean "Zenoh's own default"."""

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False
    #: link lease (s); None: DEFAULT_LEASE, or the file's own when a config file is given
    lease: float | None = None

    def build(self) -> zenoh.Config:
        """The zenoh.Config: the file (if any), then these options on top."""
        conf = zenoh.Config()
        if self.config_file:
            if not Path(self.config_file).is_file():
                raise ValueError(f"{self.config_file}: no such file (--zenoh-config wants a Zenoh "
                                 "JSON5 configuration file)")
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as exc:
                raise ValueError(f"{self.config_file}: not a valid Zenoh JSON5 configuration: "
                                 f"{_zenoh_reason(exc)}") from None
        if self.mode is not None:
            if self.mode not in MODES:
                raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
            conf.insert_json5("mode", json.dumps(self.mode))
        for option, endpoints in (("listen", self.listen), ("connect", self.connect)):
            if endpoints:
                try:
                    conf.insert_json5(f"{option}/endpoints", json.dumps(list(endpoints)))
                except zenoh.ZError as exc:
                    raise ValueError(f"--{option} {' '.join(endpoints)}: {_zenoh_reason(exc)} "
                                     "(e.g. tcp/127.0.0.1:7447)") from None
        if self.connect:  # reconnect quickly when the other side restarts (defaults: 1 s .. 4 s)
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}))
        if self.config_file is None or self.multicast:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        lease = self.effective_lease
        if lease is not None:
            if not 0.1 <= lease <= 3600:
                raise ValueError(f"zenoh lease must be between 0.1 and 3600 s, got {lease}")
            conf.insert_json5("transport/link/tx/lease", json.dumps(round(lease * 1000)))
        return conf

    @property
    def effective_lease(self) -> float | None:
        """The link lease (s) this session advertises; None: the config file's own."""
        if self.lease is not None:
            return self.lease
        return DEFAULT_LEASE if self.config_file is None else None

    def open(self) -> zenoh.Session:
        """Open a session with this configuration; ValueError saying why it cannot be (a bad
        endpoint, a port taken, nothing to connect to)."""
        conf = self.build()
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            raise ValueError(f"cannot open the Zenoh session (mode {self.mode}, listen "
                             f"{list(self.listen)}, connect {list(self.connect)}): "
                             f"{_zenoh_reason(exc)}") from None


def _zenoh_reason(exc: zenoh.ZError) -> str:
    """A Zenoh error's text without the Rust source locations and wrappers around it."""
    text = str(exc).split(" at /")[0].strip()
    return text.split('msg: "', 1)[-1]


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """Add --mode/--listen/--connect/--zenoh-config/--multicast; `role` is "service" or "client"."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="Zenoh session mode (default: peer)")
    default = ("listen on " if role == "service" else "connect to ") + DEFAULT_ENDPOINT
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default: {default} "
                        "unless --connect or --zenoh-config is given)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. a router's tcp/127.0.0.1:7447; repeatable")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 configuration file, passed to Zenoh as is")
    g.add_argument("--multicast", action="store_true",
                   help="enable multicast scouting (off by default so traffic stays on loopback)")
    g.add_argument("--lease", type=float, default=None, metavar="S",
                   help="link lease: the other side drops this session after S s without even a "
                        f"keep-alive (a vanished host; for an estimator, when a standby takes "
                        f"over) (default: {DEFAULT_LEASE:g}, or the --zenoh-config file's)")


def zenoh_options(args: argparse.Namespace, role: str) -> ZenohOptions:
    """ZenohOptions from parsed arguments, filling in the embedded loopback default."""
    listen, connect = tuple(args.listen), tuple(args.connect)
    mode = args.mode
    if not (listen or connect or args.zenoh_config):
        if role == "service":
            listen = (DEFAULT_ENDPOINT,)
        else:
            connect = (DEFAULT_ENDPOINT,)
    if mode is None and not args.zenoh_config:
        mode = "peer"
    return ZenohOptions(mode, listen, connect, args.zenoh_config, args.multicast, args.lease)

