"""Overload and a CI-sized soak against the live service (`clients.bench_load`).

The full runs are scripts (`hrm bench overload`: 10 s at 1 kHz then 10 kHz for 30 s;
`hrm bench soak`: 1 kHz for 10 min); these are 3 s versions that check the same properties.
"""

from __future__ import annotations

from clients.bench_load import estimate_rate, flood_ratio, run_load
from tests.conftest import Client

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

#: RSS may grow by allocator noise; a leak of one estimate's worth per command would be
#: > 10 MiB here.  Only growth counts: RSS falling (11.9 MiB once, on a slow VM) is no leak
RSS_GROWTH_LIMIT_MIB = 3.0
#: estimate rate under a 10 kHz flood / at 1 kHz input, same service, same test.  The
#: target is 0.8 (`hrm bench overload`); a starved estimator decoding its whole backlog
#: per tick gave 0.12 on a slow VM.  The margin is for a loaded machine: the flood's
#: publisher and Zenoh threads take CPU the 1 kHz run leaves free (0.48 measured with other
#: jobs on both cores of a 2-core machine)
MIN_FLOOD_RATIO = 0.3


def test_overload_10khz_latest_wins_flat_memory(service_factory, client_factory) -> None:
    svc = service_factory()
    c: Client = client_factory()
    c.wait_ready()
    base = run_load(c.session, svc.proc.pid, "test", rate=1000.0, duration=2.0, window=0.5)
    r = run_load(c.session, svc.proc.pid, "test", rate=10_000.0, duration=3.0, window=0.5)
    ratio = flood_ratio(base, r)
    print(f"\noverload 3 s: sent {r.sent}, reached {r.arrived}, estimated {r.received}, "
          f"conflated {r.dropped}, RSS growth {r.rss_growth():+.2f} MiB; estimate rate "
          f"{estimate_rate(r):.0f} Hz vs {estimate_rate(base):.0f} Hz at 1 kHz: {ratio:.2f}")
    # The publisher ran far past the estimator's pace (>= 5 kHz of its 10 kHz target, room left
    # for a loaded machine's publisher): a real flood, which the next line confirms.
    assert r.sent >= 0.5 * 30_000
    assert not r.bad and not base.bad, (r.bad + base.bad)[:5]  # a real input, in order, once
    assert r.dropped > 0.5 * r.sent  # latest wins: most commands are conflated away ...
    assert ratio >= MIN_FLOOD_RATIO  # ... while the estimator keeps its pace
    assert r.received + r.dropped <= r.arrived <= r.sent
    assert r.rss_growth() < RSS_GROWTH_LIMIT_MIB
    st = c.status()
    assert st is not None  # still answering
    counters = st["counters"]
    assert counters["pending_by_key"]["cable_lengths"] <= 2048  # the validation queue is bounded


def test_soak_ci_sized_1khz(service_factory, client_factory) -> None:
    svc = service_factory()
    c: Client = client_factory()
    c.wait_ready()
    r = run_load(c.session, svc.proc.pid, "test", rate=1000.0, duration=3.0, window=1.0)
    assert not r.bad, r.bad[:5]
    print(f"\nsoak 3 s: sent {r.sent}, reached {r.arrived}, estimated {r.received}, "
          f"conflated {r.dropped}, RSS growth {r.rss_growth():+.2f} MiB")
    assert r.received >= 0.5 * r.sent  # at 1 kHz the service mostly keeps up
    assert r.received + r.dropped <= r.arrived <= r.sent
    assert r.rss_growth() < RSS_GROWTH_LIMIT_MIB
    p99 = [w["p99_us"] for w in r.windows if "p99_us" in w]
    assert max(p99) < 50_000  # no window where latency ran away (50 ms)
