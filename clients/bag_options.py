"""The command-line side of rosbag2 recordings: which paths are bags, and the options that
name a bag's topics and its time alignment. Light on purpose (no ROS message code), so the
`hrm` command loads `clients.bag` and rosbags only when it meets a bag."""

from __future__ import annotations

import argparse
from pathlib import Path

#: ways to align the inputs to the measurement times, the default first
ALIGNMENTS = ("interpolate", "hold")
#: the roles of the topics a bag is read by, in `--topics` order
ROLES = ("cable_lengths", "tip_force", "tip_measured", "markers_measured")


def is_bag(path: str | Path) -> bool:
    """True for an MCAP file or a rosbag2 directory (metadata.yaml); CSV otherwise."""
    p = Path(path)
    return p.suffix == ".mcap" or (p.is_dir() and (p / "metadata.yaml").exists())


def add_bag_arguments(p: argparse.ArgumentParser, align: bool = False) -> None:
    """The options that name a bag's topics (`--ros-namespace`, `--topics`), and with
    `align` how its inputs are aligned to the measurements (`--align`)."""
    g = p.add_argument_group("rosbag2 (.mcap) recordings")
    if align:
        g.add_argument("--align", choices=ALIGNMENTS, default=ALIGNMENTS[0],
                       help="inputs at each measurement time: interpolated linearly between the "
                            "messages around it, or the newest one held (default: %(default)s; "
                            "see docs/rosbag.md)")
    g.add_argument("--ros-namespace", default="", metavar="NS",
                   help="ROS namespace of the documented topics (default: none)")
    g.add_argument("--topics", nargs="+", default=(), metavar="ROLE=TOPIC",
                   help=f"topic of a role, replacing the documented name; roles: {', '.join(ROLES)} "
                        "(e.g. tip_measured=/tracker/tip)")
