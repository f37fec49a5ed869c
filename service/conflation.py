"""Latest wins, at a cost independent of the backlog: the newest good message of an input
ring goes onto the hot path, the conflated rest is validated off it.

`LatestWins.take` empties the ring (a Zenoh `try_recv` per waiting sample, no decoding),
then decodes, validates and seq-checks from the newest backwards until one is good: with
good input that is one decode per tick whatever the backlog (a 10 kHz flood used to cost
the estimator a decode of every sample, ten per tick).  The samples older than the one
taken are queued, in arrival order, and `validate` checks them later, a few at a time
(the service does it while the estimator waits and, under a flood that never lets it
wait, one per tick): each bad one still gets its error message, each good one counts as
conflated.  The queue is bounded (`PENDING_LIMIT` samples); what falls off its old end
counts as `unvalidated` (dropped without being looked at).  A payload over `max_bytes` is
dropped before it is copied out of Zenoh or decoded (counted as `oversized`, reported).

Seq order, judged from the newest.  The message taken is checked against the last one
taken on its key (`schema.SeqGuard`: it must be greater, unless the key was quiet for the
guard's timeout, a restarted publisher).  A conflated message arrived between two taken
ones, so its seq must lie strictly between theirs and increase along the arrival order;
one that is not lower than the newer taken message is reported as "does not increase"
after the fact (that message already won, so the out-of-order one is the conflated one).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .schema import SchemaError, SeqGuard

#: most conflated samples waiting for validation, per ring (a second at 2 kHz)
PENDING_LIMIT = 2048


def oversized_error(size: int, limit: int) -> SchemaError:
    """The error of a payload of `size` bytes dropped, undecoded, for its key's `limit`."""
    return SchemaError(f"payload of {size} bytes, over the limit of {limit} bytes on this key "
                       "(the largest valid message and a margin); dropped undecoded")


@dataclass
class _Batch:
    """The conflated samples of one `take`, oldest first, and the seqs that bound them."""

    samples: list[bytes]  # payloads
    prev: int | None  # seq of the last good message before the next one to check (None: any)
    newest: int  # seq of the message taken, which arrived after all of these
    next: int = field(default=0)


class LatestWins:
    """One input ring (a Zenoh `RingChannel` handler) read newest first.

    `decode(bytes)` returns a message with a `seq` or raises `SchemaError`; `reject(exc)`
    is called once per bad message (it reports and counts it).  Not thread-safe: one
    caller at a time (the service holds a lock where two threads drain one ring).
    """

    def __init__(self, ring: Any, key: str, decode: Callable[[bytes], Any],
                 reject: Callable[[SchemaError], None], seq_timeout: float,
                 max_bytes: int | None = None) -> None:
        self._ring, self.key, self._decode, self._reject = ring, key, decode, reject
        self.max_bytes = max_bytes
        self._guard = SeqGuard(seq_timeout)
        self._pending: deque[_Batch] = deque()
        self.pending = 0  # conflated samples waiting for validation
        self.received = 0  # samples taken out of the ring
        self.conflated = 0  # good messages a newer one replaced
        self.unvalidated = 0  # conflated samples dropped from the full queue unchecked
        self.oversized = 0  # payloads over max_bytes, dropped undecoded

    def take(self, first: Any = None) -> Any | None:
        """The newest good message of the ring (after `first`, already received), or None.

        Cost: one `try_recv` per waiting sample, plus one decode per sample from the
        newest back to the first good one; everything older is queued for `validate`.
        """
        # payload bytes, not samples: a Zenoh sample pins the whole network batch it came
        # in, and a queue of samples from a flood held over 100 MiB that way
        batch: list[bytes] = []
        sample = first if first is not None else self._ring.try_recv()
        while sample is not None:
            self.received += 1
            payload = sample.payload
            if self.max_bytes is not None and len(payload) > self.max_bytes:
                self.oversized += 1
                self._reject(oversized_error(len(payload), self.max_bytes))
            else:
                batch.append(payload.to_bytes())
            sample = self._ring.try_recv()
        now = time.monotonic()
        while batch:
            payload = batch.pop()
            try:
                msg = self._decode(payload)
                prev = self._guard.check(self.key, msg.seq, now)
            except SchemaError as exc:
                self._reject(exc)
                continue
            if batch:
                self._queue(_Batch(batch, prev, msg.seq))
            return msg
        return None

    def _queue(self, batch: _Batch) -> None:
        self._pending.append(batch)
        self.pending += len(batch.samples)
        while self.pending > PENDING_LIMIT:  # drop from the oldest end, counted
            old = self._pending[0]
            n = min(self.pending - PENDING_LIMIT, len(old.samples) - old.next)
            old.next += n
            self.pending -= n
            self.unvalidated += n
            if old.next == len(old.samples):
                self._pending.popleft()

    def validate(self, budget: int) -> int:
        """Check up to `budget` queued conflated samples, oldest first; how many were checked."""
        done = 0
        while done < budget and self._pending:
            b = self._pending[0]
            payload = b.samples[b.next]
            b.next += 1
            self.pending -= 1
            done += 1
            if b.next == len(b.samples):
                self._pending.popleft()
            try:
                msg = self._decode(payload)
                if b.prev is not None and msg.seq <= b.prev:
                    raise SchemaError(f"seq {msg.seq} does not increase (last accepted seq on "
                                      f"this key was {b.prev})", msg.seq)
                if msg.seq >= b.newest:
                    raise SchemaError(f"seq {msg.seq} does not increase: it arrived before "
                                      f"seq {b.newest}, which was newer and estimated", msg.seq)
            except SchemaError as exc:
                self._reject(exc)
                continue
            b.prev = msg.seq
            self.conflated += 1
        return done

    def counters(self) -> dict[str, int]:
        """received, conflated, unvalidated, pending and oversized samples of this ring."""
        return {"received": self.received, "conflated": self.conflated,
                "unvalidated": self.unvalidated, "pending": self.pending,
                "oversized": self.oversized}
