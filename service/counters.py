"""What the service counts and times: messages by input key and outcome, estimates by
status, and rolling statistics of latency, service and solve time (fixed memory).

The input rings (`service.conflation.LatestWins`) count what they received, conflated and
dropped unvalidated themselves; `Counters.report` merges their counts with these into the
status reply's `counters` map.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from . import schema

#: the inputs counted by key, as the status reply names them
INPUTS = ("cable_lengths", "tip_force", "markers")


class RollingStats:
    """The last `size` samples of a quantity, for percentiles (fixed memory)."""

    def __init__(self, size: int = 4096) -> None:
        self._buf = np.zeros(size)
        self._n = 0

    def add(self, x: float) -> None:
        self._buf[self._n % self._buf.size] = x
        self._n += 1

    def summary(self) -> dict[str, float | int]:
        """count, mean, p50, p90, p99 and max (same unit as the samples)."""
        v = self._buf[: min(self._n, self._buf.size)]
        if v.size == 0:
            return {"count": 0}
        p50, p90, p99 = np.percentile(v, [50, 90, 99])
        return {"count": self._n, "mean": float(v.mean()), "p50": float(p50),
                "p90": float(p90), "p99": float(p99), "max": float(v.max())}


class Counters:
    """The service's counts (thread-safe where two threads count the same thing)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.markers_received = 0  # the command and force rings count their own
        self.rejected = dict.fromkeys(INPUTS, 0)
        self.forces_dropped = 0  # good tip forces replaced before an estimate used them
        self.markers_missed = 0  # seq gaps on sensor/markers: lost, or overwritten in the ring
        self.markers_oversized = 0  # measurements over the size limit, dropped undecoded
        self.clock_behind = 0  # commands stamped further behind than the clock skew
        self.estimated = 0
        self.statuses = dict.fromkeys(schema.STATUSES, 0)
        self.latency = RollingStats()  # s, from a command's t to its estimate's publication
        self.service_time = RollingStats()  # s, from taking a command to its estimate's publication
        self.solve_time = RollingStats()  # s, the tick itself

    def reject(self, name: str) -> None:
        """One bad message on input `name`."""
        with self._lock:
            self.rejected[name] += 1

    def estimate(self, status: str, latency: float, service_time: float,
                 solve_time: float) -> None:
        """One estimate published."""
        self.estimated += 1
        self.statuses[status] += 1
        self.latency.add(latency)
        self.service_time.add(service_time)
        self.solve_time.add(solve_time)

    def report(self, rings: dict[str, dict[str, int]]) -> dict[str, Any]:
        """The status reply's `counters`, with the rings' own counts (`LatestWins.counters`)."""
        with self._lock:
            received = {"markers": self.markers_received}
            rejected = dict(self.rejected)
            forces_dropped = self.forces_dropped
        for name, c in rings.items():
            received[name] = c["received"]
        dropped = {name: c["conflated"] + c["unvalidated"] for name, c in rings.items()}
        dropped["tip_force"] += forces_dropped
        return {
            "received": sum(received.values()), "estimated": self.estimated,
            "dropped": sum(dropped.values()), "rejected": sum(rejected.values()),
            "received_by_key": received, "dropped_by_key": dropped,
            "rejected_by_key": rejected, "statuses": dict(self.statuses),
            "unvalidated_by_key": {n: c["unvalidated"] for n, c in rings.items()},
            "markers_missed": self.markers_missed,
            "pending_by_key": {n: c["pending"] for n, c in rings.items()},
            "oversized_by_key": {**{n: c["oversized"] for n, c in rings.items()},
                                 "markers": self.markers_oversized},
            "clock_behind": self.clock_behind,
        }

    def timing(self) -> dict[str, dict[str, float | int]]:
        """The status reply's latency, service_time and solve_time statistics (s)."""
        return {"latency": self.latency.summary(), "service_time": self.service_time.summary(),
                "solve_time": self.solve_time.summary()}
