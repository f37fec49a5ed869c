"""One active estimator per robot id: a leader election on Zenoh liveliness tokens.

Every estimator of robot `R` declares the token `hrm/R/estimator/candidate/{instance}`,
where `instance` = start time (ns, zero-padded) + "-" + Zenoh id, and watches
`hrm/R/estimator/candidate/*`.  The candidate with the smallest instance (the one that
started first) is active; the others stand by.  Liveliness tokens vanish when their
session dies (a clean exit, `kill -9`, or a lost link once Zenoh's lease expires), so a
standby takes over as soon as Zenoh reports the active one gone.

A newcomer asks for the tokens already present before it decides, so it stands by from
its first estimate.  Two processes started within the propagation delay may both
believe they are first for that long; they settle as soon as each sees the other's
token.  Clocks of different hosts only decide who is "first", never correctness.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh


def candidate_prefix(robot: str) -> str:
    """Key prefix of the candidate tokens of robot id `robot`."""
    return f"hrm/{robot}/estimator/candidate"


class Election:
    """Declares this process's candidate token; calls `on_change(active, others)` on a change.

    `on_change` runs on the election's own thread (never on a Zenoh callback thread), once
    at start and then whenever this process becomes active or standby.
    """

    def __init__(self, session: zenoh.Session, robot: str,
                 on_change: Callable[[bool, int], None], query_timeout: float = 1.0) -> None:
        self.instance = f"{time.time_ns():020d}-{session.zid()}"
        self._on_change = on_change
        self._lock = threading.Lock()
        self._candidates: set[str] = {self.instance}
        self._active: bool | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        prefix = candidate_prefix(robot)
        live = session.liveliness()
        self._token = live.declare_token(f"{prefix}/{self.instance}")
        self._sub = live.declare_subscriber(f"{prefix}/*", self._on_sample, history=True)
        for reply in live.get(f"{prefix}/*", timeout=query_timeout):
            if reply.ok is not None:
                self._add(str(reply.ok.key_expr))
        self._decide()
        self._thread = threading.Thread(target=self._loop, name="election", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return bool(self._active)

    def candidates(self) -> list[str]:
        """Live candidate instances, the active one first."""
        with self._lock:
            return sorted(self._candidates)

    def _add(self, key: str) -> None:
        with self._lock:
            self._candidates.add(key.rsplit("/", 1)[1])

    def _on_sample(self, sample: zenoh.Sample) -> None:
        inst = str(sample.key_expr).rsplit("/", 1)[1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._candidates.discard(inst)
            else:
                self._candidates.add(inst)
            self._candidates.add(self.instance)
        self._wake.set()

    def _decide(self) -> None:
        with self._lock:
            active = min(self._candidates) == self.instance
            others = len(self._candidates) - 1
        if active != self._active:
            self._active = active
            self._on_change(active, others)

    def _loop(self) -> None:
        while not self._stop.is_set():
            if self._wake.wait(0.5):
                self._wake.clear()
                if not self._stop.is_set():
                    self._decide()

    def close(self) -> None:
        """Withdraw the candidate token (a standby takes over at once)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
        self._token.undeclare()
