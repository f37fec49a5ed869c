"""Latest wins at a cost independent of the backlog (`service.conflation`), on a real Zenoh
ring channel: a put on the same session lands in the subscriber's ring."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from service import conflation, schema
from service.config import ZenohOptions
from service.conflation import LatestWins

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

KEY = "hrm/conflation/cmd/cable_lengths"
L = np.full(4, 0.05)


class Counting:
    """The real decoder, counting its calls; the rejections it led to, kept."""

    def __init__(self) -> None:
        self.calls = 0
        self.errors: list[schema.SchemaError] = []

    def decode(self, payload: bytes) -> schema.CableCommand:
        self.calls += 1
        return schema.decode_cable_lengths(payload)


@pytest.fixture
def ring() -> Iterator[tuple[zenoh.Session, Any]]:
    with ZenohOptions(mode="peer").open() as session:
        sub = session.declare_subscriber(KEY, zenoh.handlers.RingChannel(4096))
        yield session, sub.handler
        sub.undeclare()


def put_all(session: zenoh.Session, payloads: list[bytes], ring: Any) -> None:
    for p in payloads:
        session.put(KEY, p)
    time.sleep(0.2)  # delivery into the ring is asynchronous


def good(seq: int) -> bytes:
    return schema.encode_cable_lengths(time.time(), seq, L)


def make(ring: Any) -> tuple[LatestWins, Counting]:
    c = Counting()
    return LatestWins(ring, KEY, c.decode, c.errors.append, seq_timeout=60.0), c


@pytest.mark.parametrize("backlog", [1, 10, 1000])
def test_take_decodes_only_the_newest_whatever_the_backlog(ring, backlog: int) -> None:
    session, handler = ring
    lw, c = make(handler)
    put_all(session, [good(k) for k in range(backlog)], handler)
    msg = lw.take()
    assert msg is not None and msg.seq == backlog - 1
    assert c.calls == 1  # the hot path decoded one message, not the backlog
    assert lw.pending == backlog - 1 and lw.received == backlog
    assert lw.validate(10**6) == backlog - 1
    assert lw.conflated == backlog - 1 and not c.errors and lw.pending == 0


def test_bad_newest_walks_back_to_the_newest_good_one(ring) -> None:
    session, handler = ring
    lw, c = make(handler)
    put_all(session, [good(0), good(1), b"junk", msgpack.packb({"t": 1.0, "seq": 3})], handler)
    msg = lw.take()
    assert msg is not None and msg.seq == 1
    assert [("not msgpack" in str(e), e.seq) for e in c.errors] == [(False, 3), (True, None)]
    lw.validate(10)
    assert lw.conflated == 1 and len(c.errors) == 2
    assert lw.take() is None  # nothing new


def test_conflated_seq_order_is_judged_against_the_newest(ring) -> None:
    session, handler = ring
    lw, c = make(handler)
    put_all(session, [good(10)], handler)
    assert lw.take().seq == 10
    # 11 fine; 11 again (repeat) and 5 (before the last taken) go backwards; 30 arrived
    # before the newest, 20, yet is higher: it is the one out of order; 12 is fine
    put_all(session, [good(11), good(11), good(5), good(30), good(12), good(20)], handler)
    assert lw.take().seq == 20
    lw.validate(100)
    assert [e.seq for e in c.errors] == [11, 5, 30]
    assert all("does not increase" in str(e) for e in c.errors)
    assert "arrived before seq 20" in str(c.errors[-1])
    assert lw.conflated == 2
    put_all(session, [good(20)], handler)  # the newest, going backwards, is refused too
    assert lw.take() is None and c.errors[-1].seq == 20


def test_the_queue_is_bounded_and_counts_what_it_drops(ring, monkeypatch) -> None:
    session, handler = ring
    monkeypatch.setattr(conflation, "PENDING_LIMIT", 50)
    lw, c = make(handler)
    for start in (0, 100):  # two batches of 100 behind a newest each
        put_all(session, [good(start + k) for k in range(100)], handler)
        assert lw.take().seq == start + 99
    assert lw.pending == 50 and lw.unvalidated == 2 * 99 - 50
    assert lw.validate(10**6) == 50
    assert lw.conflated == 50 and not c.errors
    assert lw.received == lw.conflated + lw.unvalidated + 2  # + the two taken
