"""The service's input stage: the three input rings read, decoded, validated and seq-checked,
the newest tip force held for the next tick, and the command stream's freshness.

Zenoh delivers `cmd/cable_lengths`, `sensor/tip_force` and `sensor/markers` into ring
channels (Rust side, no Python on arrival); everything below runs on the service's own
threads.  Commands and tip forces are read newest first (`service.conflation.LatestWins`):
the newest good command goes to the tick, the newest good force waits for it, the
conflated rest is validated later.  Measurements are taken one at a time, in order, and
handed to the health monitor.  Every bad message is counted and reported once
(`report(text, key, seq)`, the service's `errors` publisher), its text cut to
`MAX_ERROR_CHARS`.

The rules, besides the wire contract (`service.schema`):

- size: a payload over its key's limit (`payload_limits`: the largest valid message of the
  robot, twice, plus a KiB, unless configured) is dropped before it is copied or decoded;
- clock: a message stamped more than `clock_skew` s ahead of the service's clock is
  rejected (a sender's clock that lies must not move the health's pairing, the capture
  window or the statistics); one stamped behind is accepted (a delayed message, a replay)
  and its latency taken from its receipt (`latency`);
- seq: `schema.SeqGuard` (increasing per key; a far jump is a new stream only once confirmed).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import schema
from .conflation import LatestWins, oversized_error
from .counters import Counters
from .schema import CableCommand, Keys, MarkerObservation, SchemaError, TipForce

#: samples each input ring holds (over a second at 1 kHz); only a stalled estimator fills it
INPUT_RING = 2048
#: how far ahead of the service's clock a message may be stamped (s), by default
CLOCK_SKEW = 1.0
#: most characters of an error message (the input quoted in it included)
MAX_ERROR_CHARS = 400


def payload_limits(n_joints: int, limit: int | None = None) -> dict[str, int]:
    """The size limit (bytes) of each input's payload: `limit` for all, or by default twice
    the largest valid message for `n_joints` (every number a msgpack float64, the seq a
    uint64, every optional field) plus 1 KiB."""
    if limit is not None:
        return dict.fromkeys(("cable_lengths", "tip_force", "markers"), limit)
    big, seq = float(np.finfo(float).max), 2**64 - 1
    largest = {
        "cable_lengths": schema.encode_cable_lengths(big, seq, [big] * 4, [big] * 4),
        "tip_force": schema.encode_tip_force(big, seq, [big] * 3, "base"),
        "markers": schema.encode_markers(big, seq, [big] * 3, [[big] * 3] * n_joints),
    }
    return {name: 2 * len(payload) + 1024 for name, payload in largest.items()}


def short(text: str) -> str:
    """`text` cut to MAX_ERROR_CHARS, saying how long it was."""
    if len(text) <= MAX_ERROR_CHARS:
        return text
    return f"{text[:MAX_ERROR_CHARS]}... ({len(text)} characters, cut)"


class InputStage:
    """The inputs between Zenoh's rings and the tick; `attach` the rings, then take from them.

    `report(text, key, seq)` sends one message on `errors`; `measured(obs)` receives each
    good measurement.  Thread-safe: the estimator thread takes commands, forces and
    measurements, the watchdog forces and the freshness, the health monitor measurements.
    """

    def __init__(self, keys: Keys, n_joints: int, seq_timeout: float, stale_timeout: float,
                 counters: Counters, report: Callable[[str, str, int | None], None],
                 measured: Callable[[MarkerObservation], None],
                 clock_skew: float = CLOCK_SKEW, max_payload: int | None = None) -> None:
        self.keys, self.n_joints = keys, n_joints
        self.stale_timeout = stale_timeout
        self.clock_skew = clock_skew
        self.max_bytes = payload_limits(n_joints, max_payload)
        self._seq_timeout = seq_timeout
        self._counters, self._report, self._measured = counters, report, measured
        self._lock = threading.Lock()  # guards the force, the markers' seq guard, the freshness
        self._force_lock = threading.Lock()  # one drainer of the force ring at a time, in order
        self._marker_lock = threading.Lock()  # the same for the markers ring
        self._force: TipForce | None = None
        self._force_used = True
        self._marker_seq = schema.SeqGuard(seq_timeout)  # the command and force rings have their own
        self._commands: LatestWins | None = None
        self._forces: LatestWins | None = None
        self._markers: Any = None
        self._last_command: tuple[float, int] | None = None  # (monotonic arrival, seq)
        self._stale = False
        self.stale_events = 0

    def attach(self, commands: Any, forces: Any, markers: Any) -> None:
        """The Zenoh ring channel handlers of cable_lengths, tip_force and markers."""
        k = self.keys
        self._commands = LatestWins(
            commands, k.cable_lengths, lambda b: self._clocked(schema.decode_cable_lengths(b)),
            lambda exc: self.reject("cable_lengths", k.cable_lengths, exc), self._seq_timeout,
            self.max_bytes["cable_lengths"])
        self._forces = LatestWins(
            forces, k.tip_force, lambda b: self._clocked(schema.decode_tip_force(b)),
            lambda exc: self.reject("tip_force", k.tip_force, exc), self._seq_timeout,
            self.max_bytes["tip_force"])
        self._markers = markers

    def reject(self, name: str, key: str, exc: SchemaError | ValueError) -> None:
        """Count a bad message on input `name` and report it (its text cut short)."""
        self._counters.reject(name)
        self._report(short(str(exc)), key, exc.seq if isinstance(exc, SchemaError) else None)

    def _clocked(self, msg: Any) -> Any:
        """`msg`, unless it is stamped more than `clock_skew` s ahead of this clock."""
        ahead = msg.t - time.time()
        if ahead > self.clock_skew:
            raise SchemaError(f"t = {msg.t!r} s is {ahead:.3g} s ahead of the service's clock "
                              f"(more than the clock skew of {self.clock_skew:g} s allowed): "
                              "a sender clock to fix (NTP, PTP); rejected", msg.seq)
        return msg

    def latency(self, cmd: CableCommand, now: float, service_time: float) -> float:
        """Latency (s) of an estimate published at `now` of command `cmd`, taken `service_time`
        s before: from the command's stamp, unless that lies further behind its receipt than
        the clock skew (a sender's clock behind, or a replay): then from its receipt."""
        latency = now - cmd.t
        if latency - service_time > self.clock_skew:
            self._counters.clock_behind += 1
            return service_time
        return latency

    # -- commands and tip forces ------------------------------------------------------------
    def take_command(self, sample: Any) -> tuple[CableCommand, float] | None:
        """The newest good command (`sample` or a later one in the ring) and when it was taken
        (perf_counter), or None; the newest tip force is taken too.  The older commands are
        queued for `validate_conflated`, so this costs the same whatever the backlog."""
        assert self._commands is not None
        self.take_force()
        cmd = self._commands.take(sample)
        if cmd is None:
            return None
        with self._lock:
            self._last_command = (time.monotonic(), cmd.seq)
        return cmd, time.perf_counter()

    def take_force(self, validate: int = 0) -> None:
        """Keep the newest good tip force waiting in its ring (a good force replaced before an
        estimate used it counts as dropped), then validate up to `validate` conflated ones."""
        assert self._forces is not None
        with self._force_lock:
            force = self._forces.take()
            if force is not None:
                with self._lock:
                    if not self._force_used:
                        self._counters.forces_dropped += 1
                    self._force, self._force_used = force, False
            self._forces.validate(validate)

    def use_force(self) -> TipForce | None:
        """The newest good tip force for the tick about to run (None: none has arrived)."""
        with self._lock:
            self._force_used = True
            return self._force

    def validate_conflated(self, budget: int) -> bool:
        """Validate up to `budget` queued conflated commands, else tip forces (skipped while
        the watchdog holds them); True if there was any to validate."""
        assert self._commands is not None and self._forces is not None
        done = self._commands.validate(budget)
        if done < budget and self._forces.pending and self._force_lock.acquire(blocking=False):
            try:
                done += self._forces.validate(budget - done)
            finally:
                self._force_lock.release()
        return done > 0

    def ring_counters(self) -> dict[str, dict[str, int]]:
        """Each command and force ring's own counts (`LatestWins.counters`; zeros before `attach`)."""
        rings = {"cable_lengths": self._commands, "tip_force": self._forces}
        return {name: r.counters() if r is not None else dict.fromkeys(
            ("received", "conflated", "unvalidated", "pending", "oversized"), 0)
            for name, r in rings.items()}

    # -- measurements ---------------------------------------------------------------------
    def admit_marker(self, payload: bytes) -> MarkerObservation | None:
        """Decode, validate and seq-check one measurement; None (and an error) if bad."""
        key = self.keys.markers
        try:
            obs = self._clocked(schema.decode_markers(payload, self.n_joints))
            with self._lock:
                prev = self._marker_seq.check(key, obs.seq, time.monotonic())
        except SchemaError as exc:
            self.reject("markers", key, exc)
            obs = None
        else:
            if prev is not None and obs.seq > prev + 1:
                self._counters.markers_missed += obs.seq - prev - 1
        # counted once judged, so that a status showing it also shows its outcome
        self._counters.markers_received += 1
        return obs

    def take_markers(self, budget: int | None, wait: bool) -> int:
        """Take up to `budget` (None: all) measurements out of their ring, validated, to
        `measured`; how many were taken (0 if another thread is at it and not `wait`)."""
        if not self._marker_lock.acquire(blocking=wait):
            return 0
        taken = 0
        try:
            while budget is None or taken < budget:
                sample = self._markers.try_recv()
                if sample is None:
                    break
                taken += 1
                if len(sample.payload) > self.max_bytes["markers"]:
                    self._counters.markers_oversized += 1
                    self._counters.markers_received += 1
                    self.reject("markers", self.keys.markers,
                                oversized_error(len(sample.payload), self.max_bytes["markers"]))
                    continue
                obs = self.admit_marker(sample.payload.to_bytes())
                if obs is not None:
                    self._measured(obs)
        finally:
            self._marker_lock.release()
        return taken

    # -- freshness --------------------------------------------------------------------------
    def freshness(self) -> dict[str, Any]:
        """Freshness of the command stream: "waiting" (none yet), "fresh" or "stale".

        Stale: no command for more than `stale_timeout` s (a lost publisher).  The service
        then publishes nothing (it never repeats an old estimate as a new one); the last
        estimate's `input_t` tells its age, and this state says so explicitly.
        """
        with self._lock:
            last = self._last_command
        if last is None:
            return {"state": "waiting", "stale": False, "age": None, "last_seq": None,
                    "stale_timeout": self.stale_timeout, "stale_events": self.stale_events}
        age = time.monotonic() - last[0]
        stale = age > self.stale_timeout
        return {"state": "stale" if stale else "fresh", "stale": stale, "age": age,
                "last_seq": last[1], "stale_timeout": self.stale_timeout,
                "stale_events": self.stale_events}

    def went_stale(self) -> dict[str, Any] | None:
        """The freshness, on the fresh -> stale transition only (counted); else None."""
        st = self.freshness()
        went = st["stale"] and not self._stale
        if went:
            self.stale_events += 1
        self._stale = st["stale"]
        return st if went else None
