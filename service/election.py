"""One active estimator per robot id: a leader election on Zenoh liveliness tokens, among
estimators that prove they are estimators.

Every estimator of robot `R` declares the token `hrm/R/estimator/candidate/{instance}`,
where `instance` = start time (ns, 20 digits) + "-" + Zenoh id + "-" + robot file hash (12
hex digits, `robot_hash`), and watches `hrm/R/estimator/candidate/*`.  The verified
candidate with the smallest instance (the one that started first) is active; the others
stand by.  Liveliness tokens vanish when their session dies (a clean exit, `kill -9`, or a
lost link once Zenoh's lease expires), so a standby takes over as soon as Zenoh reports
the active one gone.

A candidate counts only once verified: its instance parses, and the session named in it
answers the status queryable `hrm/R/estimator/status` (the reply's replier id is that
Zenoh id) with that same instance and robot hash.  A token any other peer declares
(`.../candidate/0`, or a well-formed one naming a session that is no estimator) is
ignored and said once; an unverified one is asked again with a growing interval (0.5 s
to 30 s), so a real estimator whose status is slow to answer still counts within a
moment.  Access control (examples/zenoh/) is the second line: it lets only the
estimator role declare candidate tokens at all.

A newcomer asks for the tokens already present, and verifies them, before it decides,
so it stands by from its first estimate.  Two processes started within the propagation
delay may both believe they are first for that long; they settle as soon as each sees
the other.  Clocks of different hosts only decide who is "first", never correctness.
"""

from __future__ import annotations

import hashlib
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from solver.params import RobotParams

from . import schema

#: a candidate's instance: start time (ns), Zenoh id, robot hash
INSTANCE = re.compile(r"(\d{20})-([0-9a-f]{1,32})-([0-9a-f]{12})")
#: first and longest interval between verifications of an unverified candidate (s)
RECHECK_FIRST, RECHECK_MAX = 0.5, 30.0


def candidate_prefix(robot: str) -> str:
    """Key prefix of the candidate tokens of robot id `robot`."""
    return f"hrm/{robot}/estimator/candidate"


def robot_hash(params: RobotParams) -> str:
    """12 hex digits of SHA-256 of the robot's SPEC §1 TOML: which robot file it runs."""
    return hashlib.sha256(params.to_toml().encode()).hexdigest()[:12]


def make_instance(session: zenoh.Session, robot_file: str) -> str:
    """This process's instance: now (ns), its Zenoh id and `robot_file` (a `robot_hash`)."""
    return f"{time.time_ns():020d}-{session.zid()}-{robot_file}"


@dataclass
class _Pending:
    """A candidate not verified yet: when to ask again, and the interval after that."""

    at: float
    interval: float = RECHECK_FIRST
    reason: str | None = None  # why it does not count, once said


class Election:
    """Declares this process's candidate token; calls `on_change(active, others, winner)` on
    a change and `on_ignored(instance, reason)` once per candidate that does not count.

    Both run on the election's own thread (never on a Zenoh callback thread); `on_change`
    once at start and then whenever this process becomes active or standby (`winner`: the
    active instance).
    """

    def __init__(self, session: zenoh.Session, robot: str, instance: str,
                 on_change: Callable[[bool, int, str], None],
                 on_ignored: Callable[[str, str], None], query_timeout: float = 1.0) -> None:
        self.instance = instance
        self._session, self._status_key = session, schema.Keys(robot).status
        self._on_change, self._on_ignored = on_change, on_ignored
        self._timeout = query_timeout
        self._lock = threading.Lock()
        self._verified: set[str] = {instance}
        self._pending: dict[str, _Pending] = {}
        self._ignored: dict[str, str] = {}  # instance -> why
        self._active: bool | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        prefix = candidate_prefix(robot)
        live = session.liveliness()
        self._token = live.declare_token(f"{prefix}/{instance}")
        self._sub = live.declare_subscriber(f"{prefix}/*", self._on_sample, history=True)
        for reply in live.get(f"{prefix}/*", timeout=query_timeout):
            if reply.ok is not None:
                self._add(str(reply.ok.key_expr).rsplit("/", 1)[1])
        self._verify(time.monotonic())
        self._decide()
        self._thread = threading.Thread(target=self._loop, name="election", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return bool(self._active)

    def candidates(self) -> list[str]:
        """Verified live candidate instances, the active one first."""
        with self._lock:
            return sorted(self._verified)

    def ignored(self) -> dict[str, str]:
        """Live tokens that do not count (yet), and why."""
        with self._lock:
            return {**self._ignored, **{i: p.reason for i, p in self._pending.items() if p.reason}}

    def _add(self, inst: str) -> None:
        """A token appeared: pending verification (its own: verified at once)."""
        with self._lock:
            if inst == self.instance or inst in self._verified or inst in self._ignored:
                return
            if INSTANCE.fullmatch(inst) is None:
                self._ignored[inst] = ("not an estimator's candidate token (an instance is "
                                       "start-ns-zenohid-robothash)")
                reason = self._ignored[inst]
            else:
                self._pending.setdefault(inst, _Pending(time.monotonic()))
                return
        self._on_ignored(inst, reason)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        inst = str(sample.key_expr).rsplit("/", 1)[1]
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._lock:
                if inst != self.instance:
                    self._verified.discard(inst)
                    self._pending.pop(inst, None)
                    self._ignored.pop(inst, None)
        else:
            self._add(inst)
        self._wake.set()

    def _verify(self, now: float) -> None:
        """Ask the status queryable once for the candidates due; verify those whose session
        answers with their instance and robot hash."""
        with self._lock:
            due = {i: p for i, p in self._pending.items() if p.at <= now}
        if not due:
            return
        answered: set[tuple[str, str, str]] = set()  # (replier zid, instance, robot hash)
        for reply in self._session.get(self._status_key, timeout=self._timeout):
            if reply.ok is None or reply.replier_id is None:
                continue
            try:
                st = schema.decode_map(reply.ok.payload.to_bytes())
            except schema.SchemaError:
                continue
            answered.add((str(reply.replier_id.zid), str(st.get("instance")),
                          str(st.get("robot_hash"))))
        said = []
        unanswered = (f"no estimator with that Zenoh id answers {self._status_key} with this "
                      "instance and robot hash (not counted until one does)")
        with self._lock:
            for inst, p in due.items():
                if inst not in self._pending:
                    continue  # withdrawn meanwhile
                m = INSTANCE.fullmatch(inst)
                assert m is not None
                if (m.group(2), inst, m.group(3)) in answered:
                    del self._pending[inst]
                    self._verified.add(inst)
                    continue
                p.at, p.interval = time.monotonic() + p.interval, min(2 * p.interval, RECHECK_MAX)
                if p.reason is None:
                    p.reason = unanswered
                    said.append(inst)
        for inst in said:
            self._on_ignored(inst, unanswered)

    def _decide(self) -> None:
        with self._lock:
            winner = min(self._verified)
            others = len(self._verified) - 1
        active = winner == self.instance
        if active != self._active:
            self._active = active
            self._on_change(active, others, winner)

    def _loop(self) -> None:
        while not self._stop.is_set():
            if self._wake.wait(RECHECK_FIRST):
                self._wake.clear()
            if not self._stop.is_set():
                self._verify(time.monotonic())
                self._decide()

    def close(self) -> None:
        """Withdraw the candidate token (a standby takes over at once)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
        self._token.undeclare()
