"""`hrm status [ROBOT|*]`: ask the estimators what they are doing (the status queryable).

Queries `hrm/{robot}/estimator/status` (`*` for the whole fleet, the default) with no
reply consolidation, so an active and a standby estimator of one robot both answer,
and prints one line per estimator: robot, role, model, input state, counters and the
end-to-end latency percentiles, then its live model health (`hrm health`).
`--json` prints the full replies instead.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import zenoh

from clients.health import health_line
from clients.sim import open_session
from service import schema
from service.config import add_zenoh_arguments


def status_key(robot: str) -> str:
    """The status key of robot id `robot`, or of every robot for `*`."""
    return "hrm/*/estimator/status" if robot == "*" else schema.Keys(robot).status


def query_fleet(session: zenoh.Session, robot: str, timeout: float) -> list[dict[str, Any]]:
    """Every status reply on `hrm/{robot}/estimator/status` within `timeout` s."""
    replies = session.get(status_key(robot), timeout=timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return [schema.decode_map(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def summary_line(st: dict[str, Any]) -> str:
    """One estimator's status in a line (latencies in µs)."""
    c, lat = st["counters"], st.get("latency", {})
    p = "  ".join(f"{k} {lat[k] * 1e6:.0f}" for k in ("p50", "p99") if k in lat)
    state = st.get("input", {}).get("state", "?")
    line = (f"{st['config']['robot']:<10}{st.get('role', 'active'):<9}{st['model']:<30}{state:<8}"
            f"received {c['received']}, estimated {c['estimated']}, dropped {c['dropped']}, "
            f"rejected {c['rejected']}; latency µs {p or '-'}")
    if "health" in st:
        line += "\n    health: " + health_line(st["health"])
    return line


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm status`."""
    p = subparsers.add_parser("status", help="list live estimators and their counters",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("robot", nargs="?", default="*", help="robot id, or * for all (default)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="how long to wait for replies (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the full status replies as JSON")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the fleet's status; exit code 1 when no estimator answered."""
    with open_session(args) as session:
        replies = query_fleet(session, args.robot, args.timeout)
    if args.json:
        print(json.dumps(replies, indent=2, default=str))
    else:
        for st in sorted(replies, key=lambda s: (s["config"]["robot"], s.get("role", ""))):
            print(summary_line(st))
    if not replies:
        print(f"hrm status: no estimator answered on {status_key(args.robot)}")
        return 1
    return 0
