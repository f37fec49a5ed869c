"""Bad input: random and mutated payloads against the decoders (hypothesis) and the live service.

The decoder contract: any byte string either decodes to a valid message or raises
`SchemaError` with a text; nothing else escapes.  The live service gets 10,000 payloads
the decoder rejects, interleaved with good commands: every bad one earns exactly one
message on `estimator/errors`, every good one is estimated, and the service survives.
"""

from __future__ import annotations

import math
import random
import time

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import schema
from tests.test_service_node import command

LAYER = "integration"  # fuzz campaigns of 10,000 payloads, and the live service (tests/conftest.py)

# decoder payloads per strategy (10,000 in all); random maps are the slowest to generate
N_BYTES, N_MUTATED, N_MAPS = 4000, 5000, 1000
N_LIVE = 10_000

DECODERS = (schema.decode_cable_lengths, schema.decode_tip_force,
            lambda b: schema.decode_markers(b, 10), schema.decode_shape)
GOOD = (schema.encode_cable_lengths(1.7e9, 3, command(30.0), [5.0, 5.0, 5.0, 5.0]),
        schema.encode_tip_force(1.7e9, 4, [0.0, 0.2, 0.0], "tip"),
        schema.encode_markers(1.7e9, 5, [0.0, 0.0, 0.06], np.zeros((10, 3))))

scalars = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats()
           | st.text(max_size=8) | st.binary(max_size=8))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6)
                      | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=8)
field_names = st.sampled_from(["t", "seq", "lengths", "tensions", "force", "frame", "tip",
                               "markers", "status", "input_seq", "x"])
maps = st.dictionaries(field_names | st.text(max_size=6), values, max_size=7)


def check_all_decoders(payload: bytes) -> None:
    """Each decoder accepts (a valid message) or raises SchemaError with a message."""
    for decode in DECODERS:
        try:
            msg = decode(payload)
        except schema.SchemaError as exc:
            assert str(exc)
            continue
        if isinstance(msg, schema.CableCommand):
            assert msg.lengths.shape == (4,) and np.all(np.isfinite(msg.lengths))
        if isinstance(msg, schema.TipForce):
            assert msg.force.shape == (3,) and msg.frame in schema.FRAMES
        if hasattr(msg, "t"):
            assert math.isfinite(msg.t) and msg.seq >= 0


def pack(obj: object) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):  # ints beyond 64 bits
        return b"\xc1"


def mutate(rng: random.Random, payload: bytes) -> bytes:
    """Flip, insert, delete or truncate a few bytes of `payload`."""
    b = bytearray(payload)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(4)
        i = rng.randrange(len(b)) if b else 0
        if op == 0 and b:
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            b.insert(i, rng.randrange(256))
        elif op == 2 and b:
            del b[i]
        else:
            b = b[: rng.randrange(len(b) + 1)]
    return bytes(b)


def fuzz(n: int) -> settings:
    return settings(max_examples=n, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


@fuzz(N_BYTES)
@given(st.binary(max_size=200))
def test_decoders_random_bytes(payload: bytes) -> None:
    check_all_decoders(payload)


@fuzz(N_MAPS)
@given(maps)
def test_decoders_random_maps(obj: dict) -> None:
    check_all_decoders(pack(obj))


@fuzz(N_MUTATED)
@given(st.sampled_from(GOOD), st.randoms(use_true_random=False))
def test_decoders_mutated_good_payloads(good: bytes, rng: random.Random) -> None:
    check_all_decoders(mutate(rng, good))


def bad_payloads(n: int, seed: int = 5) -> list[bytes]:
    """`n` payloads that decode_cable_lengths rejects: mutations of good ones and random maps."""
    rng = random.Random(seed)
    out: list[bytes] = []
    while len(out) < n:
        kind = rng.randrange(3)
        if kind == 0:
            p = mutate(rng, rng.choice(GOOD))
        elif kind == 1:
            p = bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
        else:  # a plausible map with one field wrong
            obj = {"t": time.time(), "seq": rng.randrange(10**6),
                   "lengths": command(rng.uniform(-90, 90)).tolist()}
            field = rng.choice(["t", "seq", "lengths"])
            obj[field] = rng.choice([None, "x", math.nan, -1, [1.0] * rng.randrange(8),
                                     [math.inf] * 4, {"a": 1}, True])
            p = pack(obj)
        try:
            schema.decode_cable_lengths(p)
        except schema.SchemaError:
            out.append(p)
    return out


def test_live_service_survives_10000_bad_payloads(service_factory, client_factory) -> None:
    service_factory()
    c = client_factory()
    c.wait_ready()
    bad = bad_payloads(N_LIVE)
    good_seqs = []
    t0 = time.perf_counter()
    for k, payload in enumerate(bad):
        c.put_raw(c.keys.cable_lengths, payload)
        if k % 500 == 0:  # a good command in between is still estimated
            seq = c.send_lengths(command(k / 200.0))
            good_seqs.append(seq)
            assert c.next_shape()["input_seq"]["cable_lengths"] == seq
        if k % 50 == 0:
            time.sleep(0.02)  # ~2.5 kHz: the errors must not be dropped by the test's pace
    elapsed = time.perf_counter() - t0
    seq = c.send_lengths(command(45.0))
    assert c.next_shape()["input_seq"]["cable_lengths"] == seq
    errors = []
    deadline = time.monotonic() + 10.0
    while len(errors) < N_LIVE and time.monotonic() < deadline:
        errors.append(c.next_error(timeout=2.0))
    assert len(errors) == N_LIVE, f"{len(errors)} error messages for {N_LIVE} bad payloads"
    assert all(e["key"] == c.keys.cable_lengths and e["error"] for e in errors)
    counters = c.status()["counters"]
    assert counters["rejected"] == N_LIVE
    assert counters["estimated"] == len(good_seqs) + 1
    print(f"\nfuzz: {N_LIVE} bad payloads in {elapsed:.1f} s, all rejected with a message; "
          f"{len(good_seqs) + 1} good commands estimated")
