"""`hrm health [ROBOT]`: the live model health of an estimator, a capture, a reload.

Without options it queries `hrm/{robot}/estimator/health` and prints the state
("settling", "ok", "drift", "no_measurement"), the drifting channel, since when, the
recent residual in units of the noise, and where the drift lies (what it correlates
with).  `--watch` follows the published health messages instead.

    hrm health --capture 30s            # the service writes the last 30 s (SPEC §6 CSV)
    hrm diagnose ~/.local/state/hrm/captures/capture-...csv --model-out models/fitted.toml
    hrm health --reload fitted          # models/fitted.toml, swapped in between ticks

The capture and the model file are on the service's machine.  A client names neither
path: captures go to the service's --capture-dir (`--name` picks the file name at most),
and a reload names a model of the service's --model-dir (`hrm serve --model-dir models`).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import zenoh

from clients.sim import open_session
from service import schema
from service.config import add_zenoh_arguments


def parse_seconds(text: str) -> float:
    """"30", "30s", "2m", "500ms" -> seconds."""
    t = text.strip().lower()
    units = {"ms": 1e-3, "s": 1.0, "m": 60.0}
    suffix = next((u for u in units if t.endswith(u)), "")
    try:
        seconds = float(t[: len(t) - len(suffix)]) * units.get(suffix, 1.0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 30s, 2m)") from None
    if not seconds > 0:
        raise argparse.ArgumentTypeError(f"duration must be positive, got {text!r}")
    return seconds


def query(session: zenoh.Session, key: str, request: dict[str, Any] | None,
          timeout: float) -> dict[str, Any] | None:
    """The first reply to a query on `key` (msgpack map payload), or None."""
    payload = None if request is None else schema.encode_map(request)
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return schema.decode_map(reply.ok.payload.to_bytes())
    return None


def health_line(h: dict[str, Any]) -> str:
    """One health report in a line (and the location's sentence on a second one)."""
    residual = h.get("residual")
    res = "-" if residual is None else f"{residual:.2f} × noise"
    since = h.get("since")
    head = f"{h['state']}"
    if h.get("channel"):
        head += f" on {h['channel']}"
    if since is not None:
        head += f" since {time.strftime('%H:%M:%S', time.localtime(since))}"
    text = f"{head}; residual {res}"
    loc = h.get("location") or {}
    if loc.get("text"):
        text += f"\n    {loc['text']}"
    return text


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm health`."""
    p = subparsers.add_parser("health", help="live model health: state, capture, reload",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("robot", nargs="?", default=schema.DEFAULT_ROBOT,
                   help="robot id (default: %(default)s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--capture", type=parse_seconds, metavar="DURATION",
                   help="have the service write the last DURATION (e.g. 30s) of inputs and "
                        "measurements as a SPEC §6 recording; prints its path")
    g.add_argument("--reload", nargs="?", const="", metavar="NAME",
                   help="have the service load model NAME of its --model-dir (NAME.toml; "
                        "default: re-read its --model file), swapped in between ticks")
    g.add_argument("--watch", action="store_true", help="print every published health message")
    p.add_argument("--name", default=None,
                   help="with --capture: the file name, written as capture-NAME.csv in the "
                        "service's --capture-dir (default: a time stamp); never a path")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="how long to wait for the reply (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the full reply as JSON")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Query, capture, reload or watch; exit code 1 when no estimator answered or it failed."""
    keys = schema.Keys(args.robot)
    with open_session(args) as session:
        if args.watch:
            sub = session.declare_subscriber(keys.health)
            try:
                for sample in sub:
                    h = schema.decode_map(sample.payload.to_bytes())
                    print(json.dumps(h, default=str) if args.json else health_line(h), flush=True)
            except KeyboardInterrupt:
                return 0
            return 0
        if args.capture is not None:
            req: dict[str, Any] = {"seconds": args.capture}
            if args.name:
                req["name"] = args.name
            key, reply = keys.capture, query(session, keys.capture, req, args.timeout)
        elif args.reload is not None:
            req = {"model": args.reload} if args.reload else {}
            key, reply = keys.reload, query(session, keys.reload, req, args.timeout)
        else:
            key, reply = keys.health, query(session, keys.health, None, args.timeout)
    if reply is None:
        print(f"hrm health: no estimator answered on {key}")
        return 1
    if args.json:
        print(json.dumps(reply, indent=2, default=str))
    elif key == keys.health:
        print(health_line(reply))
    elif not reply.get("ok"):
        print(f"hrm health: {reply.get('error')}")
    elif key == keys.capture:
        print(f"captured {reply['rows']} samples ({reply['t1'] - reply['t0']:.1f} s): {reply['path']}")
    else:
        print(f"reloaded {reply['model_path']}: model {reply['model']} (reload {reply['reloads']})")
    return 0 if reply.get("ok", True) else 1
